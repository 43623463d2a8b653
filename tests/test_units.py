"""Physical units carried, not assumed.

A dataset in µm comes out in µm in every format, as read by readers that are not ours
(tifffile + ElementTree / ome-types for OME-XML, zarr (+ ome-zarr-models) for NGFF, OpenEXR, h5py,
tifffile's ImageJ metadata, numpy); a dataset without a unit is labelled unknown everywhere and
claims no physical unit where the format would otherwise imply one; ``--unit`` overrides;
``correlate --unit`` carries the unit from the frames to the refocused outputs.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from cpi_cl.cli.main import main
from cpi_cl.correlation import read_result
from cpi_cl.errors import CPIError, DatasetError
from cpi_cl.files.dataset import Dataset, load_dataset, save_dataset_npz
from cpi_cl.model.optics import ArbitraryPlanes, plan_from_model
from cpi_cl.model.units import UNITS, UNKNOWN, parse_unit
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.info import describe, summary_lines
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.stack import load_stack_npz, save_stack_npz

FORMATS = ("s.ome.tif", "s.tif", "s.ome.zarr", "s.exr", "s.h5", "s.npz")


# --- the vocabulary ----------------------------------------------------------------------------
@pytest.mark.parametrize("text, unit", [
    ("um", "um"), ("µm", "um"), ("μm", "um"), ("micron", "um"), ("microns", "um"),
    ("micrometer", "um"), ("micrometre", "um"), ("Micrometer", "um"), ("mm", "mm"),
    ("millimeter", "mm"), ("nm", "nm"), ("nanometre", "nm"), ("m", "m"), ("meter", "m"),
    ("cm", "cm"), (None, UNKNOWN), ("", UNKNOWN), ("unknown", UNKNOWN), (b"um", "um"),
])
def test_spellings_parse_to_one_canonical_unit(text, unit):
    assert parse_unit(text) == unit


@pytest.mark.parametrize("text", ["M", "MM", "furlong", "pixel", "mm2", "1e-3 m"])
def test_what_is_no_length_unit_is_refused_not_guessed(text):
    with pytest.raises(CPIError, match="unknown length unit"):
        parse_unit(text)


def test_each_format_gets_its_own_vocabulary():
    um = UNITS["um"]
    assert (um.ome, um.ngff, um.nexus, um.imagej) == ("µm", "micrometer", "um", "micron")
    assert um.ome == "\u00b5m"  # OME's UnitsLength enumeration uses the micro sign
    assert [UNITS[u].ngff for u in ("m", "mm", "nm")] == ["meter", "millimeter", "nanometer"]


# --- a µm dataset and the same data without a unit ----------------------------------------------
def _scene(unit: str | None):
    """The demo scene with every length in µm (f = 100 000 µm, 200 µm pixels): a genuine µm
    dataset, and its refocused stack (three planes, reference engine)."""
    from cpi_cl.scenes.demo import ORIENTATION, demo_dataset

    mm = demo_dataset(16)
    ds = Dataset.create(mm.gamma, 200.0, 200.0, unit=unit)
    model = ArbitraryPlanes(f=100_000.0, za=210_000.0, zb=190_000.0)
    plan = plan_from_model(model, np.array([193_000.0, 196_000.0, 199_000.0]),
                           transform="aperture", aperture_radius=50_000.0,
                           orientation=ORIENTATION)
    return ds, refocus_stack(ds, plan, "reference")


@pytest.fixture(scope="module")
def um_stack():
    return _scene("um")[1]


@pytest.fixture(scope="module")
def unknown_stack():
    return _scene(None)[1]


def _write_all(stack, folder) -> dict:
    return {name: write_stack(folder / name, stack) for name in FORMATS}


def _ome_pixels(path):
    import tifffile

    with tifffile.TiffFile(path) as tif:
        xml = tif.ome_metadata
    root = ET.fromstring(xml)
    ns = {"ome": root.tag[1:].split("}")[0]}
    return xml, root.find("ome:Image/ome:Pixels", ns), ns


def _exr_header(path) -> dict:
    import OpenEXR

    return dict(OpenEXR.File(str(path), header_only=True).parts[0].header)


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def test_a_micrometre_dataset_comes_out_in_micrometres_in_every_format(um_stack, tmp_path):
    import tifffile
    import zarr

    assert um_stack.meta["unit"] == "um"
    out = _write_all(um_stack, tmp_path)
    dx = min(abs(p.dx) for p in um_stack.planes)  # the cube's pitch: the finest plane's
    assert 10 < dx < 1000  # µm-sized pixels, not mm-sized: the numbers are µm

    _, px, ns = _ome_pixels(out["s.ome.tif"])
    for a in "XYZ":
        assert px.get(f"PhysicalSize{a}Unit") == "µm"
    assert float(px.get("PhysicalSizeZ")) == pytest.approx(3000.0)
    for plane in px.findall("ome:Plane", ns):
        assert {plane.get(f"Position{a}Unit") for a in "XYZ"} == {"µm"}

    with tifffile.TiffFile(out["s.tif"]) as tif:
        ij = tif.imagej_metadata
        xres = tif.pages.first.tags["XResolution"].value
    assert ij["unit"] == "micron" and ij["spacing"] == pytest.approx(3000.0)
    assert xres[1] / xres[0] == pytest.approx(dx, rel=1e-6)
    assert ij["Labels"][0] == "z=193000 µm"

    attrs = zarr.open_group(str(out["s.ome.zarr"]), mode="r").attrs.asdict()
    assert [a["unit"] for a in attrs["multiscales"][0]["axes"]] == ["micrometer"] * 3

    assert all(_text(h) == "um" for h in [_exr_header(out["s.exr"])["cpi.unit"]])

    with h5py.File(out["s.h5"], "r") as f:
        assert _text(f.attrs["unit"]) == "um"
        data = f["entry/data"]
        assert [_text(data[a].attrs["units"]) for a in "zyx"] == ["um"] * 3
        assert _text(f["planes/z0000/x"].attrs["units"]) == "um"
        assert _text(data["x"].attrs["long_name"]) == "x (µm)"

    with np.load(out["s.npz"], allow_pickle=False) as z:
        assert str(z["meta_unit"]) == "um"


def test_ome_xml_of_a_micrometre_stack_is_valid_for_ome_types(um_stack, tmp_path):
    ome_types = pytest.importorskip("ome_types", reason="ome-types not installed (optional)")
    xml, _, _ = _ome_pixels(write_stack(tmp_path / "s.ome.tif", um_stack))
    pixels = ome_types.from_xml(xml).images[0].pixels
    assert pixels.physical_size_x_unit.value == "µm"


def test_ome_zarr_of_a_micrometre_stack_validates_as_ngff(um_stack, tmp_path):
    models = pytest.importorskip("ome_zarr_models.v04",
                                 reason="ome-zarr-models not installed (optional)")
    import zarr

    path = write_stack(tmp_path / "s.ome.zarr", um_stack)
    image = models.Image.from_zarr(zarr.open_group(str(path), mode="r"))
    axes = image.attributes.multiscales[0].axes
    assert [a.unit for a in axes] == ["micrometer"] * 3


def test_the_same_physical_pitch_in_mm_and_in_um_differs_by_1000(tmp_path):
    """What Fiji reads: the demo's mm stack and the µm scene have the same physical pixel."""
    from cpi_cl.scenes.demo import demo_dataset, demo_plan

    mm_stack = refocus_stack(demo_dataset(16), demo_plan(np.array([193.0, 196.0, 199.0])),
                             "reference")
    assert mm_stack.meta["unit"] == "mm"
    _, um = _scene("um")
    sizes = {}
    for name, st in (("mm", mm_stack), ("um", um)):
        _, px, _ = _ome_pixels(write_stack(tmp_path / f"{name}.ome.tif", st))
        sizes[name] = (float(px.get("PhysicalSizeX")), px.get("PhysicalSizeXUnit"))
    assert sizes["mm"][1] == "mm" and sizes["um"][1] == "µm"
    assert sizes["um"][0] == pytest.approx(1000 * sizes["mm"][0], rel=1e-5)


def test_a_dataset_without_unit_is_labelled_unknown_and_claims_none(unknown_stack, tmp_path):
    import tifffile
    import zarr

    assert unknown_stack.meta["unit"] == UNKNOWN
    out = _write_all(unknown_stack, tmp_path)

    xml, px, ns = _ome_pixels(out["s.ome.tif"])
    # no PhysicalSize* at all: OME's default unit is µm, so a bare number would claim µm
    assert not [k for k in px.attrib if k.startswith("PhysicalSize")]
    assert not [k for p in px.findall("ome:Plane", ns) for k in p.attrib
                if k.startswith("Position")]
    assert "mm" not in json.dumps(dict(px.attrib))
    with tifffile.TiffFile(out["s.tif"]) as tif:
        assert tif.imagej_metadata["unit"] == UNKNOWN
    attrs = zarr.open_group(str(out["s.ome.zarr"]), mode="r").attrs.asdict()
    assert all("unit" not in a for a in attrs["multiscales"][0]["axes"])
    assert _text(_exr_header(out["s.exr"])["cpi.unit"]) == UNKNOWN
    with h5py.File(out["s.h5"], "r") as f:
        assert _text(f.attrs["unit"]) == UNKNOWN
        assert all("units" not in f["entry/data"][a].attrs for a in "zyx")
        assert "units" not in f["planes/z0000/x"].attrs
    with np.load(out["s.npz"], allow_pickle=False) as z:
        assert str(z["meta_unit"]) == UNKNOWN
    for name, p in out.items():  # and our own readers say so
        d = describe(p)
        assert d["unit"] == UNKNOWN, name
        assert any("length unit: unknown" in line for line in summary_lines(d)), name


def test_an_unknown_unit_ome_zarr_still_validates_as_ngff(unknown_stack, tmp_path):
    models = pytest.importorskip("ome_zarr_models.v04",
                                 reason="ome-zarr-models not installed (optional)")
    import zarr

    path = write_stack(tmp_path / "s.ome.zarr", unknown_stack)
    models.Image.from_zarr(zarr.open_group(str(path), mode="r"))


def test_our_readers_give_back_the_unit(um_stack, tmp_path):
    from cpi_cl.volumes.read import read_stack

    for name, p in _write_all(um_stack, tmp_path).items():
        assert describe(p)["unit"] == "um", name
        assert read_stack(p).unit == "um", name


# --- datasets: npz, HDF5, old files, hostile values ---------------------------------------------
def test_dataset_unit_round_trips_and_files_without_unit_read_as_unknown(tmp_path):
    ds = Dataset.create(np.ones((4, 4), np.float32), 13.0, 13.0, unit="µm")
    assert ds.unit == "um"
    assert load_dataset(save_dataset_npz(tmp_path / "u.npz", ds)).unit == "um"
    np.savez(tmp_path / "old.npz", gamma=np.ones((4, 4)), pitch_a=1.0, pitch_b=1.0)
    assert load_dataset(tmp_path / "old.npz").unit == UNKNOWN
    with np.load(save_dataset_npz(tmp_path / "n.npz", ds.with_unit(None))) as z:
        assert "unit" not in z.files  # no unit is written as no unit, not as a guess


@pytest.mark.parametrize("where", ["root", "gamma"])
def test_hdf5_dataset_unit_attribute_on_root_or_gamma(tmp_path, where):
    p = tmp_path / "g.h5"
    with h5py.File(p, "w") as f:
        g = f.create_dataset("gamma", data=np.ones((3, 5), np.float32))
        f.attrs.update({"pitch_a": 13.0, "pitch_b": 13.0})
        (f if where == "root" else g).attrs["unit"] = "micron"
    assert load_dataset(p).unit == "um"


@pytest.mark.parametrize("value, match", [
    ("furlong", "unknown dataset length unit"), ("u" * 5000, "longer than"),
    (np.float64(1e-6), "must be one string"), (np.array(["mm", "um"]), "must be one string"),
])
def test_a_hostile_unit_in_an_npz_is_refused(tmp_path, value, match):
    np.savez(tmp_path / "bad.npz", gamma=np.ones((4, 4)), pitch_a=1.0, pitch_b=1.0, unit=value)
    with pytest.raises(DatasetError, match=match):
        load_dataset(tmp_path / "bad.npz")


@pytest.mark.parametrize("value, match", [
    (1e-6, "must be a string"), ("x" * 300, "longer than"), ("parsec", "unknown dataset"),
])
def test_a_hostile_unit_in_hdf5_is_refused(tmp_path, value, match):
    p = tmp_path / "bad.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("gamma", data=np.ones((3, 5), np.float32))
        f.attrs.update({"pitch_a": 1.0, "pitch_b": 1.0, "unit": value})
    with pytest.raises(DatasetError, match=match):
        load_dataset(p)


def test_a_stack_npz_without_unit_reads_as_unknown(um_stack, tmp_path):
    from cpi_cl.volumes.stack import Stack

    old = Stack(um_stack.planes, {k: v for k, v in um_stack.meta.items() if k != "unit"})
    assert load_stack_npz(save_stack_npz(tmp_path / "old.npz", old)).unit == UNKNOWN
    assert load_stack_npz(save_stack_npz(tmp_path / "new.npz", um_stack)).unit == "um"


# --- the command line ---------------------------------------------------------------------------
REFOCUS = ["--engine", "reference", "--quiet", "--optics", "arbitrary-planes", "--f", "100000",
           "--za", "210000", "--zb", "190000", "--z", "193000,196000", "--aperture", "50000",
           "--flip-b", "y"]


def _run(capsys, *argv) -> str:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return cap.out


def test_info_of_a_dataset_says_its_unit_or_that_it_has_none(tmp_path, capsys):
    ds, _ = _scene(None)
    save_dataset_npz(tmp_path / "none.npz", ds)
    save_dataset_npz(tmp_path / "um.npz", ds.with_unit("um"))
    text = _run(capsys, "info", tmp_path / "none.npz")
    assert "length unit: unknown" in text and "--unit" in text
    assert json.loads(_run(capsys, "info", tmp_path / "none.npz", "--json"))["unit"] == UNKNOWN
    text = _run(capsys, "info", tmp_path / "um.npz")
    assert "lengths in µm" in text and "pitch_b [200.0, 200.0] µm" in text


def test_refocus_unit_overrides_the_datasets(tmp_path, capsys):
    ds, _ = _scene(None)
    save_dataset_npz(tmp_path / "none.npz", ds)
    save_dataset_npz(tmp_path / "um.npz", ds.with_unit("um"))
    _run(capsys, "refocus", tmp_path / "none.npz", "-o", tmp_path / "a.ome.tif", *REFOCUS,
         "--unit", "micron")
    _, px, _ = _ome_pixels(tmp_path / "a.ome.tif")
    assert px.get("PhysicalSizeXUnit") == "µm"
    _run(capsys, "refocus", tmp_path / "um.npz", "-o", tmp_path / "b.h5", *REFOCUS,
         "--unit", "nm")
    with h5py.File(tmp_path / "b.h5", "r") as f:
        assert _text(f["entry/data/x"].attrs["units"]) == "nm"
    _run(capsys, "refocus", tmp_path / "um.npz", "-o", tmp_path / "c.exr", *REFOCUS)
    assert _text(_exr_header(tmp_path / "c.exr")["cpi.unit"]) == "um"


def test_a_bad_unit_flag_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["refocus", str(tmp_path / "x.npz"), "-o", str(tmp_path / "x.exr"), "--unit",
              "furlong"])
    assert exc.value.code == 2
    assert "unknown length unit 'furlong'" in capsys.readouterr().err


def test_correlate_unit_carries_through_to_the_refocused_files(rng, tmp_path, capsys):
    """Frames with 13 µm pixels (the authors' sensor) -> correlate --unit um -> refocus."""
    import zarr

    n = 200
    a = rng.poisson(50, size=(n, 8, 8)).astype(np.uint16)
    b = rng.poisson(50, size=(n, 8, 8)).astype(np.uint16)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    for out in ("g.h5", "g.npz"):
        s = json.loads(_run(capsys, "correlate", tmp_path / "a.npy", tmp_path / "b.npy", "-o",
                            tmp_path / out, "--pitch-a", "13", "--pitch-b", "13", "--unit",
                            "µm", "--json", "--no-hash"))
        assert s["unit"] == "um"
        assert load_dataset(tmp_path / out).unit == "um"
        assert read_result(tmp_path / out).unit == "um"
    with h5py.File(tmp_path / "g.h5", "r") as f:
        assert _text(f.attrs["unit"]) == "um"
    _run(capsys, "refocus", tmp_path / "g.h5", "-o", tmp_path / "r.ome.zarr", "--engine",
         "reference", "--quiet", "--optics", "arbitrary-planes", "--f", "30000", "--za",
         "33000", "--zb", "29000", "--z", "30000,31000")
    attrs = zarr.open_group(str(tmp_path / "r.ome.zarr"), mode="r").attrs.asdict()
    assert [ax["unit"] for ax in attrs["multiscales"][0]["axes"]] == ["micrometer"] * 3
    # and without --unit, nothing is claimed
    _run(capsys, "correlate", tmp_path / "a.npy", tmp_path / "b.npy", "-o", tmp_path / "x.h5",
         "--quiet", "--no-hash")
    assert load_dataset(tmp_path / "x.h5").unit == UNKNOWN
    with h5py.File(tmp_path / "x.h5", "r") as f:
        assert "unit" not in f.attrs


def test_simulate_unit_is_recorded(tmp_path, capsys):
    _run(capsys, "simulate", "-o", tmp_path / "s.npz", "--optics", "arbitrary-planes", "--f",
         "100000", "--za", "210000", "--zb", "190000", "--layer", "195000:slits", "--shape-a",
         "8", "--shape-b", "8", "--pitch-a", "200", "--pitch-b", "200", "--unit", "um")
    assert load_dataset(tmp_path / "s.npz").unit == "um"


def test_the_demo_dataset_says_mm():
    from cpi_cl.scenes.demo import demo_dataset

    assert demo_dataset(8).unit == "mm"


# --- the service's dataset inspection -----------------------------------------------------------
def test_service_inspection_reports_the_unit(tmp_path):
    from cpi_cl.files.dataset_files import check_metadata, inspect, load_gamma

    ds = Dataset.create(np.ones((4, 4), np.float32), 13.0, 13.0, unit="um")
    p = save_dataset_npz(tmp_path / "g.npz", ds)
    assert inspect(p, ".npz", "gamma", {})["unit"] == "um"
    bare = save_dataset_npz(tmp_path / "n.npz", ds.with_unit(None))
    assert inspect(bare, ".npz", "gamma", {})["unit"] == UNKNOWN
    info = inspect(bare, ".npz", "gamma", check_metadata(".npz", "gamma", {"unit": "nm"}))
    assert info["unit"] == "nm" and load_gamma(bare, info).unit == "nm"
    np.save(tmp_path / "g.npy", np.ones((4, 4), np.float32))
    extra = check_metadata(".npy", "gamma", {"pitch_a": "13", "pitch_b": "13", "unit": "µm"})
    info = inspect(tmp_path / "g.npy", ".npy", "gamma", extra)
    assert info["unit"] == "um" and load_gamma(tmp_path / "g.npy", info).unit == "um"
    with pytest.raises(DatasetError, match="unknown metadata unit"):
        check_metadata(".npz", "gamma", {"unit": "furlong"})


def test_the_service_carries_the_unit_from_upload_to_results(tmp_path):
    """A real ``cpi-cl serve``: a µm .npz (unit in the file) and a bare .npy gamma (unit in the
    upload metadata) come back from refocus jobs labelled µm; the dataset description says so;
    a job's ``unit`` input overrides the dataset's."""
    from cpi_cl.clients.client import Client
    from tests.server_fixtures import Server, make_token

    ds, _ = _scene("um")
    npz = save_dataset_npz(tmp_path / "um.npz", ds)
    np.save(tmp_path / "bare.npy", ds.gamma)
    data = tmp_path / "data"
    data.mkdir()
    token = make_token(data, "alice")
    optics = {"model": "arbitrary-planes", "f": 100_000.0, "za": 210_000.0, "zb": 190_000.0}
    with Server(data, workers=1) as srv:
        c = Client(srv.url, token, url_store=tmp_path / "tus.json")
        ids = [c.upload(npz),
               c.upload(tmp_path / "bare.npy",
                        metadata={"pitch_a": "200", "pitch_b": "200", "unit": "micron"})]
        for k, dataset in enumerate(ids):
            assert c.dataset(dataset)["unit"] == "um"
            job = c.submit(dataset, optics=optics, z=[193_000.0, 196_000.0], flip_b="y",
                           aperture=50_000.0)
            c.wait(job, progress=False, timeout=180)
            with np.load(c.download(job, tmp_path / f"s{k}.npz"), allow_pickle=False) as z:
                assert str(z["meta_unit"]) == "um"
        job = c.submit(ids[0], optics=optics, z=[193_000.0], flip_b="y", unit="nm")
        c.wait(job, progress=False, timeout=180)  # the job's unit overrides the dataset's
        with np.load(c.download(job, tmp_path / "nm.npz"), allow_pickle=False) as z:
            assert str(z["meta_unit"]) == "nm"


def test_previews_label_lengths_with_the_units_symbol():
    """Scale bars, colour bars and plane titles are read by people: µm, not the key ``um``."""
    from cpi_cl.volumes.previews import plane_title
    from cpi_cl.volumes.render import format_length
    from cpi_cl.volumes.stack import Plane

    assert format_length(5, "um") == "5 µm"
    assert format_length(2, "unknown") == "2 unknown unit"
    plane = Plane(z=193000.0, alpha=1.0, beta=0.0, image=np.zeros((2, 2), np.float32),
                  x=np.arange(2.0), y=np.arange(2.0))
    assert plane_title(plane, 0, "um") == "z = 193000 µm"


def test_cpi_cl_optics_labels_every_length_with_its_unit(tmp_path, capsys):
    """``cpi-cl optics``: z, FOV, dx and dt carry the unit of the pitches (``--unit``, else
    the dataset's), the ratios (alpha, beta, p1, p2) none; with no unit known the table says
    so instead of showing bare lengths as if they had one."""
    flags = ["optics", "--f", "100", "--za", "210", "--zb", "190", "--z", "190,200",
             "--shape-a", "20", "--shape-b", "20", "--pitch-a", "0.2", "--pitch-b", "0.2"]
    assert main([*flags, "--unit", "mm"]) == 0
    header = capsys.readouterr().out.splitlines()[0].split()
    assert " ".join(header).startswith("z (mm) alpha beta p1 p2 FOV (mm) dx (mm) dt (mm)")
    assert main([*flags, "--unit", "micron", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["unit"] for r in rows] == ["um", "um"]
    ds = Dataset.create(np.zeros((20, 20), np.float32), 0.2, 0.2, unit="um")
    path = save_dataset_npz(tmp_path / "d.npz", ds)
    assert main(["optics", "--f", "100", "--za", "210", "--zb", "190", "--z", "190",
                 "--dataset", str(path)]) == 0
    assert "z (µm)" in capsys.readouterr().out.splitlines()[0]
    assert main(flags) == 0
    out = capsys.readouterr().out.splitlines()
    assert "(mm)" not in out[0] and "(µm)" not in out[0]
    assert "--unit" in out[-1] and "unit of the pitches" in out[-1]
