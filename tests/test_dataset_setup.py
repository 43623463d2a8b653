"""Datasets carry their setup: the ``setup`` field a dataset records (preset, optics model and
the lengths that are known, flips, aperture radius), who writes it, and who uses it.

* what a file may declare is checked by the request model's rules, a hostile declaration is a
  4xx (never a 500) and leaves nothing behind;
* ``cpi-cl simulate`` records the setup it simulated, ``correlate --setup`` and the live
  acquisitions store theirs, every dataset format (npz, HDF5, Zarr, and ``rechunk`` between
  them) keeps it;
* ``cpi-cl refocus``, batch manifests and the service's jobs given no setup use the dataset's:
  the same stack as the explicit flags (expected values: a second refocus with the flags
  written out, and the library's plan of those flags), and they say so (``setup_source``);
* a dataset that records none is refocused with nothing flipped.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from cpi_cl.cli.main import main
from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset import Dataset, load_dataset, save_dataset_npz
from cpi_cl.files.dataset_files import inspect
from cpi_cl.model.optics import ArbitraryPlanes, Orientation, plan_from_model
from cpi_cl.model.setups import RecordedSetup
from cpi_cl.refocus import refocus_stack
from cpi_cl.request.requests import InputError, RefocusRequest, recorded_setup
from cpi_cl.volumes.stack import load_stack_npz

LENS = ("--f", "100", "--za", "210", "--zb", "190")
SCENE = ("--unit", "mm", "--layer", "193:dots:0.15", "--shape-a", "10,10", "--shape-b", "10,10",
         "--pitch-a", "0.2", "--pitch-b", "0.2", "--supersample", "1")
PLANES = ("--z", "192,193,195", "--engine", "host", "--quiet")


def simulate(path: Path, *setup: str) -> Path:
    assert main(["simulate", "-o", str(path), *setup, *SCENE]) == 0
    return path


def refocus(capsys, dataset: Path, out: Path, *flags: str) -> tuple[dict, list[np.ndarray]]:
    """``cpi-cl refocus --json`` with ``flags``: its summary and the planes' images."""
    capsys.readouterr()
    assert main(["refocus", str(dataset), "-o", str(out), *flags, *PLANES, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    return summary, [np.asarray(p.image) for p in load_stack_npz(out).planes]


def assert_same_images(got: list[np.ndarray], want: list[np.ndarray]) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


# --- what a dataset may declare -------------------------------------------------------------
def test_declared_setups_are_read_as_requests_read_them():
    lens = recorded_setup("single-lens")
    assert lens == RecordedSetup("single-lens", "single-lens")
    clm = recorded_setup('{"setup": "authors-clm", "optics": {"model": "clm", "f": 30, '
                         '"ma": 4.2, "mb": 0.32}}')
    # the preset's flip, resolved; its model's parameters in the model's order
    assert clm.flip_b == ("y",) and clm.flip_a == ()
    assert clm.parameters == (("f", 30.0), ("ma", 4.2), ("mb", 0.32))
    assert recorded_setup({"setup": "authors-clm", "flip_b": "none"}).flip_b == ()
    plain = recorded_setup({"optics": {"model": "arbitrary-planes", "f": 100}, "flip_b": "yx",
                            "aperture": 50})
    assert (plain.setup, plain.flip_b, plain.parameters, plain.aperture) == (
        None, ("x", "y"), (("f", 100.0),), 50.0)
    # the canonical object reads back to the same setup
    for rec in (lens, clm, plain):
        assert recorded_setup(rec.to_json()) == rec
        assert recorded_setup(json.dumps(rec.to_json())) == rec


HOSTILE = {
    "unknown preset": ("nope", "setup"),
    "unknown preset in JSON": ({"setup": "nope"}, "setup"),
    "a number for a name": ({"setup": 5}, "setup"),
    "a string for a length": ({"optics": {"model": "clm", "f": "30"}}, "f"),
    "a bool for a length": ({"optics": {"model": "single-lens", "f": True}}, "f"),
    "NaN": ('{"optics": {"model": "clm", "f": NaN}}', "f"),
    "another model's parameter": ({"optics": {"model": "clm", "za": 1.0}}, "has no za"),
    "an impossible model": ({"optics": {"model": "arbitrary-planes", "f": 100, "za": 190,
                                        "zb": 190}}, "z"),
    "a preset with another model": ({"setup": "authors-clm",
                                     "optics": {"model": "arbitrary-planes"}}, "clm"),
    "a bad axis": ({"setup": "single-lens", "flip_a": "z"}, "flip_a"),
    "a negative aperture": ({"setup": "single-lens", "aperture": -1}, "aperture"),
    "an unknown key": ({"setup": "single-lens", "mirror": 1}, "mirror"),
    "nothing": ({}, "neither"),
    "a list": ([1, 2], "object"),
    "broken JSON": ('{"setup": ', "JSON"),
    "deep nesting": ('{"a":' + "[" * 4000, "JSON"),  # past the JSON parser's recursion
    "a huge string": ("x" * 5000, "longer than"),
    "a huge name in JSON": ('{"setup": "' + "x" * 100_000 + '"}', "longer than"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_a_hostile_declared_setup_is_refused(case, tmp_path):
    value, says = HOSTILE[case]
    with pytest.raises(InputError, match=says):
        recorded_setup(value)
    # a file that records it is refused by the readers, the upload's inspection included
    text = value if isinstance(value, str) else json.dumps(value)
    path = tmp_path / "hostile.npz"
    np.savez(path, gamma=np.ones((3, 4), np.float32), pitch_a=0.2, pitch_b=0.2,
             setup=np.asarray(text))
    with pytest.raises(DatasetError):
        load_dataset(path)
    with pytest.raises(DatasetError):
        inspect(path, ".npz", "gamma", {})


# --- who writes it, and every format keeps it -------------------------------------------------
def test_simulate_records_its_setup_and_every_format_keeps_it(tmp_path, capsys):
    src = simulate(tmp_path / "a.npz", "--optics", "arbitrary-planes", *LENS, "--flip-b", "y",
                   "--aperture", "20")
    want = RecordedSetup("arbitrary-planes", None, (("f", 100.0), ("za", 210.0), ("zb", 190.0)),
                         (), ("y",), 20.0)
    assert load_dataset(src).setup == want
    with np.load(src, allow_pickle=False) as z:  # the documented field, read without cpi-cl
        assert json.loads(str(z["setup"])) == {
            "setup": None, "optics": {"model": "arbitrary-planes", "f": 100.0, "za": 210.0,
                                      "zb": 190.0},
            "flip_a": "none", "flip_b": "y", "aperture": 20.0}
    for name in ("a.h5", "a.zarr", "a.zarr.zip"):
        out = tmp_path / name
        assert main(["rechunk", str(src), str(out)]) == 0
        assert load_dataset(out).setup == want, name
        ext = ".zip" if name.endswith(".zip") else Path(name).suffix
        assert inspect(out, ext, "gamma", {})["setup"] == want.to_json(), name
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert json.loads(f.attrs["setup"]) == want.to_json()
    capsys.readouterr()
    assert main(["info", str(tmp_path / "a.zarr")]) == 0
    assert "setup: optics arbitrary-planes (f 100, za 210, zb 190), flip-a none, flip-b y" in \
        capsys.readouterr().out


def test_correlate_stores_the_setup_it_is_given(tmp_path, rng):
    frames = rng.integers(0, 100, (24, 6, 12), dtype=np.uint16)
    np.save(tmp_path / "frames.npy", frames)
    base = ["correlate", str(tmp_path / "frames.npy"), "--roi-a", "0,0,6,6", "--roi-b",
            "6,0,6,6", "--unit", "mm", "--quiet"]
    clm = ("--setup", "authors-clm", "--f", "30", "--ma", "4.2", "--mb", "0.32")
    want = RecordedSetup("clm", "authors-clm", (("f", 30.0), ("ma", 4.2), ("mb", 0.32)),
                         (), ("y",))
    for name in ("g.h5", "g.npz"):
        assert main([*base, "-o", str(tmp_path / name), *clm]) == 0
        assert load_dataset(tmp_path / name).setup == want
    with h5py.File(tmp_path / "g.h5", "r") as f:
        assert json.loads(f.attrs["setup"]) == want.to_json()
    from cpi_cl.correlation import read_result

    assert read_result(tmp_path / "g.h5").setup == want
    # out of core, tile by tile into the file: the same record
    assert main([*base, "-o", str(tmp_path / "t.h5"), "--tile-size", "2K", *clm]) == 0
    assert load_dataset(tmp_path / "t.h5").setup == want
    # given no setup flag it records none
    assert main([*base, "-o", str(tmp_path / "none.h5")]) == 0
    assert load_dataset(tmp_path / "none.h5").setup is None
    with h5py.File(tmp_path / "none.h5", "r") as f:
        assert "setup" not in f.attrs
    # flags that contradict each other are refused before any work
    assert main([*base, "-o", str(tmp_path / "bad.h5"), "--setup", "authors-clm", "--optics",
                 "arbitrary-planes"]) == 2
    assert not (tmp_path / "bad.h5").exists()


def test_a_live_acquisition_records_its_request_setup():
    from cpi_cl.server.live.inputs import LiveRequest, setup_of

    req = LiveRequest(shape_a=[8, 8], optics={"model": "clm", "f": 30.0, "ma": 4.2, "mb": 0.32},
                      z=[29.0], setup="authors-clm", flip_a="x", aperture=2.0)
    assert setup_of(req) == RecordedSetup("clm", "authors-clm",
                                          (("f", 30.0), ("ma", 4.2), ("mb", 0.32)),
                                          ("x",), ("y",), 2.0)
    plain = LiveRequest(shape_a=[8], optics={"model": "arbitrary-planes", "f": 100.0,
                                             "za": 210.0, "zb": 190.0}, z=[195.0])
    assert setup_of(plain).flip_b == () and setup_of(plain).setup is None


# --- who uses it: refocus, check-setup, batch ----------------------------------------------------
@pytest.mark.parametrize(("simulated", "explicit"), [
    (("--setup", "single-lens", *LENS), ("--setup", "single-lens", *LENS)),
    (("--optics", "arbitrary-planes", *LENS, "--flip-b", "y"),
     ("--optics", "arbitrary-planes", *LENS, "--flip-b", "y")),
    (("--optics", "arbitrary-planes", *LENS, "--flip-a", "x", "--flip-b", "xy"),
     ("--flip-a", "x", "--flip-b", "xy", *LENS)),
], ids=["single-lens", "mirrored-b", "mirrored-both"])
def test_refocus_without_setup_flags_uses_the_recorded_setup(simulated, explicit, tmp_path,
                                                             capsys):
    data = simulate(tmp_path / "d.npz", *simulated)
    given, want = refocus(capsys, data, tmp_path / "explicit.npz", *explicit)
    assert given["setup_source"] == "request"
    # only the lengths, then nothing at all: model, flips and lengths come from the dataset
    for k, flags in enumerate((LENS, ())):
        summary, got = refocus(capsys, data, tmp_path / f"recorded-{k}.npz", *flags)
        assert summary["setup_source"] == "dataset"
        assert summary["setup"] == given["setup"]
        assert_same_images(got, want)
    meta = load_stack_npz(tmp_path / "recorded-1.npz").meta
    assert meta["optics_setup_source"] == "dataset"
    assert (meta["optics_flip_a"], meta["optics_flip_b"]) == (given["setup"]["flip_a"],
                                                              given["setup"]["flip_b"])


def test_flags_replace_the_recorded_setup(tmp_path, capsys):
    data = simulate(tmp_path / "d.npz", "--optics", "arbitrary-planes", *LENS, "--flip-b", "y")
    summary, unflipped = refocus(capsys, data, tmp_path / "none.npz", *LENS, "--flip-b", "none")
    assert summary["setup_source"] == "request" and summary["setup"]["flip_b"] == "none"
    _, recorded = refocus(capsys, data, tmp_path / "rec.npz", *LENS)
    # the recorded flip does change the images: the two differ
    assert any(not np.array_equal(a, b) for a, b in zip(unflipped, recorded, strict=True))
    # another optics model than the recorded one: refused, it would take the flips as its own
    capsys.readouterr()
    assert main(["refocus", str(data), "-o", str(tmp_path / "x.npz"), "--optics",
                 "single-lens", *LENS, *PLANES]) == 2
    assert "records its setup" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_a_dataset_without_a_setup_flips_nothing(tmp_path, capsys):
    from cpi_cl.scenes.simulate import Layer, dots
    from cpi_cl.scenes.simulate import simulate as simulate_scene

    model = ArbitraryPlanes(100.0, 210.0, 190.0)
    ds = simulate_scene([Layer(dots(0.3), *model.coefficients(193.0), z=193.0)], (10, 10),
                        (10, 10), 0.2, 0.2, orientation=Orientation(flip_b=("y",)),
                        supersample=1, unit="mm")
    assert ds.setup is None
    path = save_dataset_npz(tmp_path / "bare.npz", ds)
    summary, got = refocus(capsys, path, tmp_path / "s.npz", *LENS)
    assert summary["setup_source"] == "none"
    assert (summary["setup"]["flip_a"], summary["setup"]["flip_b"]) == ("none", "none")
    want = refocus_stack(ds, plan_from_model(model, [192.0, 193.0, 195.0]), "host")
    assert_same_images(got, [np.asarray(p.image) for p in want.planes])
    capsys.readouterr()
    assert main(["refocus", str(path), "-o", str(tmp_path / "t.npz"), *LENS, *PLANES]) == 0
    assert "orientation unknown, nothing flipped" in capsys.readouterr().out


def test_check_setup_starts_from_the_recorded_setup(tmp_path, capsys):
    data = simulate(tmp_path / "d.npz", "--optics", "arbitrary-planes", *LENS, "--flip-b", "y")
    capsys.readouterr()
    assert main(["check-setup", str(data), "--z", "193", "--json", "--engine", "host"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["setup_source"] == "dataset"
    given = [c for c in report["choices"] if c["given"]]
    assert [(c["flip_a"], c["flip_b"]) for c in given] == [("none", "y")]
    assert report["best"]["flip_b"] == "y"


def test_a_batch_job_without_setup_takes_the_datasets(tmp_path):
    from cpi_cl.distributed.manifest import plan_batch, read_manifest

    data = simulate(tmp_path / "d.npz", "--optics", "arbitrary-planes", *LENS, "--flip-b", "y")
    bare = save_dataset_npz(tmp_path / "bare.npz", load_dataset(data).with_setup(None))
    (tmp_path / "m.toml").write_text(
        '[[job]]\ndataset = "d.npz"\noutput = "a.npz"\nz = [193.0]\n'
        '[[job]]\ndataset = "d.npz"\noutput = "b.npz"\nz = [193.0]\nflip_b = "none"\n'
        'optics = { model = "arbitrary-planes", f = 100.0, za = 210.0, zb = 190.0 }\n'
        '[[job]]\ndataset = "bare.npz"\noutput = "c.npz"\nz = [193.0]\n'
        'optics = { model = "arbitrary-planes", f = 100.0, za = 210.0, zb = 190.0 }\n')
    recorded, flags, none = plan_batch(read_manifest(tmp_path / "m.toml"), verify=False)
    assert bare.name == "bare.npz"
    model = ArbitraryPlanes(100.0, 210.0, 190.0)
    assert recorded.plan.planes == plan_from_model(
        model, [193.0], orientation=Orientation(flip_b=("y",))).planes
    assert recorded.plan.meta["setup_source"] == "dataset"
    assert recorded.inputs["flip_b"] == "y"  # the sidecar records what ran
    assert flags.plan.meta["setup_source"] == "request"
    assert flags.plan.planes == none.plan.planes == plan_from_model(model, [193.0]).planes
    assert none.plan.meta["setup_source"] == "none"


def test_json_inputs_resolve_as_flags_do():
    rec = recorded_setup({"setup": "authors-clm", "optics": {"model": "clm", "f": 30.0,
                                                             "ma": 4.2, "mb": 0.32}})
    clm = {"model": "clm", "f": 30.0, "ma": 4.2, "mb": 0.32}
    got = RefocusRequest.from_json({"dataset": "d", "z": [29.0]}, rec)
    want = RefocusRequest.from_json({"dataset": "d", "z": [29.0], "optics": clm,
                                     "setup": "authors-clm"})
    assert got.setup_source == "dataset" and want.setup_source == "request"
    assert (got.optics, got.setup, got.orientation) == (want.optics, want.setup,
                                                        want.orientation)
    assert got.to_plan().planes == want.to_plan().planes
    # the request's own setup or flips win over the record as a whole
    mine = RefocusRequest.from_json({"dataset": "d", "z": [29.0], "optics": clm,
                                     "flip_b": "x"}, rec)
    assert mine.setup is None and mine.orientation == Orientation((), ("x",))
    # no optics and no record to take it from
    with pytest.raises(InputError, match="optics is required"):
        RefocusRequest.from_json({"dataset": "d", "z": [29.0]})
    partial = recorded_setup({"setup": "authors-clm", "optics": {"model": "clm", "f": 30.0}})
    with pytest.raises(InputError, match="does not record ma, mb"):
        RefocusRequest.from_json({"dataset": "d", "z": [29.0]}, partial)
    # explicit coefficients take only the flips
    explicit = RefocusRequest.from_json({"dataset": "d", "optics": {
        "model": "explicit", "alpha": [0.3], "beta": [0.5]}}, rec)
    assert explicit.setup is None and explicit.orientation.flip_b == ("y",)


def test_dataset_create_checks_the_setup():
    g = np.ones((3, 4), np.float32)
    assert Dataset.create(g, 0.2, 0.2, setup="single-lens").setup.model == "single-lens"
    with pytest.raises(DatasetError, match="setup"):
        Dataset.create(g, 0.2, 0.2, setup={"setup": "nope"})
