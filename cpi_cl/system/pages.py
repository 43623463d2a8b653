"""Pages of a read-only file map of Gamma: the map type whose pages may be dropped, and the
call that drops the resident pages under a view after a pass over it (the data stays in the page
cache for the next pass). Below :mod:`cpi_cl.files.dataset` and :mod:`cpi_cl.files.chunked`, which
both map
files."""

from __future__ import annotations

import mmap

import numpy as np


class _FileMap(mmap.mmap):
    """A read-only shared map made by :func:`_map_contiguous`: the only kind whose pages
    :func:`release_pages` drops (dropping those of a private, copy-on-write map, such as a
    caller's ``np.memmap(mode="c")``, would discard its changes)."""


def release_pages(view: np.ndarray) -> None:
    """Let go of the resident pages under ``view`` when it lies in a read-only file map (a
    Gamma from ``load_dataset(..., mmap=True)``): a pass over Gamma then keeps only its current
    piece resident, and the data stays in the page cache for the next pass. No-op otherwise."""
    base = view.base
    while base is not None and not isinstance(base, _FileMap):
        base = getattr(base, "base", None)
    if base is None or view.nbytes == 0:
        return
    start = np.frombuffer(base, np.uint8, 1).ctypes.data
    lo = view.ctypes.data - start
    hi = lo + view.nbytes  # views passed here are contiguous
    lo -= lo % mmap.PAGESIZE
    hi = min(-(-hi // mmap.PAGESIZE) * mmap.PAGESIZE, len(base))
    base.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
