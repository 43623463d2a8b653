"""``cpi-cl correlate``: outputs, the dataset file, exit codes, no partial output."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from cpi_cl.cli.main import EXIT_BAD_INPUT, EXIT_EXISTS, main
from cpi_cl.correlation import read_result
from cpi_cl.correlation.h5file import FORMAT_VERSION
from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset import load_dataset
from tests.helpers import rel_err


def stacks(rng, n=300, shape_a=(8, 6), shape_b=(4, 4)):
    z = rng.standard_normal(n)
    za, zb = z.reshape(-1, *[1] * len(shape_a)), z.reshape(-1, *[1] * len(shape_b))
    a = np.rint(1000 + 10 * (za + rng.standard_normal((n, *shape_a)))).astype(np.uint16)
    b = np.rint(1000 + 10 * (zb + rng.standard_normal((n, *shape_b)))).astype(np.uint16)
    return a, b


def reference(a, b, kappa=1):
    n = a.shape[0]
    fa, fb = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    ma, mb = fa.mean(0), fb.mean(0)
    return (fa - ma).T @ (fb - mb) / n + (1 - kappa) * np.outer(ma, mb)


def run_json(capsys, *argv) -> dict:
    rc = main(["correlate", *map(str, argv), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return json.loads(cap.out)


def no_leftovers(folder) -> None:
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".part")]


def test_h5_dataset_file(rng, tmp_path, capsys):
    a, b = stacks(rng)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    out = tmp_path / "g.h5"
    s = run_json(capsys, tmp_path / "a.npy", tmp_path / "b.npy", "-o", out, "--bin-a", "2",
                 "--pitch-a", "6.5", "--pitch-b", "3,4", "--chunk-frames", "64")
    assert s["output"] == str(out) and s["frames"] == 300
    assert s["gamma_shape"] == [4, 3, 4, 4] and s["pitch_a"] == [13.0, 13.0]
    assert s["compute_path"] == "numpy-blas" and "CPU" in s["path_reason"]
    assert s["frames_per_s"] > 0 and s["gflops"] > 0 and s["peak_rss"] > 0
    ds = load_dataset(out)  # what refocus reads
    assert ds.gamma.shape == (4, 3, 4, 4) and ds.pitch_a == (13.0, 13.0)
    assert ds.pitch_b == (3.0, 4.0)
    ra = a.astype(np.float64).reshape(300, 4, 2, 3, 2).sum(axis=(2, 4))
    assert rel_err(ds.gamma.reshape(12, 16), reference(ra, b)) <= 1e-4
    res = read_result(out)
    assert res.kappa == 1 and res.quantity == "gamma" and res.n_frames == 300
    assert res.compute_path == "numpy-blas"
    assert res.frame_sums_a.shape == (300,) and res.mean_b.shape == (4, 4)
    assert res.pseudo_ghost_a.shape == (4, 3)
    assert res.layout_a["bin"] == [2, 2] and res.layout_a["raw_pitch"] == [6.5, 6.5]
    assert [e["detector"] for e in res.inputs] == ["a", "b"]
    import hashlib

    assert res.inputs[0]["sha256"] == hashlib.sha256((tmp_path / "a.npy").read_bytes()
                                                     ).hexdigest()
    with h5py.File(out) as f:  # the documented layout
        assert f.attrs["cpi_cl_format_version"] == FORMAT_VERSION
        assert f["gamma"].attrs["axes"] == "ya,xa,yb,xb"
        assert "diagnostics/pseudo_ghost_b" in f and "detectors/a" in f
    no_leftovers(tmp_path)


def test_npz_output_is_refocusable(rng, tmp_path, capsys):
    a, b = stacks(rng, shape_a=(16,), shape_b=(12,))
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    out = tmp_path / "g.npz"
    s = run_json(capsys, tmp_path / "a.npy", tmp_path / "b.npy", "-o", out, "--kappa", "1")
    assert s["gamma_shape"] == [16, 12]
    ds = load_dataset(out)
    assert rel_err(ds.gamma, reference(a, b)) <= 1e-4
    with np.load(out, allow_pickle=False) as z:
        assert {"gamma", "pitch_a", "pitch_b", "mean_a", "frame_sums_b"} <= set(z.files)
    assert read_result(out).n_frames == 300
    rc = main(["refocus", str(out), "-o", str(tmp_path / "stack.npz"), "--alpha", "0.5",
               "--beta", "0.5", "--quiet"])
    assert rc == 0
    assert (tmp_path / "stack.npz").is_file()


def test_two_rois_equal_two_stacks_and_text_output(rng, tmp_path, capsys):
    a, b = stacks(rng)
    sensor = np.zeros((300, 10, 16), np.uint16)
    sensor[:, 2:10, 1:7] = a
    sensor[:, 0:4, 10:14] = b
    np.save(tmp_path / "cam.npy", sensor)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    rc = main(["correlate", str(tmp_path / "cam.npy"), "--roi-a", "1,2,6,8", "--roi-b",
               "10,0,4,4", "-o", str(tmp_path / "one.h5"), "--chunk-frames", "100"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "compute path: numpy-blas" in cap.out and "frames/s" in cap.out
    assert "frame/s" in cap.err  # the tqdm bar: frames done, rate, ETA
    run_json(capsys, tmp_path / "a.npy", tmp_path / "b.npy", "-o", tmp_path / "two.h5",
             "--chunk-frames", "100")
    one, two = read_result(tmp_path / "one.h5"), read_result(tmp_path / "two.h5")
    np.testing.assert_array_equal(one.gamma, two.gamma)
    assert one.inputs[0]["detector"] == "a+b"


def test_g2_kappa0_raw_and_opencl(rng, tmp_path, capsys):
    a, b6 = stacks(rng, shape_b=(8, 6))
    a.tofile(tmp_path / "a.raw")
    b6.tofile(tmp_path / "b.raw")
    s = run_json(capsys, tmp_path / "a.raw", tmp_path / "b.raw", "--raw-dtype", "uint16",
                 "--raw-shape", "auto,8,6", "-o", tmp_path / "k0.h5", "--kappa", "0")
    assert s["frames"] == 300
    k0 = load_dataset(tmp_path / "k0.h5").gamma.reshape(48, 48)
    assert rel_err(k0, reference(a, b6, kappa=0)) <= 1e-4
    # the raw spec applies to both inputs: a 4 x 4 stack does not match 8 x 6 frames
    _, b = stacks(rng)
    b.tofile(tmp_path / "b44.raw")
    assert main(["correlate", str(tmp_path / "a.raw"), str(tmp_path / "b44.raw"), "--raw-dtype",
                 "uint16", "--raw-shape", "300,8,6", "-o", str(tmp_path / "x.h5")]) == 2
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    s = run_json(capsys, tmp_path / "a.npy", tmp_path / "b.npy", "-o", tmp_path / "g2.h5",
                 "--g2", "--path", "opencl")
    assert s["quantity"] == "g2-1" and s["compute_path"] == "opencl"
    g2 = read_result(tmp_path / "g2.h5").gamma.reshape(48, 16)
    ma = a.reshape(300, -1).mean(0)
    mb = b.reshape(300, -1).mean(0)
    assert rel_err(g2, reference(a, b) / np.outer(ma, mb)) <= 1e-4


def test_bad_inputs_exit_2_and_leave_nothing(rng, tmp_path, capsys):
    a, b = stacks(rng)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    np.save(tmp_path / "short.npy", b[:299])
    f = a.astype(np.float32)
    f[250, 0, 0] = np.nan  # late in the stack: fails after several chunks were correlated
    np.save(tmp_path / "nan.npy", f)
    data = (tmp_path / "a.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[:-10])
    np.save(tmp_path / "i32.npy", a.astype(np.int32))
    out = tmp_path / "out.h5"
    A, B = str(tmp_path / "a.npy"), str(tmp_path / "b.npy")
    cases = [
        [A, str(tmp_path / "short.npy")],  # different frame counts
        [str(tmp_path / "nan.npy"), B, "--chunk-frames", "32"],  # NaN frame
        [str(tmp_path / "cut.npy"), B],  # truncated
        [str(tmp_path / "i32.npy"), B],  # unsupported dtype
        [A, "--roi-a", "0,0,4,4", "--roi-b", "4,4,4,8"],  # ROI outside the 6 x 8 sensor
        [A],  # one stack without ROIs
        [A, B, "--bin-a", "4"],  # 8 x 6 not divisible by 4
        [str(tmp_path / "none.npy"), B],  # missing file
        [A, B, "--memory-budget", "1M"],  # budget too small
        [A, B, "--kappa", "1", "--raw-shape", "1,2,3"],  # raw shape without dtype
    ]
    for argv in cases:
        rc = main(["correlate", *argv, "-o", str(out), "--quiet"])
        err = capsys.readouterr().err
        assert rc == EXIT_BAD_INPUT, (argv, err)
        assert "error" in err
        assert not out.exists()
        no_leftovers(tmp_path)
    assert main(["correlate", A, B, "-o", str(tmp_path / "x.tiff")]) == EXIT_BAD_INPUT
    assert main(["correlate", A, B, "-o", str(tmp_path / "nodir" / "x.h5")]) == EXIT_BAD_INPUT
    # an existing output is kept unless --overwrite
    out.write_bytes(b"precious")
    assert main(["correlate", A, B, "-o", str(out), "--quiet"]) == EXIT_EXISTS
    assert out.read_bytes() == b"precious"
    assert main(["correlate", A, B, "-o", str(out), "--quiet", "--overwrite"]) == 0
    assert load_dataset(out).gamma.shape == (8, 6, 4, 4)
    no_leftovers(tmp_path)


def test_newer_layout_version_refused(rng, tmp_path, capsys):
    a, b = stacks(rng, n=50)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    run_json(capsys, tmp_path / "a.npy", tmp_path / "b.npy", "-o", tmp_path / "g.h5")
    with h5py.File(tmp_path / "g.h5", "r+") as f:
        f.attrs["cpi_cl_format_version"] = FORMAT_VERSION + 1
    with pytest.raises(DatasetError, match="newer"):
        load_dataset(tmp_path / "g.h5")
    with pytest.raises(DatasetError, match="newer"):
        read_result(tmp_path / "g.h5")


def test_other_formats_through_the_cli(rng, tmp_path, capsys):
    import tifffile

    a, b = stacks(rng, n=120)
    with h5py.File(tmp_path / "run.h5", "w") as f:
        f.create_dataset("entry/a", data=a, chunks=(16, 8, 6))
        f.create_dataset("entry/b", data=b)
    tifffile.imwrite(tmp_path / "b.tif", b)
    ref = run_json(capsys, f"{tmp_path / 'run.h5'}::/entry/a", f"{tmp_path / 'run.h5'}::entry/b",
                   "-o", tmp_path / "h5.h5", "--max-frames", "100")
    assert ref["frames"] == 100 and ref["inputs"][0]["frames_in_file"] == 120
    tif = run_json(capsys, f"{tmp_path / 'run.h5'}::/entry/a", tmp_path / "b.tif", "-o",
                   tmp_path / "tif.h5", "--max-frames", "100")
    assert tif["frames"] == 100
    np.testing.assert_array_equal(read_result(tmp_path / "h5.h5").gamma,
                                  read_result(tmp_path / "tif.h5").gamma)
    bits = rng.random((200, 3, 20)) < 0.4
    np.save(tmp_path / "spad.npy", np.packbits(bits, axis=-1))
    s = run_json(capsys, tmp_path / "spad.npy", "--bit-packed", "20", "--roi-a", "0,0,10,3",
                 "--roi-b", "10,0,10,3", "-o", tmp_path / "spad.h5", "--bin-b", "1,2")
    assert s["gamma_shape"] == [3, 10, 3, 5]
    u = bits.astype(np.float64)
    ub = u[:, :, 10:].reshape(200, 3, 5, 2).sum(axis=3)
    g = read_result(tmp_path / "spad.h5").gamma.reshape(30, 15)
    assert rel_err(g, reference(u[:, :, :10], ub)) <= 1e-4
    # a wrong packed width is a clear error
    assert main(["correlate", str(tmp_path / "spad.npy"), "--bit-packed", "30", "--roi-a",
                 "0,0,2,2", "--roi-b", "2,0,2,2", "-o", str(tmp_path / "x.h5")]) == EXIT_BAD_INPUT
    assert "bytes per row" in capsys.readouterr().err
