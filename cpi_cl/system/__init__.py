"""What the library needs of the operating system, under every other part: atomic and
durable writes, SHA-256 digests, releasing file pages, the on-disk cache of host-side
operators, and this process's memory (sizes, RSS, what is available, default budgets).

May import: :mod:`cpi_cl.errors` only.
"""
