"""HTTP clients of the service (jobs, uploads, live acquisitions), written against the
public API only.

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`, :mod:`cpi_cl.volumes`.
"""
