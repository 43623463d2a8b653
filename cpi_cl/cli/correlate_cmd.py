"""``cpi-cl correlate FRAMES_A [FRAMES_B] -o OUT``: frames -> correlation dataset (eq. 1).

Two stacks (one per detector), or one stack and two ROIs (``--roi-a``, ``--roi-b``). Stacks are
``[frame, y, x]`` (or ``[frame, x]`` for 1D detectors). Output ``.h5`` (versioned dataset file
with every diagnostic) or ``.npz`` (``gamma``, ``pitch_a``, ``pitch_b``, ... as ``cpi-cl refocus``
reads); the output is written under a temporary name and renamed when complete. In ``.h5``
Gamma is stored in chunks of whole rows of its first axis (slabs along ``ya``/``xa``: what a
streamed refocus reads; ``cpi_cl.files.chunked.gamma_chunks``). When Gamma does not fit
``--memory-budget`` (or ``--tile-size`` asks for it), an ``.h5`` output is computed out of core,
tile by tile straight into the file, reading the frames once per tile
(:mod:`cpi_cl.correlation.tiled`).

With ``--dask ADDRESS`` (a running scheduler, or ``local``: a local cluster of ``--workers``
processes) or ``--slurm`` (workers as SLURM jobs) the frames are split into ranges of
``--frames-per-task`` frames, each correlated by a task on a worker that reads its frames
from shared storage, and the partial moments are merged exactly in frame order
(:mod:`cpi_cl.distributed.tiles`; ``--tile-size`` also splits Gamma into tiles of rows). The
cluster options and the code that starts the cluster are those of ``cpi-cl batch``; the output
is the same file with the same diagnostics, its ``stats["dask"]`` saying where it ran and how
the frames were split.
"""

from __future__ import annotations

import argparse
import json
import sys

from cpi_cl.cli.options import add_setup_record_options, add_unit_option, pair
from cpi_cl.errors import CPIError

#: fewest frames a default frame range gets (a range's partial is a Gamma-sized file)
MIN_RANGE_FRAMES = 64
#: default frame ranges per worker (the slowest worker's last range bounds the run)
RANGES_PER_WORKER = 2


def _bin(text: str) -> tuple[int, int]:
    """``"2"`` -> ``(2, 2)``; ``"2,4"`` -> ``(by, bx) = (2, 4)``."""
    try:
        v = [int(s) for s in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected N or NY,NX, got {text!r}") from exc
    if len(v) == 1:
        v = v * 2
    if len(v) != 2 or min(v) < 1:
        raise argparse.ArgumentTypeError(f"expected positive N or NY,NX, got {text!r}")
    return (v[0], v[1])


def _shape(text: str) -> tuple[int, ...]:
    parts = text.split(",")
    try:
        v = tuple(-1 if s.strip() in ("auto", "*", "-1") else int(s) for s in parts)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected N,H,W or N,W (N may be 'auto'), got "
                                         f"{text!r}") from exc
    return v


def register(sub: argparse._SubParsersAction) -> None:
    from cpi_cl.correlation.opencl_path import PATHS
    from cpi_cl.correlation.sources import RAW_DTYPES

    p = sub.add_parser(
        "correlate",
        help="compute the correlation function Gamma from frame stacks",
        description="Correlate the frames of D_A and D_B into Gamma (or g2 - 1). FRAMES may be "
        ".npy, .npz[::KEY], .h5[::/DATASET], multi-page .tif or raw binary (--raw-dtype, "
        "--raw-shape).",
    )
    p.add_argument("frames_a", metavar="FRAMES_A", help="D_A frames (or both, with two ROIs)")
    p.add_argument("frames_b", metavar="FRAMES_B", nargs="?", help="D_B frames")
    p.add_argument("-o", "--output", required=True, help="dataset file: .h5 or .npz")
    g = p.add_argument_group("quantity")
    g.add_argument("--kappa", type=int, choices=(0, 1), default=1,
                   help="Gamma = <IA IB> - kappa <IA><IB> (1: chaotic light, default)")
    g.add_argument("--g2", action="store_true",
                   help="store the normalised g2 - 1 = <IA IB>/(<IA><IB>) - 1 instead")
    g.add_argument("--differential", action="store_true",
                   help="differential Gamma (the authors' analysis convention): <IA IB> - [kA "
                        "<IB SB> + <IA SA> kB - kA kB <SA SB>], kA = <IA>/<SB>, kB = <IB>/<SA>, "
                        "with SA, SB the per-frame sums of the binned ROIs; cancels common-mode "
                        "source fluctuations. Needs --kappa 1; with --g2 it stores "
                        "Gamma_diff/(<IA><IB>)")
    g = p.add_argument_group("detectors")
    g.add_argument("--roi-a", metavar="X,Y,W,H", help="D_A region in sensor pixels (1D: X,W)")
    g.add_argument("--roi-b", metavar="X,Y,W,H", help="D_B region in sensor pixels (1D: X,W)")
    g.add_argument("--bin-a", type=_bin, default=(1, 1), metavar="N|NY,NX", help="D_A binning")
    g.add_argument("--bin-b", type=_bin, default=(1, 1), metavar="N|NY,NX", help="D_B binning")
    g.add_argument("--bin-mode", choices=("sum", "mean"), default="sum",
                   help="block sum (default) or block mean")
    g.add_argument("--crop", action="store_true",
                   help="drop trailing rows/columns that do not fill a bin (default: error)")
    g.add_argument("--pitch-a", type=pair, default=(1.0, 1.0), metavar="P|PY,PX",
                   help="D_A sensor pixel pitch before binning, in --unit (default 1: pixel "
                        "units)")
    g.add_argument("--pitch-b", type=pair, default=(1.0, 1.0), metavar="P|PY,PX",
                   help="D_B sensor pixel pitch before binning")
    g.add_argument("--offset-a", type=pair, default=(0.0, 0.0), metavar="O|OY,OX",
                   help="D_A centre offset (refocusing geometry)")
    g.add_argument("--offset-b", type=pair, default=(0.0, 0.0), metavar="O|OY,OX",
                   help="D_B centre offset")
    add_unit_option(g, "length unit of --pitch-a, --pitch-b, --offset-a, --offset-b, recorded "
                       "in the dataset and carried into everything refocused from it. Default: "
                       "unknown (the outputs then claim no physical unit)")
    g = p.add_argument_group("input formats")
    g.add_argument("--raw-dtype", choices=tuple(RAW_DTYPES),
                   help="raw binary input: element type (bit1 = bit-packed 1-bit, MSB first)")
    g.add_argument("--raw-shape", type=_shape, metavar="N,H,W",
                   help="raw binary input: frames, rows, columns in pixels (N may be 'auto')")
    g.add_argument("--raw-offset", type=int, default=0, metavar="BYTES",
                   help="raw binary input: header bytes to skip")
    g.add_argument("--bit-packed", type=int, metavar="WIDTH",
                   help="npy/npz/h5 frames are uint8 bit-packed rows of WIDTH pixels")
    g.add_argument("--max-frames", type=int, help="use only the first N frames")
    g = p.add_argument_group("computation")
    g.add_argument("--path", choices=PATHS, default="auto",
                   help="compute path: auto (rule/calibration per device), numpy, opencl, "
                        "measure (calibrate on any device)")
    g.add_argument("--memory-budget", metavar="SIZE",
                   help="peak memory of the process, e.g. 2G (default: 75%% of available)")
    g.add_argument("--chunk-frames", type=int, help="frames per chunk (default: from the budget)")
    g.add_argument("--tile-size", metavar="SIZE",
                   help="out-of-core correlation (.h5 output): at most SIZE bytes of Gamma per "
                        "tile, e.g. 512M; each tile is one pass over the frames. Default: "
                        "in core when Gamma fits --memory-budget, else the largest tiles that "
                        "fit it")
    g.add_argument("--no-hash", action="store_true", help="skip the sha256 of the inputs")
    p.add_argument("--contiguous", action="store_true",
                   help=".h5 output: store Gamma contiguously (a file that can be memory-mapped) "
                        "instead of in chunks of whole rows along its first axis (default; what "
                        "a streamed refocus reads); not with out-of-core correlation")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_setup_record_options(p)
    _add_cluster_options(p)
    p.set_defaults(func=run)


def _add_cluster_options(p: argparse.ArgumentParser) -> None:
    """``--dask`` / ``--slurm`` and their options, named as ``cpi-cl batch`` names them (its
    SLURM flag table and cluster code are used as they are)."""
    from cpi_cl.cli.batch_cmd import SLURM_FLAGS

    g = p.add_argument_group("Dask cluster (frames split in ranges across the workers; the "
                             "frame files and the output folder must be at the same path on "
                             "every worker)")
    where = g.add_mutually_exclusive_group()
    where.add_argument("--dask", metavar="ADDRESS|local",
                       help="correlate on a running cluster (scheduler address, e.g. "
                            "tcp://HOST:8786) or on a local cluster ('local', --workers)")
    where.add_argument("--slurm", action="store_true",
                       help="correlate on Dask workers started as SLURM jobs (dask-jobqueue; "
                            "the --slurm-* flags, as for cpi-cl batch)")
    g.add_argument("--workers", type=int, default=None,
                   help="--dask local: worker processes (default: one per OpenCL device)")
    g.add_argument("--frames-per-task", type=int, default=None, metavar="N",
                   help=f"frames per range task (default: {RANGES_PER_WORKER} ranges per "
                        f"worker, at least {MIN_RANGE_FRAMES} frames each); each range's "
                        "partial moments are a Gamma-sized file in the output's folder")
    g.add_argument("--device", default=None,
                   help="PYOPENCL_CTX-style device for every worker (default: each worker's "
                        "PYOPENCL_CTX, else the GPU of its allocation, else the ranked best "
                        "device; docs/cluster.md)")
    g.add_argument("--retries", type=int, default=2,
                   help="reruns of a task that raised (default 2); lost workers are rerun by "
                        "Dask")
    g.add_argument("--resource", default=None, metavar="NAME",
                   help="run the range tasks only on workers with this resource, e.g. GPU")
    g.add_argument("--connect-timeout", type=float, default=30.0,
                   help="seconds to wait for the scheduler")
    s = p.add_argument_group("SLURM (with --slurm)")
    for name, kind, text in SLURM_FLAGS:
        s.add_argument(f"--slurm-{name.replace('_', '-')}", dest=f"slurm_{name}", type=kind,
                       default=None, help=text)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cpi_cl.correlation.correlator import check_differential, correlate_sources
    from cpi_cl.correlation.h5file import output_kind, write_result
    from cpi_cl.correlation.sources import RawSpec, open_frames
    from cpi_cl.correlation.tiled import correlate_tiled
    from cpi_cl.errors import ResourceLimitError
    from cpi_cl.model.layout import Binning, Roi, resolve_layout
    from cpi_cl.system.memory import parse_size

    out = Path(args.output)
    output_kind(out)  # a bad extension fails before any work
    check_differential(args.differential, args.kappa)
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"{out} exists (use --overwrite to replace it)")
    if not out.parent.is_dir() and str(out.parent):
        raise CPIError(f"output folder does not exist: {out.parent}")
    if args.frames_b is None and (args.roi_a is None or args.roi_b is None):
        raise CPIError("with one frame stack give both --roi-a and --roi-b (two regions of one "
                       "sensor), or give FRAMES_B")
    raw = None
    if args.raw_dtype is not None or args.raw_shape is not None:
        if args.raw_dtype is None or args.raw_shape is None:
            raise CPIError("raw input needs both --raw-dtype and --raw-shape")
        raw = RawSpec(args.raw_dtype, args.raw_shape, args.raw_offset)
    budget = parse_size(args.memory_budget) if args.memory_budget else None
    tile = parse_size(args.tile_size) if args.tile_size else None
    if tile is not None and output_kind(out) != "h5":
        raise CPIError("--tile-size (out-of-core correlation) writes an .h5 dataset file")
    if tile is not None and args.contiguous:
        raise CPIError("--tile-size writes Gamma in chunks, tile by tile: drop --contiguous")
    from cpi_cl.request.requests import setup_record_from_args

    setup = setup_record_from_args(args, args.aperture)  # checked before any work
    on_dask = bool(args.dask) or args.slurm
    if on_dask and setup is not None:
        raise CPIError("a Dask run (--dask, --slurm) does not record a setup yet: correlate "
                       "without --setup and its flags, or in one process")
    slurm_opts = _cluster_checks(args) if on_dask else None
    if not on_dask and (args.workers is not None or args.frames_per_task is not None):
        raise CPIError("--workers and --frames-per-task are for a Dask run (--dask ADDRESS, "
                       "--dask local or --slurm)")

    sources = []
    try:
        sa = open_frames(args.frames_a, raw=raw, packed_width=args.bit_packed)
        sources.append(sa)
        sb = None
        if args.frames_b is not None:
            sb = open_frames(args.frames_b, raw=raw, packed_width=args.bit_packed)
            sources.append(sb)
        roi_a = Roi.parse(args.roi_a) if args.roi_a else None
        roi_b = Roi.parse(args.roi_b) if args.roi_b else None
        la = resolve_layout("a", sa, roi_a, Binning(*args.bin_a, args.bin_mode, args.crop),
                            args.pitch_a)
        lb = resolve_layout("b", sb or sa, roi_b, Binning(*args.bin_b, args.bin_mode, args.crop),
                            args.pitch_b)
        total = min(sa.n_frames, args.max_frames or sa.n_frames)
        if on_dask:
            return _run_on_dask(args, out, sa, sb, la, lb, raw, budget, tile, slurm_opts)
        bar = None
        if not (args.quiet or args.json):
            from tqdm import tqdm

            bar = tqdm(total=total, desc="correlate", unit="frame", file=sys.stderr,
                       leave=False, dynamic_ncols=True)

        def progress(done: int, _total: int) -> None:
            if bar is not None:
                bar.update(done - bar.n)

        options = dict(
            kappa=args.kappa, quantity="g2-1" if args.g2 else "gamma",
            differential=args.differential, path=args.path, memory_budget=budget,
            chunk_frames=args.chunk_frames, max_frames=args.max_frames,
            offset_a=args.offset_a, offset_b=args.offset_b, hash_inputs=not args.no_hash,
            progress=progress, unit=args.unit)
        res = None
        try:
            if tile is None:
                try:
                    res = correlate_sources(sa, sb, la, lb, **options)
                except ResourceLimitError:
                    if output_kind(out) != "h5":
                        raise
            if res is None:  # Gamma does not fit the budget (or tiles were asked for)
                if bar is not None:
                    bar.reset(total=None)
                res = correlate_tiled(sa, sb, la, lb, out, max_tile_bytes=tile,
                                      overwrite=args.overwrite, setup=setup, **options)
        finally:
            if bar is not None:
                bar.close()
    finally:
        for s in sources:
            s.close()
    ooc = res.stats.get("out_of_core")
    res.setup = setup
    path = out if ooc else write_result(out, res, overwrite=args.overwrite,
                                        chunked=not args.contiguous)
    summary = {"output": str(path), **res.summary()}
    if args.json:
        print(json.dumps(summary))
    else:
        st = res.stats
        print(f"correlated {res.n_frames} frames: D_A {tuple(res.layout_a['shape'])} x D_B "
              f"{tuple(res.layout_b['shape'])} -> {res.quantity}"
              f"{' (differential)' if res.differential else ''} {tuple(res.gamma.shape)} "
              f"in {st['seconds']:.2f} s ({st['frames_per_s']} frames/s, {st['gflops']} GFLOP/s)")
        print(f"compute path: {res.compute_path} -- {res.path_reason}")
        if ooc:
            print(f"out of core: Gamma {ooc['gamma_bytes'] / 2**20:.1f} MiB in "
                  f"{ooc['tiles'][0]} x {ooc['tiles'][1]} tiles of {ooc['tile_rows'][0]} x "
                  f"{ooc['tile_rows'][1]} binned rows; each frame file read "
                  f"{ooc['frame_passes']} times")
        print(f"peak memory {st['peak_rss'] / 2**20:.0f} MiB of a "
              f"{st['memory_budget'] / 2**20:.0f} MiB budget; chunks of {st['chunk_frames']} "
              "frames")
        if res.g2_undefined:
            print(f"warning: {res.g2_undefined} pixel pairs with zero mean product set to 0 in "
                  "g2 - 1", file=sys.stderr)
        print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------------------------------------
# --dask / --slurm
# ------------------------------------------------------------------------------------------------
def _cluster_checks(args: argparse.Namespace):
    """Refuse what a Dask run cannot do before any work; with ``--slurm`` check SLURM (a
    missing ``sbatch`` fails in a second) and return its resolved options."""
    if args.dask is not None and not args.dask.strip():
        raise CPIError("--dask needs a scheduler address (tcp://HOST:8786) or 'local'")
    if args.workers is not None and (args.dask != "local" or args.workers < 1):
        raise CPIError("--workers N (N >= 1) sets the workers of a local cluster (--dask local)")
    if args.frames_per_task is not None and args.frames_per_task < 1:
        raise CPIError("--frames-per-task must be >= 1")
    if args.retries < 0:
        raise CPIError("--retries must be >= 0")
    if not args.slurm:
        if any(getattr(args, k) is not None for k in vars(args) if k.startswith("slurm_")):
            raise CPIError("the --slurm-* flags configure --slurm workers")
        return None
    from cpi_cl.cli.batch_cmd import _check_resource, _slurm_options
    from cpi_cl.distributed import slurm

    opts = _slurm_options(args, {})
    opts = opts.resolved(slurm.preflight(opts.queue))
    _check_resource(args.resource, opts)
    return opts


def _worker_path(spec: str) -> str:
    """A frame spec (``FILE`` or ``FILE::KEY``) with an absolute file path: a worker's
    current folder is not ours."""
    from cpi_cl.correlation.sources import split_spec

    path, key = split_spec(spec)
    return str(path.resolve()) + (f"::{key}" if key else "")


def _tile_rows(la, lb, tile_bytes: int) -> tuple[int, int]:
    """Binned rows of D_A and D_B per tile so that a tile's float32 Gamma is at most
    ``tile_bytes``: all of D_B's rows when one row of D_A times D_B fits, evened out over the
    tiles (as :func:`cpi_cl.correlation.tiled.plan_tiles` shapes them)."""
    na, nb = la.shape[0], lb.shape[0]
    row_a, row_b = la.n_pix // na, lb.n_pix // nb
    if 4 * row_a * lb.n_pix <= tile_bytes:
        ra, rb = min(na, tile_bytes // (4 * row_a * lb.n_pix)), nb
    else:
        ra, rb = 1, max(1, min(nb, tile_bytes // (4 * row_a * row_b)))
    return -(-na // -(-na // ra)), -(-nb // -(-nb // rb))


def _run_on_dask(args: argparse.Namespace, out, sa, sb, la, lb, raw, budget: int | None,
                 tile: int | None, slurm_opts) -> int:
    """``correlate --dask`` / ``--slurm``: frame ranges (x tiles) on the cluster's workers
    (:func:`cpi_cl.distributed.tiles.start_correlate_distributed`), the inputs hashed here
    meanwhile for the provenance; prints the same lines (or JSON) as the local command."""
    import contextlib
    import math
    import signal
    import time

    from cpi_cl.cli.batch_cmd import _cluster, _job_watch, _raise_interrupt
    from cpi_cl.correlation.correlator import _FileHasher, _inputs, _paired_sources
    from cpi_cl.correlation.h5file import read_result
    from cpi_cl.distributed.plugin import OpenCLPlugin
    from cpi_cl.distributed.tiles import start_correlate_distributed

    same, src_b, n, _ = _paired_sources(sa, sb, args.max_frames)
    rows = _tile_rows(la, lb, tile) if tile is not None else None
    cluster_args = argparse.Namespace(**{**vars(args),
                                         "dask": None if args.dask == "local" else args.dask})
    hasher = None
    bar = None
    gone: list[str] = []
    t0 = time.perf_counter()
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    stack = contextlib.ExitStack()
    try:
        try:
            client, where, devices, slurm_ids = stack.enter_context(
                _cluster(cluster_args, slurm_opts))
        except OSError as exc:  # no scheduler there (Dask's connection timeout included)
            what = ("a local cluster" if args.dask == "local" else
                    f"the scheduler at {args.dask}" if args.dask else "SLURM's cluster")
            raise CPIError(f"cannot start or reach {what}: {exc}") from None
        with stack:
            client.register_plugin(OpenCLPlugin(device=args.device, devices=devices))
            workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            if slurm_opts is not None:
                workers = max(workers, int(slurm_opts.jobs))
            per = args.frames_per_task or min(n, max(
                MIN_RANGE_FRAMES, math.ceil(n / (RANGES_PER_WORKER * max(1, workers)))))
            if not (args.quiet or args.json):
                from tqdm import tqdm

                bar = tqdm(total=n, desc="correlate", unit="frame", file=sys.stderr,
                           leave=False, dynamic_ncols=True)

            def progress(done: int, tasks: int) -> None:
                if bar is not None:
                    bar.update(n * done // tasks - bar.n)

            files = [s.file for s in (sa, src_b) if s.file is not None]
            hasher = None if args.no_hash else _FileHasher(files).start()

            def provenance() -> list[dict]:
                digests = hasher.result() if hasher is not None else {}
                return _inputs(sa, src_b, same, digests, n)

            run_ = start_correlate_distributed(
                client, _worker_path(args.frames_a), la, lb, out.resolve(),
                frames_b=None if args.frames_b is None else _worker_path(args.frames_b),
                tile_rows=rows, frames_per_task=per, n_frames=n, kappa=args.kappa,
                quantity="g2-1" if args.g2 else "gamma", differential=args.differential,
                path=args.path, chunk_frames=args.chunk_frames, memory_budget=budget,
                offset_a=args.offset_a, offset_b=args.offset_b, unit=args.unit,
                overwrite=args.overwrite, retries=args.retries,
                resources={args.resource: 1} if args.resource else None, raw=raw,
                packed_width=args.bit_packed, contiguous=args.contiguous,
                provenance=provenance, record={"cluster": where, "workers": workers})

            def on_gone(message: str) -> None:
                gone.append(message)
                run_.cancel()

            try:
                with _job_watch(client, slurm_ids, on_gone):
                    run_.result(progress=progress)
            except Exception:
                if gone:
                    print(f"cpi-cl correlate: stopped: {gone[0]}", file=sys.stderr)
                    return 1
                raise
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if bar is not None:
            bar.close()
        if hasher is not None:
            hasher.stop()
    res = read_result(out, lazy=True)
    st = res.stats
    d = st.get("dask", {})
    summary = {"output": str(out), **res.summary(),
               "wall_seconds": round(time.perf_counter() - t0, 3)}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"correlated {res.n_frames} frames: D_A {tuple(res.layout_a['shape'])} x D_B "
          f"{tuple(res.layout_b['shape'])} -> {res.quantity}"
          f"{' (differential)' if res.differential else ''} {tuple(res.gamma.shape)} "
          f"in {st['seconds']:.2f} s ({st['frames_per_s']} frames/s, {st['gflops']} GFLOP/s)")
    print(f"compute path: {res.compute_path} -- {res.path_reason}")
    print(f"on Dask: {d.get('cluster')}: {d.get('frame_ranges')} frame range(s) of at most "
          f"{d.get('frames_per_range')} frames x {d.get('tiles')} tile(s), {d.get('tasks')} "
          f"tasks, {st.get('task_seconds')} s in the range tasks; device {res.device}")
    with contextlib.suppress(AttributeError):
        res.gamma.close()
    print(f"wrote {out} ({summary['wall_seconds']:.1f} s with the cluster's start)")
    return 0
