"""Gamma and the files it comes in: the in-memory :class:`Dataset`, mapped and lazily
chunked Gamma (HDF5, Zarr), and the readers of untrusted files with their checks
(zip members, npy headers, HDF5 storage and links, declared sizes).

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`, :mod:`cpi_cl.model`.
"""
