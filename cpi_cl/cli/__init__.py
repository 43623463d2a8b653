"""The ``cpi-cl`` command line. Each command lives in its own module with ``register()``.

May import: every part of the library; only the commands that start or talk to the service
(``serve``, ``token``, ``demo --service``/``--live``) import :mod:`cpi_cl.server`.
"""
