"""The files a successful job leaves: the stack in every available format, PNG previews of each
plane, the depth map, and a manifest with each file's size and sha256 (its ETag).

Written by the service's worker and by the Dask tasks alike; no HTTP here (the service serves
the folder: :mod:`server.artifacts`)."""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

from cpi_cl.hashing import sha256_file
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


def _write_previews(stack: Stack, folder: Path) -> tuple[list[dict], str | None]:
    """Plane previews, depth map, MIP, contact sheet and all-in-focus image through
    :mod:`cpi_cl.volumes.previews`. Returns ([{name, z}], depth file name); previews are in
    ascending z."""
    from cpi_cl.volumes.previews import write_previews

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


# --- writing a job's results -----------------------------------------------------------------
def write_results(stack: Stack, folder: Path) -> dict:
    """Write every output into ``folder`` (the attempt's own folder) and its manifest."""
    from cpi_cl.volumes.checks import StackError

    folder.mkdir(parents=True, exist_ok=True)
    skipped = {}
    for fmt in available_formats():
        name, ext, _ = FORMATS[fmt]
        try:
            if fmt == "ome-zarr":
                store = folder / "stack.ome.zarr"
                write_stack(store, stack, overwrite=True)
                _zip_folder(store, folder / name)
                shutil.rmtree(store, ignore_errors=True)
            else:
                write_stack(folder / name, stack, overwrite=True)
        except StackError as exc:
            # the cube formats need equally spaced z; a stack without them still has its
            # per-plane formats (EXR, npz), and the manifest says why the others are missing
            if fmt in ("exr", "npz"):
                raise
            skipped[fmt] = str(exc)
    preview_names, depth = _write_previews(stack, folder)
    files = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.name != MANIFEST:
            files[p.name] = {"bytes": p.stat().st_size, "sha256": sha256_file(p),
                             "type": media_type(p.name)}
    manifest = {
        "files": files,
        "formats": [f for f in FORMATS if FORMATS[f][0] in files],
        "skipped_formats": skipped,
        "planes": [{"index": k, "z": pl.z, "shape": list(pl.image.shape)}
                   for k, pl in enumerate(stack.planes)],
        "previews": preview_names,
        "depth": depth,
        "meta": {k: str(v) for k, v in stack.meta.items()},
    }
    (folder / MANIFEST).write_text(json.dumps(manifest))
    return manifest


def _zip_folder(src: Path, dest: Path) -> None:
    """Zip the Zarr store ``src`` with its root group at the zip's root (``.zgroup``,
    ``.zattrs``, ``0/.zarray``...), uncompressed (the chunks are compressed already), so that
    ``zarr.storage.ZipStore(dest, mode="r")`` opens it as it is."""
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_STORED) as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(src).as_posix())
