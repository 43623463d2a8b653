"""Stage-1 partial results: the additive piece of a refocus that one slab of Gamma gives."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cpi_cl.errors import CPIError


def slab_rows(shape: tuple[int, ...], slab_shape: tuple[int, ...], start: int) -> np.ndarray:
    """The :attr:`Stage1Partial.rows` of a slab of shape ``slab_shape`` at row ``start`` of a
    Gamma of shape ``shape`` (1 on its rows of axis 0, 0 elsewhere); CPIError when the slab is
    not part of that Gamma."""
    a0, n = int(start), int(slab_shape[0]) if len(slab_shape) else 0
    if tuple(slab_shape[1:]) != tuple(shape[1:]) or a0 < 0 or a0 + n > shape[0] or n < 1:
        raise CPIError(f"a slab of shape {tuple(slab_shape)} at row {a0} is not part of gamma "
                       f"of shape {tuple(shape)}")
    rows = np.zeros(shape[0], np.int64)
    rows[a0 : a0 + n] = 1
    return rows


@dataclass
class Stage1Partial:
    """The refocused images of the rows of Gamma seen so far, before the correction.

    Refocusing is linear in Gamma, and a slab ``gamma[a0:a1]`` (axis 0: ``ya`` in 4D, ``xa`` in
    2D) contributes exactly the weights whose axis-0 pixel lies in it; so the images of disjoint
    slabs add up to the images of their union. ``images`` are float64, one per plane (``[y, x]``
    in 4D, ``[x]`` in 2D); ``rows[a]`` counts how often axis-0 index ``a`` has been added
    (:meth:`PreparedRefocus.finish` wants every row exactly once). Picklable: numpy arrays only.
    """

    images: list[np.ndarray]
    rows: np.ndarray  # int64 [n0]

    def __add__(self, other: Stage1Partial) -> Stage1Partial:
        if not isinstance(other, Stage1Partial):
            return NotImplemented
        if self.rows.shape != other.rows.shape or len(self.images) != len(other.images):
            raise CPIError("partials of different refocus operators cannot be added")
        for a, b in zip(self.images, other.images, strict=True):
            if a.shape != b.shape:
                raise CPIError("partials of different refocus operators cannot be added")
        return Stage1Partial([a + b for a, b in zip(self.images, other.images, strict=True)],
                             self.rows + other.rows)

    def __radd__(self, other):  # sum(partials) starts from 0
        if isinstance(other, int) and other == 0:
            return self
        return NotImplemented

    def check_complete(self) -> None:
        """Raise :class:`CPIError` unless every axis-0 row was added exactly once."""
        bad = np.flatnonzero(self.rows != 1)
        if bad.size:
            raise CPIError(
                f"the partials cover {bad.size} of {self.rows.size} rows of gamma not exactly "
                f"once (first: row {int(bad[0])} added {int(self.rows[bad[0]])} times)")
