"""The files a successful job leaves: the stack in every available format, PNG previews of each
plane, the depth map, and a manifest with each file's size and sha256 (its ETag).

Written by the service's worker and by the Dask tasks alike; no HTTP here (the service serves
the folder: :mod:`server.artifacts`)."""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from cpi_cl import formats
from cpi_cl.hashing import sha256_file
from cpi_cl.outputs import write_stack
from cpi_cl.stack import Stack


def _writer_suffix(f: formats.OutputFormat) -> str:
    """The suffix that writes the result file of ``f`` (the store's, for a zipped store)."""
    return formats.write_suffix(f.download.removesuffix(".zip") if f.zipped  # type: ignore
                                else f.download) or f.suffixes[0]


#: ``?f=`` name -> (file name served, writer extension, media type); a view of the service
#: formats of :data:`cpi_cl.formats.FORMATS`
FORMATS: dict[str, tuple[str, str, str]] = {
    n: (f.download, _writer_suffix(f), f.media_type)  # type: ignore[arg-type]
    for n, f in formats.FORMATS.items() if f.service
}
MANIFEST = "manifest.json"
#: writers of one job's results running at once (:func:`write_results`)
WRITER_THREADS = 3


def available_formats() -> list[str]:
    """The service formats this interpreter can write (their modules installed), in order."""
    return [n for n in FORMATS if formats.FORMATS[n].available()]


def media_type(name: str) -> str:
    """The media type of the result file ``name`` (:func:`cpi_cl.formats.media_type`)."""
    return formats.media_type(name)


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
    # the writers run side by side: each writes its own file(s), and their encoders (zlib in
    # PNG, TIFF and Zarr, EXR's) release the GIL; one after another they took 2.8 s for a
    # 51-plane stack of 130 x 130 against the refocus's 1.1 s (issue 13)
    with ThreadPoolExecutor(WRITER_THREADS, thread_name_prefix="cpi-cl-results") as pool:
        previews = pool.submit(_write_previews, stack, folder)  # the longest: first
        written = {fmt: pool.submit(_write_format, stack, folder, fmt)
                   for fmt in available_formats()}
        for fmt, done in written.items():
            try:
                done.result()
            except StackError as exc:
                # the cube formats need equally spaced z; a stack without them still has its
                # per-plane formats (EXR, npz, HDF5), and the manifest says why the others are
                # missing
                if formats.FORMATS[fmt].kind == "planes":
                    raise
                skipped[fmt] = str(exc)
        preview_names, depth = previews.result()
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


def _write_format(stack: Stack, folder: Path, fmt: str) -> None:
    """The result file of service format ``fmt`` in ``folder`` (a zipped store: written as a
    folder, zipped, the folder removed)."""
    name = FORMATS[fmt][0]
    if formats.FORMATS[fmt].zipped:
        store = folder / name.removesuffix(".zip")
        write_stack(store, stack, overwrite=True)
        _zip_folder(store, folder / name)
        shutil.rmtree(store, ignore_errors=True)
    else:
        write_stack(folder / name, stack, overwrite=True)


def _zip_folder(src: Path, dest: Path) -> None:
    """Zip the Zarr store ``src`` with its root group at the zip's root (``.zgroup``,
    ``.zattrs``, ``0/.zarray``...), uncompressed (the chunks are compressed already), so that
    ``zarr.storage.ZipStore(dest, mode="r")`` opens it as it is."""
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_STORED) as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(src).as_posix())
