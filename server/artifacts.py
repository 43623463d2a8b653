"""The files a successful job leaves: the stack in every available format, PNG previews of each
plane, the depth map, and a manifest with each file's size and sha256 (its ETag)."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

from cpi_cl.outputs import WRITERS, write_stack
from cpi_cl.stack import Stack

#: ``?f=`` name -> (file name served, writer extension, media type)
FORMATS: dict[str, tuple[str, str, str]] = {
    "exr": ("stack.exr", ".exr", "image/x-exr"),
    "ome-tiff": ("stack.ome.tif", ".ome.tif", "image/tiff"),
    "ome-zarr": ("stack.ome.zarr.zip", ".ome.zarr", "application/zip"),
    "npz": ("stack.npz", ".npz", "application/octet-stream"),
}
MANIFEST = "manifest.json"


def available_formats() -> list[str]:
    """The formats whose writer is installed (``cpi_cl.outputs.WRITERS``)."""
    return [f for f, (_, ext, _) in FORMATS.items() if ext in WRITERS]


def media_type(name: str) -> str:
    for file, _, mt in FORMATS.values():
        if file == name:
            return mt
    if name.endswith(".png"):
        return "image/png"
    if name.endswith(".tif"):
        return "image/tiff"
    return "application/octet-stream"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def digest_header(hex_digest: str) -> str:
    """``Repr-Digest`` value (RFC 9530) for a sha256 hex digest."""
    return "sha-256=:" + base64.b64encode(bytes.fromhex(hex_digest)).decode() + ":"


# --- PNG -----------------------------------------------------------------------------------
def png_bytes(image: np.ndarray) -> bytes:
    """An 8-bit greyscale (2D array) or RGB (``[h, w, 3]``) PNG."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim == 1:
        img = img[None, :]
    colour = 2 if img.ndim == 3 else 0
    h, w = img.shape[:2]
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def to_uint8(image: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    a = np.nan_to_num(np.asarray(image, dtype=np.float64))
    lo = float(a.min()) if lo is None else lo
    hi = float(a.max()) if hi is None else hi
    if hi <= lo:
        return np.zeros(a.shape, np.uint8)
    return np.clip((a - lo) / (hi - lo) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _write_previews(stack: Stack, folder: Path) -> tuple[list[dict], str | None]:
    """Previews through :mod:`cpi_cl.volumes.previews` when installed (scale bars, robust
    stretch, focus-based depth map), else plain ones. Returns ([{name, z}], depth name);
    the volumes previews come in ascending z."""
    try:
        from cpi_cl.volumes.previews import write_previews
    except ImportError:
        write_previews = None
    if write_previews is None:
        names = []
        for k, png in enumerate(previews(stack)):
            names.append({"name": f"preview-{k:04d}.png", "z": stack.planes[k].z})
            (folder / names[-1]["name"]).write_bytes(png)
        (folder / "depth.png").write_bytes(depth_png(stack))
        return names, "depth.png"
    order = list(range(len(stack.planes)))
    if all(p.z is not None for p in stack.planes):
        order.sort(key=lambda k: stack.planes[k].z)
    tmp = folder / "previews.tmp"
    write_previews(stack, tmp, overwrite=True)
    names = []
    for k in range(len(stack.planes)):
        src = tmp / "planes" / f"z{k:04d}.png"
        if src.exists():
            names.append({"name": f"preview-{k:04d}.png", "z": stack.planes[order[k]].z})
            os.replace(src, folder / names[-1]["name"])
    for extra in ("depth.png", "depth.tif", "mip.png", "contact_sheet.png", "all_in_focus.png",
                  "xz.png", "xz_depth.png"):
        if (tmp / extra).exists():
            os.replace(tmp / extra, folder / extra)
    shutil.rmtree(tmp, ignore_errors=True)
    depth = next((d for d in ("depth.png", "xz_depth.png") if (folder / d).exists()), None)
    return names, depth


def previews(stack: Stack) -> list[bytes]:
    """Plain previews: one PNG per plane, all on the stack's common intensity scale."""
    lo = min(float(np.nanmin(p.image)) for p in stack.planes)
    hi = max(float(np.nanmax(p.image)) for p in stack.planes)
    return [png_bytes(to_uint8(p.image, lo, hi)) for p in stack.planes]


def depth_png(stack: Stack) -> bytes:
    """A plain depth map: per pixel of the common grid, the z of the brightest plane (colour
    = depth, brightness = that plane's intensity)."""
    volume, _, _ = stack.to_common_grid()
    if volume.ndim == 2:
        volume = volume[:, None, :]
    idx = np.argmax(volume, axis=0)
    peak = np.max(volume, axis=0)
    n = max(volume.shape[0] - 1, 1)
    t = idx / n
    v = to_uint8(peak).astype(np.float64) / 255.0
    rgb = np.stack([t, 1.0 - np.abs(2 * t - 1), 1.0 - t], axis=-1) * v[..., None]
    return png_bytes((rgb * 255).astype(np.uint8))


# --- writing a job's results -----------------------------------------------------------------
def write_results(stack: Stack, folder: Path) -> dict:
    """Write every output into ``folder`` (the attempt's own folder) and its manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    for fmt in available_formats():
        name, ext, _ = FORMATS[fmt]
        if fmt == "ome-zarr":
            store = folder / "stack.ome.zarr"
            write_stack(store, stack, overwrite=True)
            _zip_folder(store, folder / name)
            shutil.rmtree(store, ignore_errors=True)
        else:
            write_stack(folder / name, stack, overwrite=True)
    preview_names, depth = _write_previews(stack, folder)
    files = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.name != MANIFEST:
            files[p.name] = {"bytes": p.stat().st_size, "sha256": sha256_file(p),
                             "type": media_type(p.name)}
    manifest = {
        "files": files,
        "formats": [f for f in FORMATS if FORMATS[f][0] in files],
        "planes": [{"index": k, "z": pl.z, "shape": list(pl.image.shape)}
                   for k, pl in enumerate(stack.planes)],
        "previews": preview_names,
        "depth": depth,
        "meta": {k: str(v) for k, v in stack.meta.items()},
    }
    (folder / MANIFEST).write_text(json.dumps(manifest))
    return manifest


def _zip_folder(src: Path, dest: Path) -> None:
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_STORED) as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, Path(src.name) / p.relative_to(src))
