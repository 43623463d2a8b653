"""Depth from focus: per pixel, the z of maximal local contrast, and the all-in-focus image.

Focus measure: the local variance of the intensity in a ``window`` x ``window`` pixel box of the
common-grid cube (an x window for a 2D gamma). A pixel is "measured" in a plane only where the
whole box is inside that plane's field of view (the cube is 0 outside it, and that edge is not
contrast), and it can get a depth only where it is measured in every plane: the planes' fields
of view change with z, and the argmax of a focus curve with planes missing is no best focus
(before, pixels near the edge of the smaller fields of view took the z of a plane whose own
edge passed them: the rims along the edges of the demo's depth map).
The depth of a pixel is the z of the plane with the largest focus measure, refined by the vertex
of the parabola through that plane and its two neighbours.

A pixel gets a depth only where there is evidence that something is in focus there; it is NaN
(index -1) when any of these holds (:func:`focus_evidence`):

* no texture: its best focus measure is below ``threshold`` x the 99th percentile of all best
  measures;
* no focus peak above the noise: its best measure is less than ``contrast`` x the median of
  its own focus curve over the other planes (a pixel that only sees noise, or a flat blur,
  has a curve with no peak: that median is the noise floor of the pixel);
* a defocused neighbour: its best measure is less than ``dominance`` x the largest best
  measure within ``reach`` pixels (default 3 windows). Around a sharp object, the object's
  blurred copy in the out-of-focus planes puts contrast on the empty background nearby; the
  argmax there is the plane where the blur's edge passes the pixel (the yellow and purple rims
  that depth maps had around the demo's discs), and that contrast is a small fraction of the
  object's own in-focus contrast;
* an unbracketed peak (stacks of 3 planes or more): the best plane is the first or the last one,
  so the focus is at or beyond the end of the stack and its z is not known;
* a depth edge (:func:`edge_agreement`): a window that contains the pixel and passes these
  tests itself has its best plane outside the pixel's own focus peak (the planes around the
  pixel's best one where its focus measure is at least half the best), by more than
  ``edge_margin`` planes. A window that straddles two objects at different depths sees both,
  and its argmax is the plane of the one with more contrast in it: the pixels within
  ``window // 2`` of the edge between them took the other object's depth (the fringe along
  depth edges), on the side of the object with less texture. One of the windows that contain
  such a pixel lies wholly on its own side and peaks at its own plane, outside the straddling
  window's peak. The peak's own width is the scale, not a number of planes: a fine z step
  widens the peak in planes as much as it does the jitter of the best plane between
  neighbouring windows. What this leaves: a pixel whose own side has no window that passes
  the tests (too little texture, or less than the defocused-neighbour test asks for) may still
  take its neighbour's depth, within ``window // 2`` pixels of the edge; and two depths whose
  focus peaks overlap are no edge to this test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter, uniform_filter

from cpi_cl.errors import CPIError
from cpi_cl.volumes.grid import Volume


@dataclass
class DepthMap:
    """``depth[y, x]`` (z in the volume's unit, NaN where not measured), ``index`` (plane of
    best focus, -1 where not measured), ``all_in_focus[y, x]`` (intensity at that plane) and
    ``focus[y, x]`` (the best focus measure). ``[x]`` arrays for a 2D gamma."""

    depth: np.ndarray
    index: np.ndarray
    all_in_focus: np.ndarray
    focus: np.ndarray


def fov_masks(vol: Volume, extents: list[tuple[float, float, float, float]] | None) -> np.ndarray:
    """Boolean ``[z, (y,) x]``: inside each plane's field of view. ``extents`` per plane:
    ``(x_min, x_max, y_min, y_max)``; None = every voxel is inside."""
    if extents is None:
        return np.ones(vol.data.shape, dtype=bool)
    x = vol.coords("x")
    tol = 1e-9 * max(abs(vol.spacing[-1]), 1e-300)
    masks = []
    for x_lo, x_hi, y_lo, y_hi in extents:
        mx = (x >= x_lo - tol) & (x <= x_hi + tol)
        if vol.axes == "zx":
            masks.append(mx)
            continue
        y = vol.coords("y")
        my = (y >= y_lo - tol) & (y <= y_hi + tol)
        masks.append(my[:, None] & mx[None, :])
    return np.asarray(masks)


def focus_measure(vol: Volume, window: int = 5, inside: np.ndarray | None = None) -> np.ndarray:
    """Local variance ``[z, (y,) x]`` in float64; 0 where the box leaves the field of view."""
    if window < 3 or window % 2 == 0:
        raise CPIError(f"the focus window must be an odd number of pixels >= 3, got {window}")
    data = vol.data.astype(np.float64)
    size = (1,) + (window,) * (data.ndim - 1)
    mean = uniform_filter(data, size=size, mode="nearest")
    var = np.maximum(uniform_filter(data * data, size=size, mode="nearest") - mean * mean, 0.0)
    if inside is not None:
        var = np.where(box_inside(inside, window), var, 0.0)
    return var


def box_inside(inside: np.ndarray, window: int) -> np.ndarray:
    """Boolean ``[z, (y,) x]``: the whole ``window`` box around the pixel is inside the plane's
    field of view (``inside``, :func:`fov_masks`)."""
    size = (1,) + (window,) * (inside.ndim - 1)
    return uniform_filter(inside.astype(np.float64), size=size, mode="constant") > 1 - 1e-9


def _parabola_vertex(z: np.ndarray, f: np.ndarray, k: np.ndarray) -> np.ndarray:
    """z of the vertex of the parabola through planes k-1, k, k+1 (``z[k]`` at the ends)."""
    n = z.size
    out = z[k].astype(np.float64)
    inner = (k > 0) & (k < n - 1)
    if not np.any(inner):
        return out
    kk = k[inner]
    cols = np.nonzero(inner)
    z0, z1, z2 = z[kk - 1], z[kk], z[kk + 1]
    f0 = f[(kk - 1, *cols)]
    f1 = f[(kk, *cols)]
    f2 = f[(kk + 1, *cols)]
    den = (z0 - z1) * (z0 - z2) * (z1 - z2)
    a = (z2 * (f1 - f0) + z1 * (f0 - f2) + z0 * (f2 - f1)) / den
    b = (z2 * z2 * (f0 - f1) + z1 * z1 * (f2 - f0) + z0 * z0 * (f1 - f2)) / den
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(a < 0, -b / (2 * a), z1)
    out[inner] = np.clip(v, z0, z2)
    return out


def focus_evidence(f: np.ndarray, k: np.ndarray, *, threshold: float = 0.02,
                   contrast: float = 3.0, dominance: float = 0.1,
                   reach: int = 15) -> np.ndarray:
    """Boolean ``[(y,) x]``: the pixels whose focus curve ``f[z, (y,) x]`` (best plane ``k``)
    passes the texture, peak, defocused-neighbour and bracket tests of the module docstring;
    ``reach`` is the side of the neighbourhood box in pixels."""
    n = f.shape[0]
    best = np.take_along_axis(f, k[None], axis=0)[0]
    ref = float(np.percentile(best, 99)) if best.size else 0.0
    if not ref > 0:
        return np.zeros(best.shape, dtype=bool)
    ok = best > threshold * ref
    floor = np.median(np.sort(f, axis=0)[:-1], axis=0)  # the other planes' median
    ok &= best >= contrast * floor
    ok &= best >= dominance * maximum_filter(best, size=max(1, reach), mode="nearest")
    if n >= 3:
        ok &= (k > 0) & (k < n - 1)
    return ok


def focus_peak(f: np.ndarray, k: np.ndarray, fraction: float = 0.5
               ) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, plane indices ``[(y,) x]``: the contiguous planes around the best one ``k``
    of each focus curve ``f[z, (y,) x]`` whose measure is at least ``fraction`` of the best."""
    n = f.shape[0]
    best = np.take_along_axis(f, k[None], axis=0)[0]
    bounds = []
    for direction in (-1, 1):
        edge, going = k.copy(), np.ones(k.shape, dtype=bool)
        for step in range(1, n):
            j = k + direction * step
            inside = (j >= 0) & (j < n)
            fj = np.take_along_axis(f, np.clip(j, 0, n - 1)[None], axis=0)[0]
            going &= inside & (fj >= fraction * best)
            if not going.any():
                break
            edge = np.where(going, j, edge)
        bounds.append(edge)
    return bounds[0], bounds[1]


def edge_agreement(f: np.ndarray, k: np.ndarray, trusted: np.ndarray, window: int,
                   margin: int) -> np.ndarray:
    """Boolean ``[(y,) x]``: the best planes ``k`` of the ``trusted`` windows centred within
    ``window // 2`` pixels of the pixel (every window that contains it) lie within the pixel's
    own focus peak (:func:`focus_peak`) widened by ``margin`` planes; True where no such window
    is trusted."""
    n = f.shape[0]  # above every plane index: no trusted window there
    # "nearest": the windows beyond the image are none, and a repeated border window is one
    k_min = minimum_filter(np.where(trusted, k, n), size=window, mode="nearest")
    k_max = maximum_filter(np.where(trusted, k, -1), size=window, mode="nearest")
    lo, hi = focus_peak(f, k)
    return (k_max < 0) | ((k_min >= lo - margin) & (k_max <= hi + margin))


def depth_map(vol: Volume, window: int = 5, threshold: float = 0.02,
              extents: list[tuple[float, float, float, float]] | None = None, *,
              contrast: float = 3.0, dominance: float = 0.1,
              reach: int | None = None, edge_margin: int | None = 1) -> DepthMap:
    """Depth from focus of ``vol`` (see the module docstring; ``reach`` in pixels, default
    ``3 * window``; ``edge_margin`` in planes, None: no depth-edge test)."""
    if vol.data.shape[0] < 2:
        raise CPIError("a depth map needs at least 2 planes")
    for name, v in (("threshold", threshold), ("contrast", contrast), ("dominance", dominance)):
        if not (np.isfinite(v) and v >= 0):
            raise CPIError(f"the depth map's {name} must be a finite number >= 0, got {v}")
    if edge_margin is not None and (isinstance(edge_margin, bool) or not (
            isinstance(edge_margin, int | np.integer) and edge_margin >= 0)):
        raise CPIError(f"the depth map's edge margin must be a whole number of planes >= 0, "
                       f"got {edge_margin!r}")
    inside = fov_masks(vol, extents)
    f = focus_measure(vol, window, inside)
    k = np.argmax(f, axis=0)
    best = np.take_along_axis(f, k[None], axis=0)[0]
    ok = focus_evidence(f, k, threshold=threshold, contrast=contrast, dominance=dominance,
                        reach=3 * window if reach is None else int(reach))
    ok &= box_inside(inside, window).all(axis=0)  # a whole focus curve, every plane measured
    if edge_margin is not None:
        # only windows the map itself trusts disagree: the defocus halo of a sharp object has
        # peaks of its own, at the planes where its blurred edge passes, and would otherwise
        # take the depth of the object's own rim
        ok &= edge_agreement(f, k, ok, window, int(edge_margin))
    depth = np.where(ok, _parabola_vertex(vol.z, f, k), np.nan)
    aif = np.take_along_axis(vol.data, k[None], axis=0)[0]
    return DepthMap(depth.astype(np.float32), np.where(ok, k, -1), aif.astype(np.float32),
                    best.astype(np.float32))


def plane_extents(stack) -> list[tuple[float, float, float, float]]:
    """``(x_min, x_max, y_min, y_max)`` of each plane's pixel centres (y: 0, 0 in 2D)."""
    out = []
    for p in stack.planes:
        y = (0.0, 0.0) if p.y is None else (float(np.min(p.y)), float(np.max(p.y)))
        out.append((float(np.min(p.x)), float(np.max(p.x)), *y))
    return out
