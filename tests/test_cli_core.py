"""The ``cpi-cl`` command line, run as a real subprocess: simulate, optics, refocus, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from cpi_cl.files.dataset import Dataset, load_dataset, save_dataset_npz
from cpi_cl.model.optics import ArbitraryPlanes, plan_from_model
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.helpers import rel_err

FIG1_FLAGS = ["--optics", "arbitrary-planes", "--f", "100", "--za", "210", "--zb", "190"]


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, "-m", "cpi_cl.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"cpi-cl {' '.join(args)} -> {proc.returncode}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def fig1_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "fig1.npz"
    cli(
        "simulate",
        "-o",
        str(path),
        *FIG1_FLAGS,
        "--layer",
        "195:slits:0.2,1.0,5",
        "--shape-a",
        "50",
        "--shape-b",
        "50",
        "--pitch-a",
        "0.2",
        "--pitch-b",
        "0.2",
        "--aperture",
        "50",
    )
    return path


def test_optics_json_has_the_fixed_keys():
    out = cli(
        "optics",
        *FIG1_FLAGS,
        "--z",
        "195",
        "--shape-a",
        "50",
        "--shape-b",
        "50",
        "--pitch-a",
        "0.2",
        "--pitch-b",
        "0.2",
        "--json",
    ).stdout
    rows = json.loads(out)
    assert len(rows) == 1
    row = rows[0]
    for key in ("alpha", "beta", "p1", "p2", "fov", "dx", "dt"):
        assert key in row
    assert row["alpha"] == pytest.approx(0.275)
    assert row["beta"] == pytest.approx(0.675)
    assert row["p1"] == pytest.approx(-10.45)
    assert row["p2"] == pytest.approx(9.45)
    assert row["fov"] == pytest.approx(0.275 * 10 + 0.675 * 10)
    assert row["dx"] == pytest.approx(np.hypot(0.275 * 0.2, 0.675 * 0.2))


def test_optics_table_and_negative_numbers_with_equals():
    out = cli(
        "optics",
        "--alpha=-0.3,0.2",
        "--beta=0.5,-0.7",
        "--shape-a",
        "20,30",
        "--shape-b",
        "25,15",
        "--pitch-a",
        "0.1",
        "--pitch-b",
        "0.2,0.3",
        "--json",
    ).stdout
    rows = json.loads(out)
    assert [r["alpha"] for r in rows] == [-0.3, 0.2]
    assert [r["beta"] for r in rows] == [0.5, -0.7]
    assert "y" in rows[0]
    table = cli(
        "optics",
        "--alpha=-0.3",
        "--beta=0.5",
        "--shape-a",
        "20",
        "--shape-b",
        "25",
        "--pitch-a",
        "0.1",
        "--pitch-b",
        "0.2",
    ).stdout
    assert "alpha" in table.splitlines()[0] and "-0.3" in table


def test_refocus_cli_equals_library(fig1_file, tmp_path):
    out = tmp_path / "stack.npz"
    res = cli(
        "refocus",
        str(fig1_file),
        "-o",
        str(out),
        *FIG1_FLAGS,
        "--z",
        "193,195,197",
        "--aperture",
        "50",
        "--json",
    )
    summary = json.loads(res.stdout)
    assert summary["planes"] == 3 and Path(summary["output"]) == out
    stack = load_stack_npz(out)
    ds = load_dataset(fig1_file)
    ref = refocus_stack(
        ds,
        plan_from_model(
            ArbitraryPlanes(100, 210, 190), [193, 195, 197], aperture_radius=50.0, four_d=False
        ),
        "reference",
    )
    with np.load(out) as f:
        assert sorted(k for k in f.files if not k.startswith("meta_")) == sorted(
            ["z", "alpha", "beta"] + [f"{k}_{i:04d}" for k in ("image", "x") for i in range(3)]
        )
        np.testing.assert_allclose(f["z"], [193, 195, 197])
    for p, r in zip(stack.planes, ref.planes, strict=True):
        assert rel_err(p.image, r.image) < 1e-5
        np.testing.assert_allclose(p.x, r.x)


def test_refocus_cli_4d_range_explicit_and_transforms(tmp_path, rng):
    ds = Dataset.create(
        rng.normal(size=(6, 7, 5, 8)).astype(np.float32), (0.2, 0.3), 0.25, offset_a=(0.1, 0.0)
    )
    data = save_dataset_npz(tmp_path / "g4.npz", ds)
    out = tmp_path / "s.npz"
    cli(
        "refocus",
        str(data),
        "-o",
        str(out),
        *FIG1_FLAGS,
        "--z-range",
        "192",
        "198",
        "3",
        "--transform",
        "rotation",
        "--no-correction",
        "--quiet",
    )
    st = load_stack_npz(out)
    assert [p.z for p in st.planes] == [192.0, 195.0, 198.0]
    assert st.planes[0].image.ndim == 2 and st.planes[0].y is not None
    out2 = tmp_path / "s2.npz"
    cli(
        "refocus",
        str(data),
        "-o",
        str(out2),
        "--alpha=-0.3,0.4",
        "--beta=0.6,-0.2",
        "--c",
        "1",
        "--d",
        "3",
        "--engine",
        "reference",
        "--quiet",
        "--flip-b",
        "y",
    )
    st2 = load_stack_npz(out2)
    assert [p.alpha for p in st2.planes] == [-0.3, 0.4]


def test_refocus_reads_hdf5_with_attributes(tmp_path, rng):
    g = rng.normal(size=(20, 30)).astype(np.float32)
    path = tmp_path / "g.h5"
    with h5py.File(path, "w") as f:
        f["gamma"] = g
        f.attrs["pitch_a"] = 0.2
        f.attrs["pitch_b"] = 0.3
    out = tmp_path / "s.npz"
    cli("refocus", str(path), "-o", str(out), "--alpha", "0.4", "--beta", "0.6", "--quiet")
    assert load_stack_npz(out).planes[0].image.ndim == 1


BAD_CASES = {
    "nan": lambda g: np.where(np.arange(g.size).reshape(g.shape) == 3, np.nan, g),
    "inf": lambda g: np.where(np.arange(g.size).reshape(g.shape) == 5, np.inf, g),
    "3d": lambda g: g[:, :, None],
    "empty": lambda g: g[:0],
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_gamma_is_refused_with_a_message(tmp_path, rng, case):
    g = BAD_CASES[case](rng.normal(size=(10, 12)).astype(np.float32))
    path = tmp_path / "bad.npz"
    np.savez(path, gamma=g, pitch_a=0.2, pitch_b=0.2)
    out = tmp_path / "s.npz"
    res = cli("refocus", str(path), "-o", str(out), "--alpha", "0.4", "--beta", "0.6", check=False)
    assert res.returncode == 2, res.stderr
    assert "gamma" in res.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--alpha", "0.4", "--beta", "0.6", "--c", "0.8", "--d", "1.2"], "singular"),
        (["--alpha=nan", "--beta", "0.6"], "finite"),
        (["--alpha", "0.4,0.5", "--beta", "0.6"], "beta"),
        ([*FIG1_FLAGS, "--z-range", "195", "190", "1"], "no planes"),
        ([*FIG1_FLAGS, "--z-range", "0", "1e9", "1"], "limit"),
        ([*FIG1_FLAGS], "--z"),
        (["--optics", "clm", "--f", "30", "--z", "28"], "--ma"),
        ([*FIG1_FLAGS, "--z", "195", "--aperture", "1e12"], "limit"),
        ([*FIG1_FLAGS, "--z", "195", "--aperture=-5"], "radius"),
    ],
)
def test_bad_geometry_is_refused(fig1_file, tmp_path, flags, message):
    out = tmp_path / "s.npz"
    res = cli("refocus", str(fig1_file), "-o", str(out), *flags, check=False)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr
    assert not out.exists()


def test_bad_pitch_and_missing_keys(tmp_path, rng):
    g = rng.normal(size=(10, 12)).astype(np.float32)
    for name, kwargs, message in (
        ("neg", {"pitch_a": -0.2, "pitch_b": 0.2}, "positive"),
        ("missing", {"pitch_a": 0.2}, "pitch_b"),
    ):
        path = tmp_path / f"{name}.npz"
        np.savez(path, gamma=g, **kwargs)
        res = cli(
            "refocus",
            str(path),
            "-o",
            str(tmp_path / "s.npz"),
            "--alpha",
            "0.4",
            "--beta",
            "0.6",
            check=False,
        )
        assert res.returncode == 2 and message in res.stderr, res.stderr


def test_truncated_and_hostile_files(tmp_path, rng):
    good = save_dataset_npz(
        tmp_path / "good.npz",
        Dataset.create(rng.normal(size=(30, 30)).astype(np.float32), 0.2, 0.2),
    )
    data = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all" * 10)
    np.savez(
        tmp_path / "obj.npz", gamma=np.array([{"a": 1}], dtype=object), pitch_a=0.2, pitch_b=0.2
    )
    for name in ("trunc.npz", "junk.npz", "obj.npz", "missing.npz", "good.txt"):
        if name == "good.txt":
            (tmp_path / name).write_text("x")
        res = cli(
            "refocus",
            str(tmp_path / name),
            "-o",
            str(tmp_path / "s.npz"),
            "--alpha",
            "0.4",
            "--beta",
            "0.6",
            check=False,
        )
        assert res.returncode == 2, (name, res.stderr)
        assert "Traceback" not in res.stderr, (name, res.stderr)


def test_existing_output_needs_overwrite_and_bad_extension(fig1_file, tmp_path):
    out = tmp_path / "s.npz"
    out.write_bytes(b"keep me")
    res = cli(
        "refocus", str(fig1_file), "-o", str(out), "--alpha", "0.4", "--beta", "0.6", check=False
    )
    assert res.returncode == 4 and out.read_bytes() == b"keep me"
    res = cli(
        "refocus",
        str(fig1_file),
        "-o",
        str(tmp_path / "s.unknownext"),
        "--alpha",
        "0.4",
        "--beta",
        "0.6",
        check=False,
    )
    assert res.returncode == 2 and "format" in res.stderr


def test_demo_runs_and_reports(tmp_path):
    res = cli("demo", "--out", str(tmp_path / "demo"), "--size", "24", "--json")
    summary = json.loads(res.stdout)
    assert summary["planes"] > 5
    for p in summary["outputs"]:
        assert Path(p).is_file()


def test_outputs_get_the_umask_mode_not_0600(fig1_file, tmp_path):
    import os
    import stat

    out = tmp_path / "s.npz"
    cli("refocus", str(fig1_file), "-o", str(out), "--alpha", "0.4", "--beta", "0.6", "--quiet")
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask
    assert not list(tmp_path.glob(".s.npz.*"))  # no temporary left behind


HEAVY = ("scipy", "cpi_cl.server", "fastapi", "uvicorn", "dask", "distributed", "tifffile", "zarr",
         "h5py", "OpenEXR", "pyopencl", "PIL", "requests")


@pytest.mark.parametrize("argv", [["--version"], ["refocus", "--help"], ["optics", "--help"]])
def test_a_command_imports_only_what_it_uses(argv):
    """Building the parser for one subcommand must not import the others' dependencies (the
    demo pulled in SciPy and the server for every refocus: 0.9 s of a cold run)."""
    code = ("import sys\nfrom cpi_cl.cli.main import main\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
            "print(sorted({m.split('.')[0] for m in sys.modules}\n"
            "             | {m for m in sys.modules if m == 'cpi_cl.server'}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parent.parent)
    assert r.returncode == 0, r.stderr
    loaded = set(json.loads(r.stdout.strip().splitlines()[-1].replace("'", '"')))
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_a_refocus_loads_no_correlator(fig1_file, tmp_path):
    """``cpi-cl refocus`` sizes memory with ``cpi_cl.system.memory``; the correlation
    package's correlators (and what they import) stay unloaded (60 ms of its start-up)."""
    argv = ["refocus", str(fig1_file), "-o", str(tmp_path / "s.npz"), "--alpha", "0.4",
            "--beta", "0.6", "--quiet", "--memory-budget", "1G"]
    code = ("import sys\nfrom cpi_cl.cli.main import main\n"
            f"rc = main({argv!r})\n"
            "print(sorted(m for m in sys.modules if m.startswith(('cpi_cl.correlation',\n"
            "                                                   'cpi_cl.system'))))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=Path(__file__).resolve().parent.parent)
    assert r.returncode == 0, r.stderr
    loaded = json.loads(r.stdout.strip().splitlines()[-1].replace("'", '"'))
    assert (tmp_path / "s.npz").is_file()
    assert "cpi_cl.system.memory" in loaded
    assert not {"cpi_cl.correlation.correlator", "cpi_cl.correlation.binary"} & set(loaded)


def test_every_command_is_registered_for_help():
    r = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0
    from cpi_cl.cli.main import COMMANDS

    for name in COMMANDS:
        assert f"    {name} " in r.stdout or f"    {name}\n" in r.stdout, name


def test_a_negative_number_taken_for_a_flag_names_the_equals_form():
    r = subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "refocus", "x.npz", "-o",
                        "o.exr", "--alpha", "-0.3,0.2", "--beta", "1"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    assert "--alpha: expected one argument" in r.stderr and "--alpha=-0.3,0.2" in r.stderr
