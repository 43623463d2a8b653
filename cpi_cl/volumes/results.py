"""The files a successful job leaves, and the ones derived from them on first download.

A finished job writes its stack as ``stack.exr`` (the declared output: every plane on its own
grid with the whole provenance, read back exactly by :func:`cpi_cl.volumes.read.read_stack`)
and ``stack.npz`` (planes in the order requested), and a manifest with each file's size and
sha256 (its ETag). The other formats (OME-TIFF, OME-Zarr, HDF5) and the PNG previews, the
depth map and the overviews are listed in the manifest's ``derived`` table and written from
``stack.exr`` by :func:`derive` when first asked for, once (a lock per results folder), each
atomically with its size and sha256 in a sidecar under ``.derived/``. A job's first results are
ready after the refocus and two fast writers (the eager writers took 2-3 s for a 51-plane stack,
twice the refocus), and a server stores the formats its users download. Every file
here goes through :mod:`cpi_cl.system.atomic`: complete and durable under its final name before the
manifest or a sidecar lists it, never half written.

Written by the service's worker and by the Dask tasks alike; no HTTP here (the service serves
the folder: :mod:`cpi_cl.server.jobs`)."""

from __future__ import annotations

import fcntl
import json
import zipfile
from pathlib import Path

from cpi_cl.system.atomic import atomic_path, atomic_write_text, replace_many, scratch_directory
from cpi_cl.system.hashing import sha256_file
from cpi_cl.volumes import formats
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.stack import Stack


def _writer_suffix(f: formats.OutputFormat) -> str:
    """The suffix that writes the result file of ``f`` (the store's, for a zipped store)."""
    return formats.write_suffix(f.download.removesuffix(".zip") if f.zipped  # type: ignore
                                else f.download) or f.suffixes[0]


#: ``?f=`` name -> (file name served, writer extension, media type); a view of the service
#: formats of :data:`cpi_cl.volumes.formats.FORMATS`
FORMATS: dict[str, tuple[str, str, str]] = {
    n: (f.download, _writer_suffix(f), f.media_type)  # type: ignore[arg-type]
    for n, f in formats.FORMATS.items() if f.service
}
MANIFEST = "manifest.json"
#: the formats a finished job writes at once; ``exr`` is the source of every derived file
EAGER_FORMATS = ("exr", "npz")
SOURCE = "stack.exr"
#: sidecars of the derived files (``<name>.json``: bytes, sha256, type) and the derive lock
DERIVED = ".derived"
#: the derived group of the previews, overviews and depth map (written together)
PREVIEWS = "previews"


def available_formats() -> list[str]:
    """The service formats this interpreter can write (their modules installed), in order."""
    return [n for n in FORMATS if formats.FORMATS[n].available()]


def media_type(name: str) -> str:
    """The media type of the result file ``name`` (:func:`cpi_cl.volumes.formats.media_type`)."""
    return formats.media_type(name)


def _write_previews(stack: Stack, folder: Path) -> None:
    """Plane previews, depth map, MIP, contact sheet and all-in-focus image through
    :mod:`cpi_cl.volumes.previews`, under the names the manifest lists for them
    (:func:`_preview_entries`, :func:`_extras`)."""
    from cpi_cl.volumes.previews import write_previews

    with scratch_directory(folder / PREVIEWS) as tmp:
        write_previews(stack, tmp, overwrite=True)  # each file written durably
        moves = [(tmp / "planes" / f"z{k:04d}.png", folder / entry["name"])
                 for k, entry in enumerate(_preview_entries(stack)[0])]
        moves += [(tmp / extra, folder / extra) for extra in _extras(stack)
                  if (tmp / extra).exists()]
        replace_many(moves)


# --- writing a job's results -----------------------------------------------------------------
def write_results(stack: Stack, folder: Path) -> dict:
    """Write the eager outputs into ``folder`` (the attempt's own folder) and its manifest,
    with the table of the files :func:`derive` writes later."""
    from cpi_cl.volumes.checks import StackError
    from cpi_cl.volumes.grid import check_cube

    folder.mkdir(parents=True, exist_ok=True)
    for fmt in EAGER_FORMATS:
        _write_format(stack, folder, fmt)
    skipped, derived = {}, {}
    for fmt in available_formats():
        if fmt in EAGER_FORMATS:
            continue
        if formats.FORMATS[fmt].kind != "planes":
            try:
                check_cube(stack, formats.FORMATS[fmt].title,
                           image_planes=formats.FORMATS[fmt].image_planes)
            except StackError as exc:
                # the cube formats need equally spaced z; a stack without them still has its
                # per-plane formats, and the manifest says why the others are missing
                skipped[fmt] = str(exc)
                continue
        derived[FORMATS[fmt][0]] = {"group": fmt, "type": FORMATS[fmt][2]}
    previews, depth = _preview_entries(stack)
    for name in [p["name"] for p in previews] + _extras(stack):
        derived[name] = {"group": PREVIEWS, "type": media_type(name)}
    files = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.name != MANIFEST:
            files[p.name] = {"bytes": p.stat().st_size, "sha256": sha256_file(p),
                             "type": media_type(p.name)}
    manifest = {
        "files": files,
        "derived": derived,
        "formats": [f for f in FORMATS if FORMATS[f][0] in files or FORMATS[f][0] in derived],
        "skipped_formats": skipped,
        "planes": [{"index": k, "z": pl.z, "shape": list(pl.image.shape)}
                   for k, pl in enumerate(stack.planes)],
        "previews": previews,
        "depth": depth,
        "meta": {k: str(v) for k, v in stack.meta.items()},
    }
    atomic_write_text(folder / MANIFEST, json.dumps(manifest))
    return manifest


def _preview_entries(stack: Stack) -> tuple[list[dict], str | None]:
    """``([{name, z}], depth file name)`` of what :func:`_write_previews` writes for
    ``stack``: plane previews in ascending z (4D stacks)."""
    from cpi_cl.volumes.previews import has_depth

    if not stack.four_d:
        return [], "xz_depth.png" if has_depth(stack) else None
    order = list(range(len(stack.planes)))
    if all(p.z is not None for p in stack.planes):
        order.sort(key=lambda k: stack.planes[k].z)
    names = [{"name": f"preview-{k:04d}.png", "z": stack.planes[order[k]].z}
             for k in range(len(stack.planes))]
    return names, "depth.png" if has_depth(stack) else None


def _extras(stack: Stack) -> list[str]:
    """The overview images (and depth TIFF) :func:`_write_previews` writes for ``stack``."""
    from cpi_cl.volumes.previews import preview_names

    return [n for n in preview_names(stack) if not n.startswith("planes/")]


def derived_meta(folder: Path, name: str) -> dict | None:
    """``{bytes, sha256, type}`` of the derived file ``name`` once :func:`derive` wrote it
    (None before)."""
    try:
        meta = json.loads((folder / DERIVED / f"{name}.json").read_text())
    except (FileNotFoundError, NotADirectoryError, ValueError):
        return None
    return meta if (folder / name).is_file() else None


def derive(folder: Path, manifest: dict, name: str) -> dict:
    """Write the derived result ``name`` of the results ``folder`` from its ``stack.exr`` (with
    the rest of its group: all previews at once), unless written already; returns its
    :func:`derived_meta`. One derivation at a time per folder (``flock``: concurrent requests
    for the same file wait and find it written). KeyError when ``name`` is not derived;
    FileNotFoundError when the folder is gone (a job dismissed meanwhile)."""
    entry = manifest.get("derived", {})[name]
    meta = derived_meta(folder, name)
    if meta is not None:
        return meta
    side = folder / DERIVED
    side.mkdir(exist_ok=True)
    with open(side / "lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
        meta = derived_meta(folder, name)
        if meta is not None:
            return meta
        from cpi_cl.volumes.read import read_stack

        stack = read_stack(folder / SOURCE)
        if entry["group"] == PREVIEWS:
            _write_previews(stack, folder)
            names = [n for n, e in manifest["derived"].items() if e["group"] == PREVIEWS]
        else:
            _write_format(stack, folder, entry["group"])
            names = [name]
        for n in names:
            path = folder / n
            if path.is_file():
                record = {"bytes": path.stat().st_size, "sha256": sha256_file(path),
                          "type": manifest["derived"][n]["type"]}
                atomic_write_text(side / f"{n}.json", json.dumps(record))
    meta = derived_meta(folder, name)
    if meta is None:
        raise FileNotFoundError(f"{name} was not written from {SOURCE}")
    return meta


def _write_format(stack: Stack, folder: Path, fmt: str) -> None:
    """The result file of service format ``fmt`` in ``folder`` (a zipped store: written as a
    folder, zipped, the folder removed)."""
    name = FORMATS[fmt][0]
    if formats.FORMATS[fmt].zipped:
        with scratch_directory(folder / name) as tmp:
            store = tmp / name.removesuffix(".zip")
            write_stack(store, stack, overwrite=True)
            _zip_folder(store, folder / name)
    else:
        write_stack(folder / name, stack, overwrite=True)


def _zip_folder(src: Path, dest: Path) -> None:
    """Zip the Zarr store ``src`` with its root group at the zip's root (``.zgroup``,
    ``.zattrs``, ``0/.zarray``...), uncompressed (the chunks are compressed already), so that
    ``zarr.storage.ZipStore(dest, mode="r")`` opens it as it is. Written atomically."""
    with atomic_path(dest, overwrite=True) as tmp, \
            zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(src).as_posix())
