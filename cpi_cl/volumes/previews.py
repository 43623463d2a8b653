"""PNG previews of a stack: each plane, a contact sheet, a maximum-intensity projection, and
an all-in-focus image with its depth map (plus the depth map as a float32 TIFF).

4D stacks (``image[y, x]``) give ``planes/z0000.png`` ... (each on its own grid, its own robust
stretch), ``contact_sheet.png`` (the common grid, one stretch for all planes so that they compare),
``mip.png``, ``all_in_focus.png``, ``depth.png`` (colour = z, colour bar in the stack's unit) and
``depth.tif`` (z per pixel, NaN where nothing is in focus: :mod:`cpi_cl.volumes.depth`).
2D stacks (``image[x]``) give ``xz.png`` (rows = planes, smallest z at the top) and
``xz_depth.png`` (the same with the z of best focus marked per column). Every image has a
scale bar in physical units.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from cpi_cl.errors import CPIError
from cpi_cl.model.units import symbol
from cpi_cl.system.atomic import atomic_path
from cpi_cl.volumes import render
from cpi_cl.volumes.checks import check_stack, z_sorted
from cpi_cl.volumes.depth import DepthMap, depth_map, fov_masks, plane_extents
from cpi_cl.volumes.grid import Z_STEP_RTOL, Volume
from cpi_cl.volumes.meta import stack_unit
from cpi_cl.volumes.stack import Plane, Stack

Progress = Callable[[int, int], None]

#: zlib level of the preview PNGs: level 1 encodes ~1.8x faster than PIL's default 6 for ~7 %
#: more bytes (measured on the service's 51-plane previews); previews are for display
PNG_COMPRESS_LEVEL = 1
#: threads that write one stack's previews (:func:`write_previews`)
PREVIEW_THREADS = 3


def preview_volume(stack: Stack) -> tuple[Stack, Volume]:
    """``(stack by ascending z, its common-grid cube)``; z may be irregular (then
    ``spacing[0]`` is NaN) and unknown z become plane indices."""
    check_stack(stack)
    st = z_sorted(stack)
    data, gx, gy = st.to_common_grid()
    z = np.array([float(k) if p.z is None else p.z for k, p in enumerate(st.planes)])
    steps = np.diff(z)
    dz = float(steps.mean()) if z.size > 1 else 1.0
    if z.size > 1 and (np.any(steps <= 0) or np.ptp(steps) > Z_STEP_RTOL * abs(dz)):
        dz = float("nan")
    axes = [gx] if gy is None else [gy, gx]
    spacing = (dz, *(float((c[-1] - c[0]) / (c.size - 1)) if c.size > 1 else 1.0 for c in axes))
    origin = (float(z[0]), *(float(c[0]) for c in axes))
    return st, Volume(data, origin, spacing, z, stack_unit(st.meta), dict(st.meta))


def plane_title(p: Plane, k: int, unit: str) -> str:
    if p.z is None:
        return f"plane {k} (alpha = {p.alpha:.4g})"
    return f"z = {p.z:.6g} {symbol(unit)}"


def has_depth(stack: Stack) -> bool:
    """Depth maps need two planes or more, all with a z."""
    return len(stack.planes) > 1 and all(p.z is not None for p in stack.planes)


def z_range_text(stack: Stack, vol: Volume) -> str:
    if all(p.z is not None for p in stack.planes):
        return f"z = {vol.z[0]:.6g} ... {vol.z[-1]:.6g} {symbol(vol.unit)}"
    return f"planes 0 ... {len(stack.planes) - 1}"


def preview_names(stack: Stack) -> list[str]:
    """File names (relative to the preview folder) that :func:`write_previews` writes."""
    if not stack.four_d:
        return ["xz.png"] + (["xz_depth.png"] if has_depth(stack) else [])
    names = [f"planes/z{k:04d}.png" for k in range(len(stack.planes))]
    names += ["contact_sheet.png", "mip.png"]
    if has_depth(stack):
        names += ["all_in_focus.png", "depth.png", "depth.tif"]
    return names


def write_previews(stack: Stack, folder: str | os.PathLike, *, overwrite: bool = False,
                   window: int = 5, progress: Progress | None = None) -> list[Path]:
    """Write the previews of ``stack`` into ``folder`` (created); each file atomically.
    Refuses (FileExistsError) before writing anything if a target exists and not ``overwrite``."""
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise CPIError(f"preview folder {out} exists and is not a folder")
    names = preview_names(stack)
    if not overwrite:
        for n in names:
            if (out / n).exists():
                raise FileExistsError(f"{out / n} exists (use --overwrite to replace it)")
    st, vol = preview_volume(stack)
    (out / "planes" if st.four_d else out).mkdir(parents=True, exist_ok=True)
    zr = z_range_text(st, vol)
    done, total = 0, len(names)
    written: list[Path] = []
    lock = threading.Lock()

    def saved(path: Path) -> None:
        nonlocal done
        with lock:
            written.append(path)
            done += 1
            if progress:
                progress(done, total)

    def save(name: str, img) -> None:
        path = out / name
        with atomic_path(path, overwrite=True) as tmp:
            img.save(tmp, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
        saved(path)

    inside = fov_masks(vol, plane_extents(st))
    if not st.four_d:
        save("xz.png", render_xz(vol, inside, None, zr))
        if has_depth(st):
            save("xz_depth.png", render_xz(vol, inside, depth_map(vol, window,
                                                                  extents=plane_extents(st)), zr))
        return written

    def planes() -> None:
        for k, p in enumerate(st.planes):
            save(f"planes/z{k:04d}.png", render_plane(p, k, vol.unit))

    def overviews() -> None:
        save("contact_sheet.png", render_contact_sheet(st, vol, inside))
        save("mip.png", render_mip(vol, inside, zr))

    def depth() -> None:
        if not has_depth(st):
            return
        dm = depth_map(vol, window, extents=plane_extents(st))
        save("all_in_focus.png", render_all_in_focus(vol, dm))
        save("depth.png", render_depth(vol, dm))
        saved(write_depth_tiff(out / "depth.tif", vol, dm))

    # three independent parts side by side (NumPy, SciPy's filters and the PNG encoder release
    # the GIL): the depth map alone took 0.43 s of the 1.06 s of a 51-plane stack
    with ThreadPoolExecutor(PREVIEW_THREADS, thread_name_prefix="cpi-cl-previews") as pool:
        for part in [pool.submit(f) for f in (depth, planes, overviews)]:
            part.result()
    rank = {out / n: i for i, n in enumerate(names)}
    return sorted(written, key=lambda path: rank.get(path, len(rank)))  # in preview_names order


def render_plane(p: Plane, k: int, unit: str):
    """One plane on its own grid: robust stretch, z label, scale bar."""
    img = np.asarray(p.image)
    if p.x.size > 1 and p.x[1] < p.x[0]:
        img = img[:, ::-1]
    if p.y is not None and p.y.size > 1 and p.y[1] < p.y[0]:
        img = img[::-1]
    zoom = render.upscale_factor(img.shape)
    pil = render.to_pil(render.stretch(img), zoom)
    render.label_text(pil, plane_title(p, k, unit), (6, 4))
    render.draw_scale_bar(pil, abs(p.dx), unit, zoom)
    return pil


def render_contact_sheet(st: Stack, vol: Volume, inside: np.ndarray, max_width: int = 1600):
    """All planes of the common grid in a grid of tiles, one shared stretch."""
    from PIL import Image

    n, h, w = vol.data.shape
    cols = int(np.ceil(np.sqrt(n * h / w)))
    cols = max(1, min(n, cols))
    rows = int(np.ceil(n / cols))
    zoom = max(1, min(render.upscale_factor((h, w), 160, 480), max_width // (cols * w) or 1))
    limits = render.robust_limits(vol.data, mask=inside)
    sheet = Image.new("RGB", (cols * w * zoom + (cols - 1) * 2, rows * h * zoom + (rows - 1) * 2),
                      (60, 60, 60))
    for k, p in enumerate(st.planes):
        tile = render.to_pil(render.stretch(vol.data[k], limits=limits), zoom)
        render.label_text(tile, plane_title(p, k, vol.unit), (4, 2), max(10, tile.width // 12))
        if k == 0:
            render.draw_scale_bar(tile, vol.spacing[-1], vol.unit, zoom)
        r, c = divmod(k, cols)
        sheet.paste(tile, (c * (w * zoom + 2), r * (h * zoom + 2)))
    return sheet


def render_mip(vol: Volume, inside: np.ndarray, z_text: str):
    """Maximum-intensity projection over z of the common grid."""
    mip = np.where(inside, vol.data, -np.inf).max(axis=0)
    mip = np.where(np.isfinite(mip), mip, 0.0)
    zoom = render.upscale_factor(mip.shape)
    pil = render.to_pil(render.stretch(mip, mask=inside.any(axis=0)), zoom)
    render.label_text(pil, f"max over {z_text}", (6, 4))
    render.draw_scale_bar(pil, vol.spacing[-1], vol.unit, zoom)
    return pil


def render_all_in_focus(vol: Volume, dm: DepthMap):
    zoom = render.upscale_factor(dm.all_in_focus.shape)
    pil = render.to_pil(render.stretch(dm.all_in_focus), zoom)
    render.label_text(pil, "all in focus", (6, 4))
    render.draw_scale_bar(pil, vol.spacing[-1], vol.unit, zoom)
    return pil


def render_depth(vol: Volume, dm: DepthMap):
    """Depth map in colour (z of best focus; grey = no depth, nothing in focus there) with a
    colour bar."""
    lo, hi = float(vol.z.min()), float(vol.z.max())
    zoom = render.upscale_factor(dm.depth.shape)
    pil = render.to_pil(render.colormap(dm.depth, lo, hi), zoom)
    render.label_text(pil, "depth (z of best focus)", (6, 4))
    render.draw_scale_bar(pil, vol.spacing[-1], vol.unit, zoom)
    return render.side_by_side(pil, render.colorbar(pil.height, lo, hi, vol.unit))


def render_xz(vol: Volume, inside: np.ndarray, dm: DepthMap | None, z_text: str):
    """A 2D-gamma stack as an x-z image: one row band per plane, smallest z at the top."""
    data = np.where(inside, vol.data, 0.0)
    nz, nx = data.shape
    dz = vol.spacing[0] if np.isfinite(vol.spacing[0]) else 1.0
    band = int(np.clip(round(abs(dz) / vol.spacing[-1]), 1, 40))
    band = max(band, int(np.ceil(128 / nz)))
    img = np.repeat(render.stretch(data, mask=inside), band, axis=0)
    zoom = render.upscale_factor((nx, nx), 256, 1024)
    rgb = np.repeat(img[..., None], 3, axis=2)
    if dm is not None:
        cols = np.nonzero(dm.index >= 0)[0]
        rows = dm.index[cols] * band + band // 2
        rgb[rows, cols] = (255, 60, 40)
    rgb = np.repeat(rgb, zoom, axis=1)
    pil = render.to_pil(rgb, 1)
    title = "x-z, best focus marked" if dm is not None else "x-z"
    render.label_text(pil, f"{title}: {z_text}, first at the top", (6, 4))
    render.draw_scale_bar(pil, vol.spacing[-1], vol.unit, zoom)
    return pil


def write_depth_tiff(path: Path, vol: Volume, dm: DepthMap) -> Path:
    """The depth map as a calibrated float32 ImageJ TIFF (value = z in ``vol.unit``)."""
    import tifffile

    from cpi_cl.volumes.meta import unit_names

    _, _, ij_unit = unit_names(vol.unit)
    (_, y0, x0), (_, dy, dx) = vol.origin, vol.spacing
    with atomic_path(path, overwrite=True) as tmp:
        tifffile.imwrite(tmp, dm.depth.astype(np.float32), imagej=True,
                         resolution=(1.0 / dx, 1.0 / dy),
                         metadata={"axes": "YX", "unit": ij_unit, "xorigin": -x0 / dx,
                                   "yorigin": -y0 / dy,
                                   "Info": f"depth map: z of best focus in {vol.unit}; NaN = "
                                           "not measured"})
    return path
