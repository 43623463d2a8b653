"""The napari plugin (cpi_cl/napari/): npe2 finds its reader for every stack format the project
writes, and the layers it returns carry the stack's physical grid as written: scale, origin,
unit and the z of every plane (unequal z steps kept per plane, not resampled), the pixels
written, and the depth map written beside the stack as a second layer. Files that are not
ours get no reader. Read through npe2's reader API (no napari, no Qt); the manifest is
registered from its file, so these tests run before the package declares its entry point."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import numpy as np
import pytest

npe2 = pytest.importorskip("npe2", reason="the napari plugin tests need npe2 (pip install npe2)")

from cpi_cl.volumes import formats  # noqa: E402
from cpi_cl.volumes.stack import Plane, Stack  # noqa: E402

MANIFEST = Path(__file__).resolve().parent.parent / "cpi_cl" / "napari" / "napari.yaml"
PLUGIN = "cpi-cl"
#: the stacks' grid, as written (binary fractions: every writer stores them exactly)
UNIT, NAPARI_UNIT = "um", "micrometer"
X0, DX, NX = -1.25, 0.125, 20
Y0, DY, NY = -0.5, 0.25, 16
Z_EVEN = (190.0, 190.5, 191.0, 191.5, 192.0)
Z_UNEVEN = (190.0, 190.25, 191.0, 192.5, 195.0)
#: contrast of each plane's texture: the middle plane is the sharpest
AMPLITUDE = (0.1, 0.3, 1.0, 0.3, 0.1)
ALL_FORMATS = tuple(formats.FORMATS)
PLANE_FORMATS = tuple(n for n, f in formats.FORMATS.items() if f.kind == "planes")
#: formats whose layer data stay in the file until napari reads them
LAZY = {"ome-zarr", "hdf5", "ome-tiff", "imagej-tiff"}


def grid() -> tuple[np.ndarray, np.ndarray]:
    return X0 + np.arange(NX) * DX, Y0 + np.arange(NY) * DY


def focus_stack(z=Z_EVEN, unit: str | None = UNIT, four_d: bool = True) -> Stack:
    """Planes on one grid (so the common grid is theirs and nothing is resampled): a
    checkerboard whose contrast peaks at the middle plane, so depth from focus puts every
    measured pixel at ``z[2]``."""
    x, y = grid()
    checker = np.where((np.arange(NY)[:, None] + np.arange(NX)[None, :]) % 2, 1.0, -1.0)
    planes = []
    for k, (zk, amp) in enumerate(zip(z, AMPLITUDE, strict=True)):
        img = (2.0 + amp * checker + 0.01 * k).astype(np.float32)
        planes.append(Plane(z=zk, alpha=0.1 * k, beta=0.9, image=img if four_d else img[0],
                            x=x, y=y if four_d else None))
    meta = {"software": "cpi-cl test", "engine": "reference", "correction": True}
    if unit is not None:
        meta["unit"] = unit
    return Stack(planes, meta)


def images(stack: Stack) -> np.ndarray:
    return np.stack([np.asarray(p.image) for p in sorted(stack.planes, key=lambda p: p.z)])


def write(stack: Stack, folder: Path, fmt: str, name: str = "stack") -> Path:
    from cpi_cl.volumes.outputs import write_stack

    f = formats.FORMATS[fmt]
    if not f.available():
        pytest.skip(f"{fmt}: {', '.join(f.requires)} not installed")
    return write_stack(folder / f"{name}{f.suffixes[0]}", stack)


@pytest.fixture(scope="module")
def plugin():
    """npe2's global plugin manager with this manifest registered from its file."""
    pm = npe2.PluginManager.instance()
    ours = PLUGIN not in {m.name for m in pm.iter_manifests()}
    if ours:
        pm.register(npe2.PluginManifest.from_file(MANIFEST))
    yield pm
    if ours:
        pm.unregister(PLUGIN)


def read(path: Path) -> list[tuple]:
    """The layers npe2 reads from ``path`` with this plugin."""
    return npe2.read([str(path)], stack=False, plugin_name=PLUGIN)


def values(layer) -> np.ndarray:
    data, kwargs, _ = layer
    return np.asarray((data[0] if kwargs.get("multiscale") else data)[...])


def test_the_manifest_reads_every_registered_suffix_and_every_format_has_a_reader():
    from cpi_cl.napari.readers import OPENERS, PROBES

    mf = npe2.PluginManifest.from_file(MANIFEST)
    (reader,) = mf.contributions.readers
    assert set(reader.filename_patterns) == {f"*{s}" for s in formats.READ_SUFFIXES}
    assert reader.accepts_directories  # an OME-Zarr store is a folder
    assert set(OPENERS) == set(formats.FORMATS) and set(formats.FORMATS) <= set(PROBES)
    (command,) = mf.contributions.commands
    assert command.id == reader.command and command.python_name.startswith("cpi_cl.napari.")


@pytest.mark.parametrize("fmt", ALL_FORMATS)
def test_a_stack_opens_with_its_scale_unit_and_z(plugin, tmp_path, fmt):
    stack = focus_stack()
    path = write(stack, tmp_path, fmt)
    assert [r.plugin_name for r in plugin.iter_compatible_readers([str(path)])] == [PLUGIN]
    layers = read(path)
    assert len(layers) == 1  # no depth map beside it
    data, kw, kind = layers[0]
    assert kind == "image" and kw["name"] == "stack"
    assert kw["scale"] == (Z_EVEN[1] - Z_EVEN[0], DY, DX)
    assert kw["translate"] == (Z_EVEN[0], Y0, X0)
    assert kw["units"] == (NAPARI_UNIT,) * 3 and kw["axis_labels"] == ("z", "y", "x")
    meta = kw["metadata"]
    assert meta["z"] == list(Z_EVEN) and meta["unit"] == UNIT and meta["cpi_format"] == fmt
    assert meta["z_uniform"] and meta["z_step"] == Z_EVEN[1] - Z_EVEN[0]
    assert np.array_equal(values(layers[0]), images(stack))
    lo, hi = kw["contrast_limits"]
    assert images(stack).min() - 1e-6 <= lo < hi <= images(stack).max() + 1e-6
    if fmt in LAZY:  # the file's own arrays: napari reads the planes it shows
        first = data[0] if kw.get("multiscale") else data
        assert not isinstance(first, np.ndarray), type(first)


@pytest.mark.parametrize("fmt", ALL_FORMATS)
def test_a_single_plane_is_a_stack_of_one(plugin, tmp_path, fmt):
    one = focus_stack()
    one = Stack(one.planes[2:3], one.meta)
    (layer,) = read(write(one, tmp_path, fmt))
    _, kw, _ = layer
    assert values(layer).shape == (1, NY, NX) and np.array_equal(values(layer), images(one))
    assert kw["translate"] == (Z_EVEN[2], Y0, X0) and kw["metadata"]["z"] == [Z_EVEN[2]]


def test_ome_zarr_gives_its_pyramid(plugin, tmp_path):
    stack = focus_stack()
    (layer,) = read(write(stack, tmp_path, "ome-zarr"))
    data, kw, _ = layer
    assert kw["multiscale"] and len(data) >= 2
    shapes = [tuple(a.shape) for a in data]
    assert shapes[0] == (len(Z_EVEN), NY, NX) and shapes == sorted(shapes, reverse=True)
    assert all(s[0] == len(Z_EVEN) for s in shapes)  # the levels halve y and x, never z


@pytest.mark.parametrize("fmt", PLANE_FORMATS)
def test_unequal_z_steps_are_kept_per_plane_not_resampled(plugin, tmp_path, fmt):
    stack = focus_stack(Z_UNEVEN)
    (layer,) = read(write(stack, tmp_path, fmt))
    _, kw, _ = layer
    assert kw["metadata"]["z"] == list(Z_UNEVEN) and not kw["metadata"]["z_uniform"]
    assert kw["metadata"]["z_step"] is None
    assert kw["axis_labels"] == ("plane", "y", "x")  # the z axis counts planes
    assert kw["scale"] == (1.0, DY, DX) and kw["translate"] == (0.0, Y0, X0)
    assert kw["units"] == ("pixel", NAPARI_UNIT, NAPARI_UNIT)
    assert np.array_equal(values(layer), images(stack))  # one slice per plane, as written


def test_planes_without_z_count_planes(plugin, tmp_path):
    stack = focus_stack()
    stack = Stack([Plane(None, p.alpha, p.beta, p.image, p.x, p.y) for p in stack.planes],
                  stack.meta)
    (layer,) = read(write(stack, tmp_path, "exr"))
    _, kw, _ = layer
    assert kw["metadata"]["z"] == [None] * len(Z_EVEN) and kw["axis_labels"][0] == "plane"
    assert np.array_equal(values(layer), images(focus_stack()))  # the order given


@pytest.mark.parametrize("fmt", ["exr", "ome-zarr", "hdf5"])
def test_a_2d_gamma_stack_is_z_by_x(plugin, tmp_path, fmt):
    stack = focus_stack(four_d=False)
    (layer,) = read(write(stack, tmp_path, fmt))
    _, kw, _ = layer
    assert kw["scale"] == (Z_EVEN[1] - Z_EVEN[0], DX) and kw["translate"] == (Z_EVEN[0], X0)
    assert kw["axis_labels"] == ("z", "x") and kw["units"] == (NAPARI_UNIT,) * 2
    assert np.array_equal(values(layer), images(stack))


@pytest.mark.parametrize("fmt", ["exr", "ome-zarr", "ome-tiff", "hdf5"])
def test_a_stack_of_unknown_unit_claims_none(plugin, tmp_path, fmt):
    (layer,) = read(write(focus_stack(unit=None), tmp_path, fmt))
    _, kw, _ = layer
    assert "units" not in kw and kw["metadata"]["unit"] == "unknown"
    assert kw["scale"] == (Z_EVEN[1] - Z_EVEN[0], DY, DX)  # the numbers, without a unit


def check_depth_layer(layer, z_lo: float, z_hi: float) -> np.ndarray:
    """The depth layer is on the stack's grid, in its unit, hidden, valued in its z range."""
    depth, kw, kind = layer
    assert kind == "image" and kw["name"] == "stack depth" and not kw["visible"]
    assert kw["scale"] == (DY, DX) and kw["translate"] == (Y0, X0)
    assert kw["units"] == (NAPARI_UNIT,) * 2 and kw["metadata"]["unit"] == UNIT
    assert kw["contrast_limits"] == (z_lo, z_hi)
    depth = np.asarray(depth)
    assert depth.shape == (NY, NX)
    measured = np.isfinite(depth)
    assert measured[NY // 2, NX // 2] and not measured[0, 0]  # the rim has no whole window
    assert np.all((depth[measured] >= z_lo) & (depth[measured] <= z_hi))
    return depth


def test_a_jobs_results_open_with_their_depth_map(plugin, tmp_path):
    """A job's results folder (the service's layout): every stack file in it opens with the
    folder's depth.tif as its second layer; the depth map alone opens too."""
    from cpi_cl.volumes.results import derive, write_results

    folder = tmp_path / "results"
    manifest = write_results(focus_stack(), folder)
    for name in manifest["derived"]:
        if not name.endswith(".png"):
            derive(folder, manifest, name)
    stacks = [p for p in sorted(folder.iterdir()) if p.name.startswith("stack.")]
    assert {formats.format_of(p).name for p in stacks} >= {"exr", "npz", "hdf5", "ome-zarr",
                                                            "ome-tiff"}
    assert folder / "stack.ome.zarr.zip" in stacks  # a zipped store, read after it closed
    for path in stacks:
        stack_layer, depth_layer = read(path)
        assert np.array_equal(values(stack_layer), images(focus_stack())), path.name
        depth = check_depth_layer(depth_layer, Z_EVEN[0], Z_EVEN[-1])
        np.testing.assert_allclose(depth[np.isfinite(depth)], Z_EVEN[2], rtol=0, atol=1e-6)
    (alone,) = read(folder / "depth.tif")
    depth, kw, _ = alone
    assert kw["name"] == "depth" and kw["visible"] and kw["metadata"]["cpi_format"] == "depth-tiff"
    assert kw["units"] == (NAPARI_UNIT,) * 2
    np.testing.assert_allclose(kw["scale"], (DY, DX), rtol=1e-9)
    np.testing.assert_allclose(kw["translate"], (Y0, X0), rtol=0, atol=1e-9)
    assert np.array_equal(np.asarray(depth), np.asarray(depth_layer[0]), equal_nan=True)


def test_previews_beside_a_stack_of_unequal_z_give_its_depth_map(plugin, tmp_path):
    from cpi_cl.volumes.previews import write_previews

    stack = focus_stack(Z_UNEVEN)
    path = write(stack, tmp_path, "exr")
    write_previews(stack, tmp_path / f"{path.name}.previews")  # cpi-cl preview's folder
    stack_layer, depth_layer = read(path)
    assert stack_layer[1]["metadata"]["z"] == list(Z_UNEVEN)
    check_depth_layer(depth_layer, Z_UNEVEN[0], Z_UNEVEN[-1])


def test_a_depth_map_of_another_stack_is_not_taken(plugin, tmp_path):
    from cpi_cl.volumes.previews import write_previews

    other = focus_stack()
    other = Stack([Plane(p.z, p.alpha, p.beta, p.image, p.x + DX / 2, p.y, p.coefficients)
                   for p in other.planes], other.meta)  # half a pixel aside
    write_previews(other, tmp_path / "previews")
    assert len(read(write(focus_stack(), tmp_path, "hdf5"))) == 1


def not_ours(tmp: Path) -> list[Path]:
    """Files with our suffixes that cpi-cl did not write as stacks."""
    import h5py
    import OpenEXR
    import tifffile

    made = []
    tifffile.imwrite(p := tmp / "plain.tif", np.zeros((4, 5), np.float32))
    made.append(p)
    tifffile.imwrite(p := tmp / "plain.ome.tif", np.zeros((2, 4, 5), np.float32),
                     ome=True, photometric="minisblack", metadata={"axes": "ZYX"})
    made.append(p)
    with h5py.File(p := tmp / "gamma.h5", "w") as f:
        f["gamma"] = np.zeros((3, 3))
    made.append(p)
    np.savez(p := tmp / "gamma.npz", gamma=np.zeros((3, 3)), z=np.zeros(1))
    made.append(p)
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"Y": np.zeros((4, 5), np.float32)}).write(str(p := tmp / "render.exr"))
    made.append(p)
    (p := tmp / "text.exr").write_text("not an image")
    made.append(p)
    try:
        import zarr
    except ImportError:
        pass
    else:
        zarr.open_group(str(p := tmp / "gamma.zarr"), mode="w").create_array(
            "gamma", shape=(3, 3), dtype="float32")
        made.append(p)
    return made


def test_files_that_are_not_ours_get_no_reader(plugin, tmp_path):
    from cpi_cl.napari.readers import napari_get_reader

    for path in not_ours(tmp_path):
        assert napari_get_reader(str(path)) is None, path.name
        with pytest.raises(ValueError, match="refused|not a compatible"):
            read(path)
    assert napari_get_reader(str(tmp_path / "missing.exr")) is None
    assert napari_get_reader(str(tmp_path / "stack.png")) is None
    ours = write(focus_stack(), tmp_path, "exr")
    assert napari_get_reader(str(ours)) is not None
    assert napari_get_reader([str(ours), str(ours)]) is None  # napari's "stack these files"


def test_the_installed_distribution_declares_the_plugin():
    """With the entry point installed (pyproject's ``napari.manifest``), npe2 discovers the
    plugin without being told where its manifest is."""
    eps = [ep for dist in importlib.metadata.distributions()  # as npe2 looks for them
           if (dist.metadata["Name"] or "").replace("_", "-").lower() == PLUGIN
           for ep in dist.entry_points if ep.group == "napari.manifest"]
    if not eps:
        pytest.skip("the installed cpi-cl declares no napari.manifest entry point yet "
                    "(pyproject [project.entry-points.\"napari.manifest\"]; reinstall)")
    pm = npe2.PluginManager()
    pm.discover()
    ours = npe2.PluginManifest.from_file(MANIFEST)
    found = pm.get_manifest(PLUGIN)
    assert found.contributions.readers == ours.contributions.readers
    assert PLUGIN in {r.plugin_name for r in pm.iter_compatible_readers(["stack.exr"])}
