"""Checks that a stack can be written: non-empty, one dimensionality, finite pixels."""

from __future__ import annotations

import math

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.volumes.stack import Plane, Stack


class StackError(CPIError):
    """A stack that cannot be written as asked (empty, NaN planes, mixed 2D/4D, ...)."""


def plane_label(k: int, plane: Plane) -> str:
    """``"plane 3 (z=192)"`` for messages."""
    return f"plane {k}" + ("" if plane.z is None else f" (z={plane.z:g})")


def check_stack(stack: Stack) -> None:
    """Raise :class:`StackError` unless every plane is finite in float32 (the stored type) and
    all planes have the same kind (2D or 4D) and images that match their grids."""
    if not stack.planes:
        raise StackError("the stack has no planes")
    four_d = stack.planes[0].y is not None
    for k, p in enumerate(stack.planes):
        img = np.asarray(p.image)
        want = 2 if four_d else 1
        if (p.y is not None) != four_d or img.ndim != want:
            raise StackError(
                f"{plane_label(k, p)}: mixes 2D and 4D planes (image shape {img.shape})"
            )
        shape = (p.y.size, p.x.size) if four_d else (p.x.size,)
        if img.shape != shape:
            raise StackError(
                f"{plane_label(k, p)}: image shape {img.shape} does not match its grid {shape}"
            )
        if img.size == 0:
            raise StackError(f"{plane_label(k, p)}: empty image")
        with np.errstate(over="ignore"):
            bad = int(np.count_nonzero(~np.isfinite(img.astype(np.float32, copy=False))))
        if bad:
            raise StackError(
                f"{plane_label(k, p)} has {bad} NaN/Inf pixels of {img.size} (as float32); "
                "refusing to write a stack with non-finite planes"
            )
        if p.z is not None and not math.isfinite(p.z):
            raise StackError(f"plane {k}: z must be finite, got {p.z}")
        for name, c in (("x", p.x), ("y", p.y)):
            if c is not None and not np.all(np.isfinite(c)):
                raise StackError(f"{plane_label(k, p)}: non-finite {name} coordinates")


def z_sorted(stack: Stack) -> Stack:
    """The stack with its planes in ascending z (stable); ``stack`` itself when they already
    are or when any z is unknown (so that what the writers compute of one stack, its
    common-grid cube, is computed once: :meth:`Stack.to_common_grid`)."""
    if any(p.z is None for p in stack.planes):
        return stack
    order = sorted(range(len(stack.planes)), key=lambda k: stack.planes[k].z)
    if order == list(range(len(order))):
        return stack
    return Stack([stack.planes[k] for k in order], dict(stack.meta))
