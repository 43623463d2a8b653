"""``cpi-cl preview FILE``: PNG previews (planes, contact sheet, MIP, all-in-focus, depth map)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cpi_cl.cli.progress import plane_progress


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "preview", help="write PNG previews of a stack file (planes, contact sheet, MIP, depth)",
        description="Render previews of a stack or volume file: a PNG per plane, a contact "
                    "sheet, a maximum-intensity projection, an all-in-focus image and a depth "
                    "map (z of maximal local contrast), with scale bars. A depth map TIFF "
                    "(depth.tif) gives its colour rendering, depth.png. Exit codes: 0 ok, "
                    "2 bad input, 4 a preview exists (use --overwrite).")
    p.add_argument("file", help="stack file (.exr, .ome.tif, .tif, .ome.zarr, "
                                ".ome.zarr.zip, .h5, .npz) or a depth.tif")
    p.add_argument("-o", "--out", help="output folder (default: FILE's name + '.previews')")
    p.add_argument("--window", type=int, default=5,
                   help="focus window of the depth map, odd pixels (default 5)")
    p.add_argument("--overwrite", action="store_true", help="replace existing previews")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def default_folder(path: str) -> Path:
    p = Path(path)
    return p.with_name(p.name.rstrip("/") + ".previews")


def _depth_preview(path: str, out: Path, overwrite: bool) -> list[Path]:
    """``out/depth.png``: the colour rendering of a depth map TIFF."""
    from cpi_cl.system.atomic import atomic_path
    from cpi_cl.volumes.depthfile import read_depth_tiff, render_depth_image

    img = render_depth_image(read_depth_tiff(path))
    target = out / "depth.png"
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists (use --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(target, overwrite=True) as tmp:
        img.save(tmp, format="PNG")
    return [target]


def run(args: argparse.Namespace) -> int:
    from cpi_cl.volumes.previews import preview_names, write_previews
    from cpi_cl.volumes.read import content_format, read_stack

    out = Path(args.out) if args.out else default_folder(args.file)
    if Path(args.file).exists() and content_format(args.file) == "depth-tiff":
        written = _depth_preview(args.file, out, args.overwrite)
        _report(args, out, written)
        return 0
    stack = read_stack(args.file)
    total = len(preview_names(stack))
    update, close = plane_progress(total, enabled=not (args.quiet or args.json), desc="previews")
    try:
        written = write_previews(stack, out, overwrite=args.overwrite, window=args.window,
                                 progress=update)
    finally:
        close()
    _report(args, out, written)
    return 0


def _report(args: argparse.Namespace, out: Path, written: list[Path]) -> None:
    if args.json:
        print(json.dumps({"folder": str(out), "files": [str(p) for p in written]}))
    else:
        print(f"wrote {len(written)} previews to {out.resolve()}")
