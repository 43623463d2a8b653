"""Correlation split into frame ranges: partial co-moments merged exactly equal the
single-process correlation, through the library, the Dask tasks, and a ``reconstruct`` job on a
real Dask cluster (a ``dask scheduler`` and two ``dask worker --nthreads 1``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import requests

from cpi_cl.correlation import ArraySource, Binning, Roi, correlate_arrays, resolve_layout
from cpi_cl.correlation.partial import (
    correlate_range,
    finalize_partial,
    load_partial,
    merge_partial_files,
    merge_partials,
    save_partial,
)
from cpi_cl.distributed.paths import PathOutsideRoot
from cpi_cl.distributed.tasks import (
    Cancelled,
    FrameChunkSpec,
    chunk_ranges,
    correlate_frame_chunk,
    frame_chunk_size,
    merge_frame_chunks,
    partial_name,
)
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import load_dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.distributed_fixtures import assert_same_stack, register_frames
from tests.helpers import rel_err
from tests.server_fixtures import Server, expected_plan, inputs, wait_until

#: the chunk-size-independence tests' bound (tests/test_correlation_numerics.py)
BOUND = 1e-5
ROI_A, ROI_B = Roi(0, 0, 8, 8), Roi(8, 0, 8, 8)


def _frames(rng: np.random.Generator, n: int = 700) -> np.ndarray:
    """Poisson frames ``[n, 8, 16]`` (two 8x8 ROIs) with a drift halfway through."""
    f = rng.poisson(5.0, (n, 8, 16)).astype(np.uint16)
    f[n // 2:] += np.uint16(rng.integers(1, 20))
    return f


@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_partials_merged_equal_the_single_process_correlation(tmp_path, rng, path) -> None:
    frames = _frames(rng)
    b = int(rng.choice([1, 2]))
    ref = correlate_arrays(frames, roi_a=ROI_A, roi_b=ROI_B, bin_a=Binning(b, b),
                           bin_b=Binning(b, b), pitch_a=0.2, pitch_b=0.2, path=path)
    src = ArraySource(frames)
    la = resolve_layout("a", src, ROI_A, Binning(b, b), (0.2, 0.2))
    lb = resolve_layout("b", src, ROI_B, Binning(b, b), (0.2, 0.2))
    cuts = sorted({0, len(frames), *rng.integers(1, len(frames), 3).tolist()})
    files = []
    for s, e in zip(cuts[:-1], cuts[1:], strict=True):
        part = correlate_range(src, None, la, lb, s, e, path=path,
                               chunk_frames=int(rng.integers(7, 200)))
        files.append(save_partial(tmp_path / partial_name(s, e), part))
    back = load_partial(files[0])
    assert (back.start, back.n) == (0, cuts[1])
    merged = merge_partial_files(files[::-1])  # any order given: merged in frame order
    res = finalize_partial(merged, la, lb)
    assert res.n_frames == ref.n_frames == len(frames)
    assert res.gamma.shape == ref.gamma.shape and res.gamma.dtype == np.float32
    err = rel_err(res.gamma, ref.gamma)
    print(f"{len(files)} partials, binning {b}, path {path}: rel err {err:.2e}")
    assert err <= BOUND
    np.testing.assert_allclose(res.mean_a, ref.mean_a, rtol=1e-12)
    np.testing.assert_array_equal(res.frame_sums_a, ref.frame_sums_a)
    assert rel_err(res.pseudo_ghost_a, ref.pseudo_ghost_a) <= BOUND
    g2 = finalize_partial(merge_partial_files(files), la, lb, kappa=0, quantity="g2-1")
    ref_g2 = correlate_arrays(frames, roi_a=ROI_A, roi_b=ROI_B, bin_a=Binning(b, b),
                              bin_b=Binning(b, b), kappa=0, quantity="g2-1", path=path)
    assert rel_err(g2.gamma, ref_g2.gamma) <= BOUND

    parts = [load_partial(f) for f in files]
    if len(parts) > 2:
        with pytest.raises(CPIError, match="tile"):
            merge_partials([parts[0], parts[2]])


def test_frame_chunk_tasks_write_the_gamma_of_the_service(tmp_path, rng) -> None:
    """The tasks (run in this process) give the Gamma file the one-task ``reconstruct`` gave;
    paths outside the shared root are refused."""
    from cpi_cl.server.worker import correlate

    frames = _frames(rng, 500)
    np.save(tmp_path / "frames.npy", frames)
    info = {"format": ".npy", "shape": list(frames.shape), "dtype": str(frames.dtype),
            "roi_a": [0, 0, 8, 8], "roi_b": [8, 0, 8, 8], "pitch": [0.2]}
    job = {"binning": 2}
    roots = (str(tmp_path),)
    size = frame_chunk_size(len(frames))
    ranges = chunk_ranges(len(frames), size)
    assert len(ranges) == 4 and size >= 64
    parts = [correlate_frame_chunk(FrameChunkSpec(str(tmp_path / "frames.npy"), info, job, s, e,
                                                  str(tmp_path / partial_name(s, e)), roots))
             for s, e in ranges]
    assert not any(p["reused"] for p in parts)
    again = correlate_frame_chunk(FrameChunkSpec("frames.npy", info, job, *ranges[1],
                                                 parts[1]["partial"], roots))
    assert again["reused"]
    out = merge_frame_chunks(parts[::-1], "frames.npy", info, job, "gamma.npz", roots,
                             len(frames))
    got = load_dataset(out)
    want = correlate(frames, info, job)
    assert got.gamma.shape == want.gamma.shape
    assert rel_err(got.gamma, want.gamma) <= BOUND
    assert got.pitch_a == want.pitch_a and got.pitch_b == want.pitch_b
    with pytest.raises(CPIError, match="expected 0:500"):
        merge_frame_chunks(parts[:-1], "frames.npy", info, job, "short.npz", roots, len(frames))
    with pytest.raises(PathOutsideRoot):
        correlate_frame_chunk(FrameChunkSpec("frames.npy", info, job, 0, 10,
                                             str(tmp_path.parent / "escape.npz"), roots))


def test_reconstruct_on_dask_runs_frame_chunks(tmp_path, cluster, rng) -> None:
    """A ``reconstruct`` job on two workers: four frame-range tasks, one merge, then the refocus
    chunks; the stack equals the single-process correlate + refocus."""
    shared = tmp_path / "shared"
    shared.mkdir()
    frames = _frames(rng, 300)
    np.save(shared / "frames.npy", frames)
    z = [190.0, 196.0, 202.0]
    with Server(tmp_path / "data", "--no-auth", "--shared-root", str(shared),
                "--dask", cluster.address, "--dask-chunk-planes", "1") as srv:
        r = register_frames(srv.url)
        r = requests.post(f"{srv.url}/processes/reconstruct/execution",
                          json=inputs(r.json()["id"], z), timeout=30)
        assert r.status_code == 201, r.text
        jid = r.json()["jobID"]
        seen: list[dict] = []

        def finished():
            st = requests.get(f"{srv.url}/jobs/{jid}", timeout=30).json()
            seen.append(st)
            return st if st["status"] not in ("accepted", "running") else None

        st = wait_until(finished, timeout=90, interval=0.05, what="reconstruct to finish")
        assert st["status"] == "successful", (st, srv.tail())
        resp = requests.get(f"{srv.url}/jobs/{jid}/results/stack.npz", timeout=60)
        assert resp.status_code == 200, resp.text
        (tmp_path / "r.npz").write_bytes(resp.content)
        got = load_stack_npz(tmp_path / "r.npz")
        log = srv.tail(400)
    (line,) = [json.loads(ln) for ln in log.splitlines() if "job submitted to dask" in ln]
    assert line["frame_chunks"] == 4 and line["chunks"] == 3, line
    totals = {s["planes"]["total"] for s in seen if s.get("planes")
              and s["status"] == "running"}
    assert totals <= {3, 4 + 3}, totals  # frame-range tasks first, then the planes
    dones = [s["planes"]["done"] for s in seen if s.get("planes") and s["status"] == "running"]
    assert dones == sorted(dones), "progress never goes back"
    gamma = correlate_arrays(frames, roi_a=ROI_A, roi_b=ROI_B, pitch_a=0.2,
                             pitch_b=0.2).to_dataset()
    assert_same_stack(got, refocus_stack(gamma, expected_plan(z), "opencl"))

    # a frame-range task of a cancelled job stops (on a worker) and writes no partial
    from distributed import Event

    Event("cpi-test-cancel", client=cluster.client).set()
    info = {"format": ".npy", "shape": list(frames.shape), "dtype": str(frames.dtype),
            "roi_a": [0, 0, 8, 8], "roi_b": [8, 0, 8, 8]}
    spec = FrameChunkSpec("frames.npy", info, {}, 0, 300, str(shared / "p.npz"),
                          (str(shared),), "cpi-test-cancel")
    fut = cluster.client.submit(correlate_frame_chunk, spec, pure=False)
    with pytest.raises(Cancelled):
        fut.result(timeout=30)
    assert not (shared / "p.npz").exists()
