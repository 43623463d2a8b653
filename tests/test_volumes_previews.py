"""Depth from focus on a simulated two-object scene, the PNG previews, and the CLI commands
``info`` and ``preview`` (real subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile
from PIL import Image

from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.depth import depth_map, plane_extents
from cpi_cl.volumes.grid import volume_from_stack
from cpi_cl.volumes.previews import write_previews
from tests.volumes_helpers import random_stack, two_object_scene


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", *args], capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def scene():
    ds, plan, objects = two_object_scene(40)
    return ds, refocus_stack(ds, plan, "opencl"), objects


def test_depth_map_finds_each_object_within_one_z_step(scene):
    _, stack, objects = scene
    vol = volume_from_stack(stack)
    dz = vol.spacing[0]
    dm = depth_map(vol, extents=plane_extents(stack))
    x, y = np.meshgrid(vol.coords("x"), vol.coords("y"))
    for z_true, mask in objects:
        m = mask(x, y)
        assert m.sum() >= 10
        d = dm.depth[m]
        assert np.mean(np.isfinite(d)) > 0.95
        within = np.abs(d - z_true) <= dz
        assert np.mean(within) > 0.9, (z_true, np.nanmedian(d))
        assert abs(np.nanmedian(d) - z_true) <= dz / 2
    # the all-in-focus image is brightest on the objects
    on = np.any([mask(x, y) for _, mask in objects], axis=0)
    assert dm.all_in_focus[on].mean() > 3 * dm.all_in_focus[~on].mean()


def test_depth_map_has_no_rims_of_other_depths(scene):
    """Issue 15's yellow/purple rims: before, a third of the measured pixels (the background
    around each object, reached by its defocus blur, and the edges of the smaller fields of
    view) got a z up to 4 steps from both objects' (189 or 203: the ends of the stack). Left
    now: a 1-2 pixel seam along the slit layer's own field of view, which is sharp in every
    plane (z within 2 steps of the slits')."""
    _, stack, objects = scene
    vol = volume_from_stack(stack)
    dz = vol.spacing[0]
    dm = depth_map(vol, extents=plane_extents(stack))
    d = dm.depth[np.isfinite(dm.depth)]
    off = np.min([np.abs(d - z) for z, _ in objects], axis=0)
    print(f"{d.size} measured, {np.mean(off > dz + 1e-6):.1%} more than one z step off, "
          f"max {off.max():.2f}")
    assert off.max() <= 2.5 * dz
    assert np.mean(off > dz + 1e-6) < 0.15
    assert d.min() > vol.z[0] and d.max() < vol.z[-1]  # no end-of-stack depths


def _look(path) -> np.ndarray:
    img = np.asarray(Image.open(path).convert("L"), dtype=np.float64)
    assert img.std() > 10, f"{path.name} is blank"
    assert np.mean(img >= 255) < 0.05, f"{path.name} is saturated"
    assert np.mean(img <= 0) < 0.95, f"{path.name} is black"
    return img


def test_previews_are_not_blank_or_saturated(scene, tmp_path):
    _, stack, _ = scene
    written = write_previews(stack, tmp_path / "p")
    names = {p.relative_to(tmp_path / "p").as_posix() for p in written}
    assert {"contact_sheet.png", "mip.png", "all_in_focus.png", "depth.png", "depth.tif",
            "planes/z0000.png"} <= names
    for p in written:
        if p.suffix == ".png":
            _look(p)
    plane = np.asarray(Image.open(tmp_path / "p" / "planes" / "z0004.png"))
    assert plane.shape[0] >= 256  # zoomed so that small planes can be seen
    depth = tifffile.imread(tmp_path / "p" / "depth.tif")
    finite = depth[np.isfinite(depth)]
    assert finite.size and finite.min() >= 189 and finite.max() <= 203
    with pytest.raises(FileExistsError):
        write_previews(stack, tmp_path / "p")


def test_2d_stack_previews(rng, tmp_path):
    stack = random_stack(rng, n=6, four_d=False)
    written = write_previews(stack, tmp_path / "p2")
    assert [p.name for p in written] == ["xz.png", "xz_depth.png"]
    for p in written:
        _look(p)


def test_cli_refocus_info_preview(scene, tmp_path):
    from cpi_cl.files.dataset import save_dataset_npz

    ds, _, _ = scene
    data = save_dataset_npz(tmp_path / "scene.npz", ds)
    flags = ["--f", "100", "--za", "210", "--zb", "190", "--flip-b", "y", "--aperture", "50",
             "--z-range", "189", "203", "1", "--quiet"]
    out = tmp_path / "stack.ome.zarr"
    res = cli("refocus", str(data), "-o", str(out), *flags)
    assert res.returncode == 0, res.stderr
    info = json.loads(cli("info", str(out), "--json").stdout)
    assert info["format"] == "ome-zarr" and info["planes"] == 15
    assert info["z_min"] == 189 and info["z_max"] == 203 and info["z_step"] == 1
    assert len(info["levels"]) >= 2 and info["meta"]["engine"] == "opencl"
    res = cli("refocus", str(data), "-o", str(out), *flags)
    assert res.returncode == 4  # exists
    res = cli("preview", str(out), "-o", str(tmp_path / "pv"), "--json")
    assert res.returncode == 0, res.stderr
    files = json.loads(res.stdout)["files"]
    assert any(f.endswith("depth.png") for f in files)
    assert cli("preview", str(out), "-o", str(tmp_path / "pv")).returncode == 4
    text = cli("info", str(tmp_path / "scene.npz")).stdout
    assert "dataset" in text and "gamma (40, 40, 40, 40)" in text
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an exr")
    res = cli("info", str(junk))
    assert res.returncode == 2 and "not an OpenEXR" in res.stderr
    assert cli("info", str(tmp_path / "x.unknown")).returncode == 2


def test_preview_labels_never_draw_a_missing_glyph_box():
    """Pillow's bundled font has no ``µ``: labels spell it so that "z (µm)" is not drawn as
    "z (▯m)" (every character drawn must have a glyph of its own)."""
    import numpy as np

    from cpi_cl.volumes.render import _font, drawable

    font = _font(14)

    def mask(ch: str):
        m = font.getmask(ch)
        return m.size, bytes(np.asarray(m, dtype=np.uint8).ravel())

    box = mask("\uffff")
    for label in ("z (µm)", "5 µm", "190 μm", "z (mm)"):
        drawn = drawable(label, font)
        assert all(mask(ch) != box for ch in drawn if not ch.isspace()), (label, drawn)
        assert drawn in (label, label.replace("µ", "u").replace("μ", "u")), (label, drawn)
