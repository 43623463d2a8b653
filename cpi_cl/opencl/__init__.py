"""OpenCL below every kernel user: the device probe and ranking, contexts, queues,
the program cache and work sizes, the ICD set-up, the kernel sources' location.

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`.
"""
