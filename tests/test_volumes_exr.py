"""OpenEXR multi-part stacks: round trips, the header as OpenEXR's own API shows it, bad input."""

from __future__ import annotations

import hashlib

import numpy as np
import OpenEXR
import pytest

from cpi_cl.errors import CPIError
from cpi_cl.volumes.checks import StackError
from cpi_cl.volumes.exr import read_exr, write_exr
from cpi_cl.volumes.outputs import write_stack
from tests.volumes_helpers import assert_same_planes, random_stack

LOSSLESS = ("zip", "zips", "piz", "rle", "none")


@pytest.mark.parametrize("compression", LOSSLESS)
def test_round_trip_is_bit_identical(rng, tmp_path, compression):
    stack = random_stack(rng, n=4)
    path = write_exr(tmp_path / "s.exr", stack, compression=compression)
    back = read_exr(path)
    assert_same_planes(stack, back)
    assert back.meta == stack.meta  # typed provenance survives (bool, None, float, str)


def test_header_seen_through_openexr_api(rng, tmp_path):
    stack = random_stack(rng, n=5)
    path = write_stack(tmp_path / "s.exr", stack)
    f = OpenEXR.File(str(path), separate_channels=True)
    ref = sorted(stack.planes, key=lambda p: p.z)
    assert [p.name() for p in f.parts] == [f"z{k:04d}" for k in range(5)]
    width = max(p.image.shape[1] for p in ref)
    height = max(p.image.shape[0] for p in ref)
    for part, p in zip(f.parts, ref, strict=True):
        h = part.header
        # each part its own data window (planes differ in size), one shared display window
        lo, hi = h["dataWindow"]
        assert (hi - lo + 1).tolist() == [p.image.shape[1], p.image.shape[0]]
        assert h["displayWindow"][1].tolist() == [width - 1, height - 1]
        assert h["compression"] == OpenEXR.ZIP_COMPRESSION  # the default
        assert list(part.channels) == ["Y"]
        assert part.channels["Y"].pixels.dtype == np.float32
        # doubles come back as 1-element float64 arrays: compare with the planes' own grids
        for key, want in (("cpi.z", p.z), ("cpi.x0", p.x[0]), ("cpi.dx", p.x[1] - p.x[0]),
                          ("cpi.y0", p.y[0]), ("cpi.dy", p.y[1] - p.y[0]),
                          ("cpi.alpha", p.alpha), ("cpi.beta", p.beta)):
            assert h[key].dtype == np.float64 and h[key][0] == want, key
        assert h["cpi.unit"] == "mm"
        # row 0 of the part is the smallest y
        assert np.array_equal(part.channels["Y"].pixels[0], p.image[np.argmin(p.y)])
    first = f.parts[0].header
    assert first["cpi.software"] == stack.meta["software"]
    assert first["cpi.dataset_sha256"] == stack.meta["dataset_sha256"]
    assert first["cpi.engine"] == stack.meta["engine"]
    assert first["cpi.correction"] == 1
    assert first["cpi.planes"] == 5


def test_pxr24_only_when_asked_and_lossy(rng, tmp_path):
    stack = random_stack(rng, n=2)
    path = write_exr(tmp_path / "lossy.exr", stack, compression="pxr24")
    assert OpenEXR.File(str(path), header_only=True).header()["compression"] == \
        OpenEXR.PXR24_COMPRESSION
    back = read_exr(path)
    for p, q in zip(sorted(stack.planes, key=lambda p: p.z), back.planes, strict=True):
        a, b = p.image.astype(np.float64), q.image.astype(np.float64)
        assert not np.array_equal(a, b)
        np.testing.assert_allclose(b, a, rtol=2.0**-15, atol=0)


def test_2d_stack_parts_of_height_one(rng, tmp_path):
    stack = random_stack(rng, n=3, four_d=False)
    path = write_exr(tmp_path / "s2d.exr", stack)
    f = OpenEXR.File(str(path), separate_channels=True)
    for part in f.parts:
        assert part.height() == 1 and part.header["cpi.dims"] == "x"
        assert "cpi.dy" not in part.header
    back = read_exr(path)
    assert not back.four_d
    assert_same_planes(stack, back)


def test_refocused_stack_carries_dataset_hash(tmp_path):
    from cpi_cl.refocus import refocus_stack
    from cpi_cl.scenes.demo import demo_dataset, demo_plan

    ds = demo_dataset(16)
    stack = refocus_stack(ds, demo_plan(np.array([193.0, 199.0])), "opencl")
    path = write_stack(tmp_path / "demo.exr", stack)
    header = OpenEXR.File(str(path), header_only=True).header()
    want = hashlib.sha256(np.ascontiguousarray(ds.gamma, dtype=np.float32).tobytes()).hexdigest()
    assert header["cpi.dataset_sha256"] == want
    assert header["cpi.software"].startswith("cpi-cl ")
    assert header["cpi.engine"] == "opencl"
    assert_same_planes(stack, read_exr(path))


def test_bad_input(rng, tmp_path):
    stack = random_stack(rng, n=3)
    bad = random_stack(rng, n=3)
    bad.planes[1].image[2, 3] = np.nan
    with pytest.raises(StackError, match="NaN"):
        write_stack(tmp_path / "nan.exr", bad)
    assert not (tmp_path / "nan.exr").exists()
    with pytest.raises(CPIError, match="compression"):
        write_exr(tmp_path / "c.exr", stack, compression="lzw")
    out = tmp_path / "keep.exr"
    out.write_bytes(b"keep me")
    with pytest.raises(FileExistsError):
        write_stack(out, stack)
    assert out.read_bytes() == b"keep me"
    with pytest.raises(CPIError, match="not an OpenEXR"):
        read_exr(out)
    with pytest.raises(FileNotFoundError):
        read_exr(tmp_path / "missing.exr")
    # an EXR that is not ours
    foreign = tmp_path / "foreign.exr"
    OpenEXR.File([OpenEXR.Part({}, {"Y": np.zeros((4, 4), "f")}, "a")]).write(str(foreign))
    with pytest.raises(CPIError, match="not a cpi-cl stack"):
        read_exr(foreign)
    assert not list(tmp_path.glob(".*.part"))


@pytest.mark.parametrize("keep", [0.97, 0.6, 0.2])
def test_truncated_file_is_refused(rng, tmp_path, keep):
    path = write_exr(tmp_path / "s.exr", random_stack(rng, n=4), compression="none")
    data = path.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(CPIError, match="truncated|corrupt|readable"):
        read_exr(cut)


def test_descending_coordinates_are_stored_smallest_y_first(rng, tmp_path):
    from cpi_cl.volumes.stack import Plane, Stack

    x = np.linspace(1.0, -1.0, 7)  # descending
    y = np.linspace(2.0, -2.0, 5)
    img = rng.normal(size=(5, 7)).astype(np.float32)
    stack = Stack([Plane(z=1.0, alpha=1.0, beta=0.0, image=img, x=x, y=y)], {})
    path = write_exr(tmp_path / "d.exr", stack)
    part = OpenEXR.File(str(path), separate_channels=True).parts[0]
    assert part.header["cpi.y0"][0] == -2.0 and part.header["cpi.dy"][0] > 0
    assert np.array_equal(part.channels["Y"].pixels, img[::-1, ::-1])
    back = read_exr(path).planes[0]
    np.testing.assert_allclose(back.x, x[::-1], atol=1e-15)
    np.testing.assert_allclose(back.y, y[::-1], atol=1e-15)
