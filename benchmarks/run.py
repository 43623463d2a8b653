"""Refocusing benchmark suite: one table of figures and ratios measured side by side in one run.

    .venv/bin/python benchmarks/run.py            # the full suite (several minutes)
    .venv/bin/python benchmarks/run.py --quick    # small sizes, a smoke run
    PYOPENCL_CTX=0:0 .venv/bin/python benchmarks/run.py   # pick the OpenCL device

Every measurement runs in its own subprocess so that its peak RSS is its own. Cases:

* ``64^4``: Gamma 64^4 float32, 100 planes of the paper's arbitrary-planes setup (f = 100,
  z_a = 210, z_b = 190, z = 185..205, 0.2 mm pixels), aperture transform, correction on;
* ``clm``: Gamma (155, 155, 95, 95) float32 (0.87 GB), 50 planes of the correlation light-field
  microscope (f = 30 mm, M_A = 4.2, M_B = 0.32, 13 um / 26 um pixels after binning),
  z = 28..30 mm, aperture transform, correction on.

Engines: ``opencl`` (ours), ``host`` (ours without OpenCL: NumPy/SciPy float32 on every core,
:class:`cpi_cl.engines.host.HostEngine`, the fallback of ``auto``; its row is produced even when
no OpenCL device runs), ``sparse`` (the separable formulation with scipy.sparse, one thread,
Gamma transposed to [ya, yb, xa, xb] first — the best single-process NumPy/SciPy formulation we
have), ``map_coordinates`` (direct 4D sampling with scipy.ndimage, the textbook method). The
baselines are timed on a few planes and scaled to the case's plane count (marked ``*``).

Whole-process rows (``--cold``, default: ``clm`` when the ``clm`` case runs, else ``48^4``):
``cpi-cl refocus FILE.h5 -o o.exr --optics clm --f 30 --ma 4.2 --mb 0.32 --z-range 28 30 0.04``
(51 planes) timed as a subprocess, median of 3, with its own peak RSS and CPU seconds (user +
system of all its threads: the steadier figure on a shared machine; ``wait4``), with the
on-disk cache (operators, visiting orders, the digest of an unchanged file's Gamma) off and
warm (alternating), next to the warm engine refocusing the same
file with the same plan in one process (best of 3), and their ratio. The HDF5 files are
written once under ``$CPI_BENCH_DIR`` (default ``/tmp/cpi-cl-bench``) and read from the page
cache after the first run. Sizes: ``clm`` = Gamma (155, 155, 95, 95) float32 (0.87 GB),
``48^4``, ``64^4``, ``96^4`` (same optics).

Floors, measured in the same run: bytes the engine must move (Gamma read once per stage-1 batch,
the stage-1 intermediate written and read once) over the measured copy bandwidth, and its
multiply-adds over the measured SGEMM rate; the floor is the larger of the two.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from timing import first_and_best  # benchmarks/timing.py (this script's folder)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = {
    "64^4": dict(
        shape=(64, 64, 64, 64),
        pitch=(0.2, 0.2),
        model="arbitrary",
        planes=100,
        z=(185.0, 205.0),
        baseline_planes=3,
    ),
    "clm": dict(
        shape=(155, 155, 95, 95),
        pitch=(0.013, 0.026),
        model="clm",
        planes=50,
        z=(28.0, 30.0),
        baseline_planes=2,
    ),
    "quick": dict(
        shape=(24, 24, 20, 20),
        pitch=(0.2, 0.2),
        model="arbitrary",
        planes=10,
        z=(185.0, 205.0),
        baseline_planes=2,
    ),
}


def make_case(name: str):
    from cpi_cl.files.dataset import Dataset
    from cpi_cl.model.optics import (
        ArbitraryPlanes,
        CorrelationLightFieldMicroscope,
        plan_from_model,
    )

    c = CASES[name]
    rng = np.random.default_rng(1)
    gamma = rng.random(c["shape"], dtype=np.float32)
    ds = Dataset.create(gamma, c["pitch"][0], c["pitch"][1])
    model = (
        ArbitraryPlanes(100.0, 210.0, 190.0)
        if c["model"] == "arbitrary"
        else CorrelationLightFieldMicroscope(30.0, 4.2, 0.32)
    )
    z = np.linspace(*c["z"], c["planes"])
    return ds, plan_from_model(model, z, transform="aperture"), c


def peak_rss_gb() -> float:
    """This process's peak resident memory (VmHWM; ru_maxrss would carry the parent's peak
    across fork/exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


# ----------------------------------------------------------------------------------------------
def worker_opencl(case: str, repeats: int) -> dict:
    from cpi_cl.engines.opencl import OpenCLEngine
    from cpi_cl.model.planes import plan_layouts
    from cpi_cl.refocus import refocus_stack

    ds, plan, c = make_case(case)
    engine = OpenCLEngine(profile=True)  # the table's per-kernel rows come from its events
    t0 = time.perf_counter()
    refocus_stack(ds, plan, engine)  # warm-up: kernel build (or PoCL cache hit), first touch
    first = time.perf_counter() - t0
    times, profiles = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        refocus_stack(ds, plan, engine)
        times.append(time.perf_counter() - t0)
        profiles.append(engine.profile)
    best = int(np.argmin(times))
    prof = profiles[best]
    layouts = plan_layouts(ds, plan)
    work = engine_work(ds, plan, layouts, engine)
    return {
        "time": times[best],
        "first_call": first,
        "planes": len(layouts),
        "device": engine.rt.device.name.strip(),
        "kernels": prof.kernels,
        "host_weights": prof.host_weights,
        "upload": prof.upload,
        **work,
        "rss_gb": peak_rss_gb(),
    }


def worker_host(case: str, repeats: int) -> dict:
    from cpi_cl.engines.host import HostEngine
    from cpi_cl.model.planes import plan_layouts
    from cpi_cl.refocus import refocus_stack

    ds, plan, c = make_case(case)
    engine = HostEngine()
    first, best = first_and_best(lambda: refocus_stack(ds, plan, engine), repeats)
    layouts = plan_layouts(ds, plan)
    return {"time": best, "first_call": first, "planes": len(layouts),
            "device": engine.device_description(), **host_work(ds, plan, layouts),
            "rss_gb": peak_rss_gb()}


def host_work(ds, plan, layouts) -> dict:
    """Multiply-adds and bytes of the host engine: the OpenCL engine's two stages, once (its
    aperture-mask correction is geometry only, computed once per operator); Gamma read once
    and its column blocks written and read once, the stage-1 intermediate written and read
    once."""
    from cpi_cl.model.sampling import axis_weights

    nya, nxa, nyb, nxb = ds.gamma.shape
    mad = rows = 0.0
    for lay in layouts:
        wy = axis_weights(lay.gy, ds.axis_a("y"), ds.axis_b("y"), plan.interpolation)
        wx = axis_weights(lay.gx, ds.axis_a("x"), ds.axis_b("x"), plan.interpolation)
        mad += wy.nnz * nxa * nxb + wx.nnz * lay.gy.n_x
        rows += lay.gy.n_x
    return {"mad": mad, "bytes": float(3 * ds.gamma.nbytes + 2 * 4 * rows * nxa * nxb)}


def engine_work(ds, plan, layouts, engine) -> dict:
    """Multiply-adds and bytes the OpenCL engine's two stages cannot avoid."""
    from cpi_cl.model.sampling import axis_weights

    nya, nxa, nyb, nxb = ds.gamma.shape
    mad = 0.0
    rows = 0
    for lay in layouts:
        wy = axis_weights(lay.gy, ds.axis_a("y"), ds.axis_b("y"), plan.interpolation)
        wx = axis_weights(lay.gx, ds.axis_a("x"), ds.axis_b("x"), plan.interpolation)
        mad += wy.nnz * nxa * nxb + wx.nnz * lay.gy.n_x
        rows += lay.gy.n_x
    passes = 2 if (plan.correction and plan.aperture is not None) else 1
    n_batches = len(engine.plan_batches([lay.gy.n_x for lay in layouts], nxa * nxb))
    bytes_moved = passes * (ds.gamma.nbytes * n_batches + 2 * 4 * rows * nxa * nxb)
    return {"mad": mad * passes, "bytes": float(bytes_moved)}


def worker_sparse(case: str, repeats: int) -> dict:
    import scipy.sparse as sp

    from cpi_cl.model.planes import plan_layouts
    from cpi_cl.model.sampling import axis_weights

    ds, plan, c = make_case(case)
    layouts = plan_layouts(ds, plan)[: c["baseline_planes"]]
    nya, nxa, nyb, nxb = ds.gamma.shape
    t0 = time.perf_counter()
    g = np.ascontiguousarray(ds.gamma.transpose(0, 2, 1, 3)).reshape(nya * nyb, nxa * nxb)
    t_transpose = time.perf_counter() - t0

    def one(lay):
        wy = axis_weights(lay.gy, ds.axis_a("y"), ds.axis_b("y"), "linear")
        wx = axis_weights(lay.gx, ds.axis_a("x"), ds.axis_b("x"), "linear")
        my = sp.csr_matrix(
            (wy.weight.astype(np.float32), wy.ia * nyb + wy.ib, wy.row_ptr),
            shape=(wy.n_rows, nya * nyb),
        )
        mx = sp.csr_matrix(
            (wx.weight.astype(np.float32), wx.ia * nxb + wx.ib, wx.row_ptr),
            shape=(wx.n_rows, nxa * nxb),
        )
        image = np.asarray((my @ g) @ mx.T)
        return image / np.maximum(np.outer(wy.row_sums(), wx.row_sums()), 1.0)

    one(layouts[0])
    t0 = time.perf_counter()
    for _ in range(repeats):
        for lay in layouts:
            one(lay)
    per_plane = (time.perf_counter() - t0) / (repeats * len(layouts))
    return {
        "time": per_plane * c["planes"],
        "per_plane": per_plane,
        "transpose": t_transpose,
        "measured_planes": len(layouts),
        "rss_gb": peak_rss_gb(),
    }


def worker_map_coordinates(case: str, repeats: int) -> dict:
    from scipy.ndimage import map_coordinates

    from cpi_cl.model.planes import plan_layouts

    ds, plan, c = make_case(case)
    layouts = plan_layouts(ds, plan)[: max(1, c["baseline_planes"] - 1)]
    det = [ds.axis_a("y"), ds.axis_a("x"), ds.axis_b("y"), ds.axis_b("x")]

    def one(lay):
        gx, gy = lay.gx, lay.gy
        image = np.zeros((gy.n_x, gx.n_x))
        x, tx = np.meshgrid(gx.x, gx.t, indexing="ij")
        xa = gx.a[0, 0] * x + gx.a[0, 1] * tx
        xb = gx.a[1, 0] * x + gx.a[1, 1] * tx
        for j, y in enumerate(gy.x):
            ya = gy.a[0, 0] * y + gy.a[0, 1] * gy.t
            yb = gy.a[1, 0] * y + gy.a[1, 1] * gy.t
            coords = [
                np.broadcast_to(v, (gy.n_t, gx.n_x, gx.n_t))
                for v in (ya[:, None, None], xa[None], yb[:, None, None], xb[None])
            ]
            idx = [(cv - d.first_centre) / d.pitch for cv, d in zip(coords, det, strict=True)]
            image[j] = map_coordinates(ds.gamma, idx, order=1, mode="constant", cval=0.0).sum(
                axis=(0, 2)
            )
        return image

    t0 = time.perf_counter()
    for lay in layouts:
        one(lay)
    per_plane = (time.perf_counter() - t0) / len(layouts)
    return {
        "time": per_plane * c["planes"],
        "per_plane": per_plane,
        "measured_planes": len(layouts),
        "rss_gb": peak_rss_gb(),
    }


def worker_floors(_case: str, repeats: int) -> dict:
    """Copy bandwidth (bytes read + written per second) and float32 GEMM rate of this host."""
    a = np.ones(1 << 27, dtype=np.float32)  # 512 MiB
    b = np.empty_like(a)
    np.copyto(b, a)
    t = min(_timed(lambda: np.copyto(b, a)) for _ in range(repeats))
    copy_bw = 2 * a.nbytes / t
    n = 2048
    m1 = np.random.default_rng(0).random((n, n), dtype=np.float32)
    m2 = np.random.default_rng(1).random((n, n), dtype=np.float32)
    m1 @ m2
    t = min(_timed(lambda: m1 @ m2) for _ in range(repeats))
    return {"copy_bw": copy_bw, "gemm_flops": 2 * n**3 / t}


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0

# ----------------------------------------------------------------------------------------------
#: Whole-process cases: Gamma shape, pitches (mm) of the CLM setup; all share COLD_ARGS.
COLD_CASES = {
    "clm": ((155, 155, 95, 95), (0.013, 0.026)),
    "96^4": ((96, 96, 96, 96), (0.013, 0.026)),
    "64^4": ((64, 64, 64, 64), (0.013, 0.026)),
    "48^4": ((48, 48, 48, 48), (0.013, 0.026)),
}
COLD_ARGS = ["--optics", "clm", "--f", "30", "--ma", "4.2", "--mb", "0.32",
             "--z-range", "28", "30", "0.04"]


def cold_dataset(case: str) -> Path:
    """The case's HDF5 file (random Gamma, seed 1), written once, slab by slab, then reused."""
    import h5py

    shape, (pa, pb) = COLD_CASES[case]
    folder = Path(os.environ.get("CPI_BENCH_DIR", "/tmp/cpi-cl-bench"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"cold-{case.replace('^', 'p')}.h5"
    if path.is_file():
        with h5py.File(path, "r") as f:
            if f["gamma"].shape == shape:
                return path
    tmp = path.with_suffix(".tmp.h5")
    rng = np.random.default_rng(1)
    with h5py.File(tmp, "w") as f:
        d = f.create_dataset("gamma", shape=shape, dtype=np.float32)
        for ya in range(shape[0]):
            d[ya] = rng.random(shape[1:], dtype=np.float32)
        f.attrs["pitch_a"] = pa
        f.attrs["pitch_b"] = pb
        f.attrs["unit"] = "mm"
    os.replace(tmp, path)
    return path


def cli_argv(data: Path, out: Path) -> list[str]:
    return [str(ROOT / ".venv" / "bin" / "cpi-cl"), "refocus", str(data), "-o", str(out),
            *COLD_ARGS, "--quiet", "--overwrite"]


def worker_cli(case: str, repeats: int) -> dict:
    """The CLI as a user runs it: one process per run, wall time and that process's peak RSS;
    runs with the on-disk operator cache off (a first run on a geometry) and warm (every later
    one: a private cache folder filled by one untimed run) alternate."""
    import tempfile

    data = cold_dataset(case)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "o.exr"
        modes = {"cache_off": {"CPI_CL_DISK_CACHE": "0"},
                 "cache_warm": {"CPI_CL_CACHE_DIR": str(Path(tmp) / "cache")}}
        if os.environ.get("CPI_BENCH_BASELINE"):  # another source tree (before a change)
            modes["baseline"] = {"PYTHONPATH": os.environ["CPI_BENCH_BASELINE"],
                                 "CPI_CL_DISK_CACHE": "0"}
        _run_cli(data, out, modes["cache_warm"])  # fills the cache
        runs = {m: [] for m in modes}
        for _ in range(repeats):
            for m, env in modes.items():
                runs[m].append(_run_cli(data, out, env))
    res = {m: {"time": float(np.median([t for t, _, _ in r])), "times": [t for t, _, _ in r],
               "cpu": float(np.median([c for _, _, c in r])),
               "rss_gb": max(g for _, g, _ in r)} for m, r in runs.items()}
    return {**res, "gamma_gb": float(np.prod(COLD_CASES[case][0])) * 4 / 2**30}


def _run_cli(data: Path, out: Path, env: dict) -> tuple[float, float, float]:
    """Seconds, peak RSS (GiB) and CPU seconds (user + system, every thread; on a shared
    machine the steadier figure of the work done), of that process alone (wait4), of one
    ``cpi-cl refocus``
    (run from the output's folder, so that PYTHONPATH, not the current folder, picks the
    source tree)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cli_argv(data, out), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ, **env}, cwd=out.parent)
    err = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stderr.close()
    if proc.returncode != 0:
        raise SystemExit(f"cpi-cl refocus failed ({proc.returncode}):\n{err}")
    return seconds, usage.ru_maxrss / 2**20, usage.ru_utime + usage.ru_stime  # KiB -> GiB


def worker_cli_warm(case: str, repeats: int) -> dict:
    """The warm engine on the CLI's file and plan: loaded once, refocused 1 + ``repeats``
    times in this process, best of the repeats."""
    from cpi_cl.cli import refocus_cmd
    from cpi_cl.cli.main import build_parser
    from cpi_cl.cli.options import plan_from_args
    from cpi_cl.engines.opencl import OpenCLEngine
    from cpi_cl.files.dataset import load_dataset
    from cpi_cl.refocus import refocus_stack

    data = cold_dataset(case)
    args = build_parser("refocus").parse_args(["refocus", str(data), "-o", "o.exr", *COLD_ARGS])
    assert args.func is refocus_cmd.run
    ds = load_dataset(data)
    plan = plan_from_args(args, four_d=ds.four_d)
    engine = OpenCLEngine()
    first, best = first_and_best(lambda: refocus_stack(ds, plan, engine), repeats)
    return {"time": best, "first_call": first, "planes": len(plan.planes),
            "rss_gb": peak_rss_gb()}

def worker_service(case: str, _repeats: int) -> dict:
    """The service on loopback (``cpi-cl serve --no-auth``, one worker, warmed up on a tiny
    job): the case's file uploaded (timed apart), then its first job (the CLI's planes) from
    ``POST .../execution`` to the results document (the stack written; the other formats and
    the previews are derived on first download: the first OME-TIFF and the first preview are
    timed after it)."""
    import tempfile

    import requests

    from cpi_cl.cli.service_demo import embedded_server
    from cpi_cl.clients.client import Client
    from cpi_cl.files.dataset import save_dataset_npz
    from cpi_cl.scenes.demo import demo_dataset

    data = cold_dataset(case)
    optics = {"model": "clm", "f": 30.0, "ma": 4.2, "mb": 0.32}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "data"
        folder.mkdir()
        with embedded_server(folder) as url:
            c = Client(url, token="")

            def job(dataset: str, **inputs) -> tuple[float, dict]:
                t0 = time.perf_counter()
                jid = c.submit(dataset, optics=optics, **inputs)
                deadline = time.monotonic() + 600
                while (state := c.status(jid)["status"]) not in ("successful", "failed"):
                    if time.monotonic() > deadline:
                        raise SystemExit(f"service job {jid} still {state} after 600 s")
                    time.sleep(0.01)
                seconds = time.perf_counter() - t0
                if state != "successful":
                    raise SystemExit(f"service job {jid} failed: {c.status(jid)}")
                return seconds, c.results(jid)

            small = c.upload(save_dataset_npz(Path(tmp) / "s.npz", demo_dataset(16)),
                             resume=False)
            job(small, z=[28.0])  # the worker's imports and OpenCL context
            t0 = time.perf_counter()
            dataset = c.upload(data, resume=False)
            upload = time.perf_counter() - t0
            seconds, res = job(dataset, z_range=[float(v) for v in COLD_ARGS[-3:]])
            jid = res["stack"]["href"].split("/jobs/")[1].split("/")[0]
            written = [n for n, f in c.status(jid)["manifest"]["formats"].items()
                       if "sha256" in f]
            # the first downloads of what is derived from the stack on request
            firsts = {}
            for what, href in (("ome-tiff", f"{url}/jobs/{jid}/results?f=ome-tiff"),
                               ("previews", res["previews"][0]["href"] if res["previews"]
                                else None)):
                if href:
                    t0 = time.perf_counter()
                    requests.get(href, timeout=600).raise_for_status()
                    firsts[what] = time.perf_counter() - t0
    return {"time": seconds, "upload": upload, "written": written, "first_download": firsts}


WORKERS = {
    "opencl": worker_opencl,
    "host": worker_host,
    "sparse": worker_sparse,
    "map_coordinates": worker_map_coordinates,
    "floors": worker_floors,
    "cli": worker_cli,
    "cli_warm": worker_cli_warm,
    "service": worker_service,
}


# ----------------------------------------------------------------------------------------------
def run_worker(kind: str, case: str, repeats: int) -> dict:
    proc = subprocess.run(
        [sys.executable, __file__, "--worker", kind, case, str(repeats)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        raise SystemExit(f"benchmark worker {kind} {case} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    p.add_argument("--cases", default=None, help="comma-separated subset of: 64^4,clm")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cold", default=None,
                   help="comma-separated whole-process (CLI) sizes of: " + ",".join(COLD_CASES)
                   + "; 'none' skips them (default: clm with the clm case, else 48^4)")
    p.add_argument("--baseline-tree", type=Path,
                   help="also time the CLI of this source tree (e.g. `git archive REV | tar -x "
                        "-C DIR`), alternating with this one, in the whole-process rows")
    p.add_argument("--service", action="store_true",
                   help="add the service row to the whole-process rows (needs the service "
                        "extra: a real `cpi-cl serve` on loopback)")
    p.add_argument("--cold-only", action="store_true",
                   help="only the whole-process rows (no engine cases, no floors)")
    p.add_argument("--live", default=None,
                   help="comma-separated live acquisition cases of: " + ",".join(LIVE_CASES)
                   + "; 'none' skips them (default: all but quick; --quick: quick)")
    p.add_argument("--live-only", action="store_true", help="only the live rows")
    p.add_argument("--json", type=Path, help="also write all figures to this file")
    p.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        kind, case, repeats = args.worker
        print(json.dumps(WORKERS[kind](case, int(repeats))))
        return 0

    cases = ["quick"] if args.quick else (args.cases.split(",") if args.cases else ["64^4", "clm"])
    if args.cold is None:
        cold = ["clm"] if "clm" in cases else ["48^4"]
    else:
        cold = [] if args.cold == "none" else args.cold.split(",")
    unknown = sorted(set(cold) - set(COLD_CASES))
    if unknown:
        p.error(f"unknown --cold size(s) {unknown}; known: {sorted(COLD_CASES)}")
    if args.baseline_tree:
        os.environ["CPI_BENCH_BASELINE"] = str(args.baseline_tree.resolve())
    if args.service:
        os.environ["CPI_BENCH_SERVICE"] = "1"
    live = (["quick"] if args.quick else [c for c in LIVE_CASES if c != "quick"]) \
        if args.live is None else ([] if args.live == "none" else args.live.split(","))
    unknown = sorted(set(live) - set(LIVE_CASES))
    if unknown:
        p.error(f"unknown --live case(s) {unknown}; known: {sorted(LIVE_CASES)}")
    if args.cold_only:
        print_cold(cold, args.repeats, None)
        return 0
    if args.live_only:
        print_live(live, {})
        return 0
    floors = run_worker("floors", "quick", args.repeats)
    results = {
        "floors": floors,
        "cases": {},
        "host": platform.node(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    print(
        f"# host floors: copy {floors['copy_bw'] / 1e9:.1f} GB/s (read+write), "
        f"SGEMM {floors['gemm_flops'] / 1e9:.0f} GFLOP/s (NumPy, 2048^3)"
    )
    rows = []
    for case in cases:
        try:
            ocl = run_worker("opencl", case, args.repeats)
        except SystemExit as exc:  # no OpenCL device runs here: the host row still comes
            print(f"# {case}: no opencl row ({str(exc).strip().splitlines()[-1]})")
            ocl = None
        host = run_worker("host", case, args.repeats)
        sparse = run_worker("sparse", case, 1)
        mapc = run_worker("map_coordinates", case, 1)
        results["cases"][case] = {"opencl": ocl, "host": host, "sparse": sparse,
                                  "map_coordinates": mapc}
        n = host["planes"]
        floor_line = ""
        for name, r in (("opencl", ocl), ("host", host)):
            if r is None:
                continue
            t_bytes = r["bytes"] / floors["copy_bw"]
            t_flops = 2 * r["mad"] / floors["gemm_flops"]
            floor = max(t_bytes, t_flops)
            bound = "bytes" if t_bytes >= t_flops else "GEMM"
            floor_line += (f"; {name} floor {floor:.3f} s (bytes {t_bytes:.3f} s, GEMM "
                           f"{t_flops:.3f} s)")
            rows.append(
                (
                    case,
                    name,
                    r["time"],
                    n / r["time"],
                    2 * r["mad"] / r["time"] / 1e9,
                    r["bytes"] / r["time"] / 1e9,
                    f"{r['time'] / floor:.1f}x {bound}",
                    f"{sparse['time'] / r['time']:.1f}",
                    f"{mapc['time'] / r['time']:.0f}",
                    r["rss_gb"],
                    r["device"],
                )
            )
        for name, r in (("sparse*", sparse), ("map_coordinates*", mapc)):
            rows.append(
                (
                    case,
                    name,
                    r["time"],
                    n / r["time"],
                    float("nan"),
                    float("nan"),
                    "-",
                    "-",
                    "-",
                    r["rss_gb"],
                    "host, 1 thread",
                )
            )
        if ocl is not None:
            kern = ", ".join(f"{k} {v:.3f} s" for k, v in ocl["kernels"].items())
            print(
                f"# {case}: opencl first call {ocl['first_call']:.2f} s (build + first "
                f"touch); profile of the best run: host weights {ocl['host_weights']:.3f} s, "
                f"upload {ocl['upload']:.3f} s, {kern}"
            )
        ratio = "" if ocl is None else f", {host['time'] / ocl['time']:.1f}x opencl"
        print(
            f"# {case}: host first call {host['first_call']:.2f} s (operators, divisors, "
            f"first touch), warm {host['time']:.3f} s{ratio}{floor_line}; sparse transpose "
            f"{sparse['transpose']:.2f} s (not in its time)"
        )
    head = (
        "case",
        "engine",
        "time s",
        "planes/s",
        "GFLOP/s",
        "GB/s",
        "vs floor",
        "x sparse",
        "x map_coord",
        "peak GB",
        "device",
    )
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        cells = [
            r[0],
            r[1],
            f"{r[2]:.3f}",
            f"{r[3]:.1f}",
            "-" if np.isnan(r[4]) else f"{r[4]:.1f}",
            "-" if np.isnan(r[5]) else f"{r[5]:.1f}",
            r[6],
            r[7],
            r[8],
            f"{r[9]:.2f}",
            r[10],
        ]
        print("| " + " | ".join(cells) + " |")
    print(
        "(* baselines timed on a few planes and scaled to the case's plane count; "
        "'x sparse' and 'x map_coord' are how many times faster than that baseline)"
    )
    print_cold(cold, args.repeats, results)
    print_live(live, results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


#: live acquisitions (benchmarks/bench_live.py --offline): frames pushed through the service
#: while previews run, beside `cpi-cl correlate` of the same frames as a whole process
LIVE_CASES = {
    "quick": ["--side", "16", "--frames", "512", "--block", "128", "--planes", "5",
              "--preview-every", "256"],
    "clm": ["--clm", "--frames", "2048", "--block", "256", "--planes", "50",
            "--preview-every", "1024"],
    "bit1-64": ["--dtype", "bit1", "--side", "64", "--frames", "8192", "--block", "1024",
                "--planes", "20", "--preview-every", "4096"],
    "bit1-128": ["--dtype", "bit1", "--side", "128", "--frames", "4096", "--block", "512",
                 "--planes", "20", "--preview-every", "2048"],
}


def print_live(cases: list[str], results: dict) -> None:
    """The live rows: ingest frames/s with previews running vs the offline correlation of the
    same frames (whole process), and the preview latency (the block that completes a preview
    acknowledged -> its event read), under ingest and alone, beside a warm refocus of the same
    planes by the previews' own operator (target: latency <= 2x that)."""
    if not cases:
        return
    rows = []
    for case in cases:
        proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_live.py"),
                               *LIVE_CASES[case], "--offline"], capture_output=True, text=True,
                              timeout=3600, cwd=ROOT)
        if proc.returncode:
            print(f"# live {case}: failed\n{proc.stderr[-2000:]}")
            continue
        r = json.loads(proc.stdout)
        results.setdefault("live", {})[case] = r
        quiet = r["quiet_latency"]
        q_client = float(np.median([q["client_s"] for q in quiet])) if quiet else float("nan")
        q_refocus = r["warm_refocus_s"]
        busy = float(np.median(r["client_latency_s"])) if r["client_latency_s"] else float("nan")
        shape = "x".join(map(str, r["shape_a"])) + " / " + "x".join(map(str, r["shape_b"]))
        rows.append((case, f"{shape} {r['dtype']}", r["frames"], r["block"],
                     r["ingest_frames_per_s"], r["offline_frames_per_s"], r["live_vs_offline"],
                     busy, q_client, q_refocus,
                     q_client / q_refocus if q_refocus else float("nan")))
    head = ("live case", "detectors", "frames", "block", "live frames/s",
            "offline frames/s (process)", "live / offline", "preview latency s (ingesting)",
            "preview latency s (alone)", "warm refocus of its planes s", "latency / refocus")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join([r[0], r[1], str(r[2]), str(r[3]), f"{r[4]:.1f}", f"{r[5]:.1f}",
                                 f"{r[6]:.2f}", f"{r[7]:.2f}", f"{r[8]:.3f}", f"{r[9]:.3f}",
                                 f"{r[10]:.1f}"]) + " |")
    print("(live: pushes through the Python client to `cpi-cl serve` on loopback, previews of the "
          "planes refreshed every preview-every frames meanwhile; offline: `cpi-cl correlate` of "
          "the same .npy frames timed as a whole process)")


def print_cold(cold: list[str], repeats: int, results: dict | None) -> None:
    """The whole-process table: CLI cold (median of ``repeats``) vs the warm engine."""
    if not cold:
        return
    print()
    print("| case | run | time s (median) | CPU s (median) | peak GiB | vs warm engine |")
    print("|---|---|---|---|---|---|")
    for case in cold:
        cli = run_worker("cli", case, repeats)
        warm = run_worker("cli_warm", case, repeats)
        if results is not None:
            results.setdefault("cold", {})[case] = {"cli": cli, "warm": warm}
        label = f"{case} ({cli['gamma_gb']:.2f} GiB, {warm['planes']} planes)"
        for mode, what in (("baseline", "CLI cold, baseline tree"),
                           ("cache_off", "CLI cold, operator cache empty"),
                           ("cache_warm", "CLI cold, operator cache warm")):
            if mode not in cli:
                continue
            r = cli[mode]
            print(f"| {label} | {what} | {r['time']:.2f} | {r['cpu']:.2f} | {r['rss_gb']:.2f} | "
                  f"{r['time'] / warm['time']:.1f}x |")
        print(f"| {label} | warm engine (same file and plan) | {warm['time']:.3f} | - | "
              f"{warm['rss_gb']:.2f} | 1.0x |")
        if os.environ.get("CPI_BENCH_SERVICE"):
            svc = run_worker("service", case, 1)
            if results is not None:
                results["cold"][case]["service"] = svc
            firsts = ", ".join(f"{k} {v:.2f} s" for k, v in svc["first_download"].items())
            print(f"| {label} | service: new dataset, first job → results (upload "
                  f"{svc['upload']:.1f} s apart; written: {' + '.join(svc['written'])}; "
                  f"first download, derived then: {firsts}) | "
                  f"{svc['time']:.2f} | - | - | {svc['time'] / warm['time']:.1f}x "
                  f"({svc['time'] / cli['cache_off']['time']:.2f}x CLI) |")
    load = os.getloadavg()
    print(f"(cpi-cl refocus {' '.join(COLD_ARGS)} as a subprocess, HDF5 in the page cache; warm: "
          f"the same file and plan, engine kept, best of {repeats}; load average "
          f"{load[0]:.1f} {load[1]:.1f} {load[2]:.1f})")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    sys.exit(main())
