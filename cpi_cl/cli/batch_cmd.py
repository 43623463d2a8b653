"""``cpi-cl batch MANIFEST``: refocus a list of datasets on a Dask cluster.

Runs on a ``LocalCluster`` on this machine by default, on an existing scheduler with
``--dask tcp://HOST:8786``, or on SLURM with ``--slurm`` (see ``docs/cluster.md``). Outputs whose
sidecar ``OUTPUT.cpi-done.json`` verifies (hash of the output and of the inputs) are skipped, so
rerunning an interrupted batch does only what is left; Ctrl-C (or SIGTERM) cancels it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
import time
from pathlib import Path

from cpi_cl.cli import options
from cpi_cl.errors import CPIError

EXIT_FAILED, EXIT_CANCELLED = 1, 130
#: ``--slurm-NAME`` flags: (key of the [slurm] table, type, help)
SLURM_FLAGS = (
    ("queue", str, "partition"), ("account", str, "account"),
    ("gres", str, "generic resources per job, e.g. gpu:1 (default: none)"),
    ("walltime", str, "HH:MM:SS per job"),
    ("memory", str, "memory per job, e.g. 32GB (default: the partition's, at most 16GiB)"),
    ("cpus", int, "CPU cores per job (default: the partition's, at most 4)"),
    ("jobs", int, "jobs (= workers)"),
    ("device", str, "PYOPENCL_CTX inside each job (default: none; the GPU the job was "
     "allocated, else the best ranked device)"),
    ("interface", str, "network interface of the scheduler and the workers, e.g. ib0"),
    ("scheduler_host", str, "address the scheduler listens on (default 127.0.0.1)"),
    ("scheduler_interface", str, "network interface of the scheduler alone"),
    ("worker_host", str, "address the workers listen on (default 127.0.0.1)"),
    ("dashboard", str, "scheduler dashboard HOST:PORT (default: none)"),
    ("worker_dashboard", str, "workers' dashboard HOST:PORT, e.g. 127.0.0.1:0 (default: none)"),
    ("start_timeout", float, "seconds to wait for the first worker before cancelling the "
     "jobs (default 600)"),
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="refocus the datasets of a manifest on a Dask cluster "
                       "(local, --dask ADDRESS or --slurm)")
    p.add_argument("manifest", type=Path, help="TOML or YAML manifest: [[job]] dataset, output, "
                   "optics, z, transform, aperture, correction, ...")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--dask", metavar="ADDRESS",
                       help="scheduler of a running cluster, e.g. tcp://HOST:8786")
    where.add_argument("--slurm", action="store_true",
                       help="start workers as SLURM jobs (dask-jobqueue; the manifest's "
                       "[slurm] table and the --slurm-* flags configure them)")
    p.add_argument("--workers", type=int, default=None,
                   help="local cluster: worker processes (default: one per OpenCL device)")
    p.add_argument("--device", default=None,
                   help="PYOPENCL_CTX-style device for every worker (default: each worker's "
                   "PYOPENCL_CTX, else the GPU its SLURM job was allocated, else the ranked "
                   "best device: see cpi-cl devices and docs/cluster.md)")
    p.add_argument("--chunk-planes", type=int, default=None,
                   help="planes per task (default: the manifest's [batch] chunk_planes, else 8)")
    p.add_argument("--shared-root", type=Path, default=None,
                   help="every dataset and output must lie under it (default: the manifest's "
                   "folder); all workers must see it at the same path")
    p.add_argument("--scratch", type=Path, default=None,
                   help="chunk files (default SHARED_ROOT/.cpi-cl-chunks)")
    p.add_argument("--retries", type=int, default=None,
                   help="reruns of a failed task (default 2); lost workers are rerun by Dask")
    p.add_argument("--slab-threshold", type=options.slab_threshold, default="2G", metavar="SIZE",
                   help="refocus one dataset whose Gamma (chunked HDF5 or Zarr) exceeds SIZE in "
                   "slabs across the workers, each reading its own rows (default 2G; 0: always; "
                   "off: never)")
    p.add_argument("--slab-rows", type=int, default=None, metavar="N",
                   help="rows of Gamma's first axis per slab task (default: about 2 slabs per "
                   "worker, at most 256 MiB each)")
    p.add_argument("--resource", default=None, metavar="NAME",
                   help="run chunks only on workers with this resource, e.g. GPU or OPENCL "
                   "(dask worker --resources GPU=1)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace outputs that exist but are not verified results of the inputs")
    p.add_argument("--dry-run", action="store_true",
                   help="plan and print what would run or be skipped; start nothing")
    p.add_argument("--connect-timeout", type=float, default=30.0,
                   help="seconds to wait for the scheduler")
    from cpi_cl.cli.options import add_unit_option

    add_unit_option(p, "length unit of the datasets' pitches and of the manifest's lengths, "
                       "written into every output: overrides the unit each dataset carries "
                       "(nothing is rescaled), for every job that names no 'unit' of its own "
                       "(a job naming another unit is an error). Default: each dataset's, or "
                       "unknown")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    s = p.add_argument_group("SLURM (with --slurm; override the manifest's [slurm] table)")
    for name, kind, text in SLURM_FLAGS:
        s.add_argument(f"--slurm-{name.replace('_', '-')}", dest=f"slurm_{name}", type=kind,
                       default=None, help=text)
    s.add_argument("--slurm-dry-run", action="store_true",
                   help="print the job script of one worker and exit (implies --slurm; "
                   "nothing is submitted or started)")
    p.set_defaults(func=run)


def _slurm_options(args: argparse.Namespace, table: dict):
    from cpi_cl.distributed.slurm import SlurmOptions

    d = dict(table)
    for name, _, _ in SLURM_FLAGS:
        v = getattr(args, f"slurm_{name}", None)
        if v is not None:
            d[name] = v
    return SlurmOptions.from_dict(d)


def _check_resource(resource: str | None, opts) -> None:
    """A chunk resource no SLURM worker advertises would leave every chunk queued forever."""
    if resource and resource not in opts.worker_resources:
        have = ", ".join(opts.worker_resources) or "none"
        raise CPIError(f"--resource {resource}: the SLURM workers advertise {have} "
                       "(GPU=1 comes with a gres that asks for a GPU, e.g. --slurm-gres gpu:1)")


def _print_job_script(args: argparse.Namespace, manifest) -> int:
    """``--slurm-dry-run``: the job script, with the partition's defaults when SLURM answers."""
    from cpi_cl.distributed import slurm

    opts = _slurm_options(args, manifest.slurm)
    nodes = None
    note = "SLURM not reachable: cpus and memory are the fallbacks"
    if opts.cpus is None or opts.memory is None:
        try:
            nodes = slurm.preflight(opts.queue)
            note = "cpus and memory from the partition"
        except CPIError as exc:
            note += f" ({exc})"
    else:
        note = ""
    opts = opts.resolved(nodes)
    _check_resource(args.resource or manifest.batch.get("resource"), opts)
    print(slurm.job_script(opts))
    print(f"cpi-cl batch: --slurm-dry-run, {opts.describe()}; nothing submitted"
          + (f"; {note}" if note else ""), file=sys.stderr)
    return 0


def _job_watch(client, slurm_ids: list[str], on_gone):
    """A :class:`~cpi_cl.distributed.slurm.JobWatch` over the SLURM jobs (none without)."""
    if not slurm_ids:
        return contextlib.nullcontext()
    from cpi_cl.distributed.slurm import JobWatch

    return JobWatch(client, slurm_ids, on_gone)


def _local_devices() -> list[str]:
    try:
        from cpi_cl.opencl.runtime import list_devices

        return [line.split()[0] for line in list_devices()]
    except Exception:
        return []


def _slurm_ready(args: argparse.Namespace, manifest):
    """The resolved ``[slurm]`` options, SLURM checked (before planning: a missing ``sbatch``
    or a bad partition fails in a second, not after hashing a campaign)."""
    from cpi_cl.distributed import slurm

    opts = _slurm_options(args, manifest.slurm)
    opts = opts.resolved(slurm.preflight(opts.queue))
    _check_resource(args.resource or manifest.batch.get("resource"), opts)
    return opts


@contextlib.contextmanager
def _cluster(args: argparse.Namespace, slurm_opts=None):
    """``(client, description, devices, SLURM job ids)`` for the chosen cluster
    (``slurm_opts`` from :func:`_slurm_ready` with ``--slurm``); closed on exit."""
    from distributed import Client, LocalCluster

    cluster = None
    devices: list[str] = []
    ids: list[str] = []
    try:
        if args.dask:
            client = Client(args.dask, timeout=args.connect_timeout)
            what = f"scheduler {args.dask}"
        elif args.slurm:
            from cpi_cl.distributed import slurm

            opts = slurm_opts
            cluster = slurm.make_cluster(opts)
            client = Client(cluster, timeout=args.connect_timeout)
            ids = slurm.submit_jobs(cluster, opts.jobs)
            if not (args.quiet or args.json):
                print(f"cpi-cl batch: submitted SLURM job(s) {', '.join(ids)}; waiting up to "
                      f"{opts.start_timeout:g} s for the first worker", file=sys.stderr)
            try:
                slurm.wait_for_workers(client, ids, opts.start_timeout)
            except BaseException:
                slurm.cancel_jobs(ids)
                with contextlib.suppress(Exception):
                    client.close(timeout=10)
                raise
            what = f"SLURM ({opts.describe()}, scheduler {cluster.scheduler_address})"
        else:
            local = _local_devices()
            n = args.workers or max(1, len(local))
            if n < 1:
                raise CPIError("--workers must be >= 1")
            if n > 1 and len(local) > 1:
                devices = local
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster, timeout=args.connect_timeout)
            what = f"local cluster ({n} worker{'s' if n != 1 else ''})"
        try:
            yield client, what, devices, ids
        finally:
            with contextlib.suppress(Exception):
                client.close(timeout=10)
    finally:
        submitted = []
        if cluster is not None and args.slurm:
            from cpi_cl.distributed.slurm import job_ids

            submitted = job_ids(cluster)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=20)
        if submitted:
            from cpi_cl.distributed.slurm import cancel_jobs

            # the cluster's close cancels its jobs, unless it timed out: no job outlives us
            cancel_jobs(submitted)


def _table(rows: list[dict]) -> str:
    cols = [("#", lambda i, r: str(i + 1)), ("dataset", lambda i, r: Path(r["dataset"]).name),
            ("output", lambda i, r: Path(r["output"]).name),
            ("planes", lambda i, r: str(r["planes"])), ("status", lambda i, r: r["status"]),
            ("chunks", lambda i, r: f"{r['chunks_done']}/{r['chunks']}" if r["chunks"] else "-"),
            ("seconds", lambda i, r: f"{r['compute_seconds']:.2f}" if r["chunks"] else "-"),
            ("note", lambda i, r: _short(r["error"] or r.get("note", "")))]
    cells = [[f(i, r) for _, f in cols] for i, r in enumerate(rows)]
    widths = [max(len(h), *(len(c[k]) for c in cells)) for k, (h, _) in enumerate(cols)]
    lines = ["  ".join(h.ljust(w) for (h, _), w in zip(cols, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def _short(text: str, n: int = 90) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n - 3] + "..."


def _apply_unit(manifest, unit: str | None) -> None:
    """``--unit``: the unit of every job that names none; a job naming another is an error."""
    if unit is None:
        return
    from cpi_cl.model.units import parse_unit

    for k, job in enumerate(manifest.jobs):
        own = job.get("unit")
        if own is None:
            job["unit"] = unit
            continue
        try:
            same = parse_unit(own) == unit
        except CPIError:
            same = False  # the request's validation names the bad unit
        if not same:
            raise CPIError(f"job {k + 1}: its unit {own!r} contradicts --unit {unit}")


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt()


def run(args: argparse.Namespace) -> int:
    from cpi_cl.distributed.manifest import read_manifest

    manifest = read_manifest(args.manifest)
    _apply_unit(manifest, getattr(args, "unit", None))
    if getattr(args, "slurm_dry_run", False):
        if args.dask:
            raise CPIError("--slurm-dry-run is for --slurm, not --dask")
        return _print_job_script(args, manifest)
    # SLURM first: without it --slurm fails at once, before planning hashes the datasets
    slurm_opts = _slurm_ready(args, manifest) if args.slurm and not args.dry_run else None

    from cpi_cl.distributed.batch import DEFAULT_CHUNK_PLANES, BatchRunner, Outcome
    from cpi_cl.distributed.manifest import plan_batch
    from cpi_cl.distributed.paths import as_roots, inside
    from cpi_cl.distributed.plugin import OpenCLPlugin

    opts = manifest.batch
    roots = as_roots(args.shared_root or manifest.folder)
    chunk_planes = args.chunk_planes or int(opts.get("chunk_planes", DEFAULT_CHUNK_PLANES))
    retries = args.retries if args.retries is not None else int(opts.get("retries", 2))
    if chunk_planes < 1 or retries < 0:
        raise CPIError("--chunk-planes must be >= 1 and --retries >= 0")
    scratch = inside(args.scratch or opts.get("scratch") or roots[0] / ".cpi-cl-chunks", roots,
                     base=manifest.folder)
    jobs = plan_batch(manifest, roots, overwrite=args.overwrite)
    pending = [j for j in jobs if j.status == "pending"]
    t0 = time.perf_counter()
    outcomes: list[Outcome]
    code = 0
    where = "-"
    if args.dry_run or not pending:
        outcomes = [Outcome(j, "skipped" if j.status == "skipped" else "would run",
                            chunks=0) for j in jobs]
        where = "dry run, no cluster started" if args.dry_run else \
            "nothing to do, no cluster started"
    else:
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            with _cluster(args, slurm_opts) as (client, where, devices, slurm_ids):
                client.register_plugin(OpenCLPlugin(device=args.device, devices=devices))
                runner = BatchRunner(client, jobs, roots=roots, scratch=scratch,
                                     chunk_planes=chunk_planes, retries=retries,
                                     resource=args.resource or opts.get("resource"),
                                     slab_threshold=args.slab_threshold,
                                     slab_rows=args.slab_rows)
                outcomes = runner.outcomes
                if not (args.quiet or args.json):
                    print(f"cpi-cl batch: {len(pending)} to run, {len(jobs) - len(pending)} "
                          f"complete, on {where}", file=sys.stderr)
                bar = None
                if not args.quiet:
                    from tqdm import tqdm

                    bar = tqdm(total=sum(j.planes for j in pending), unit="plane",
                               desc="planes", file=sys.stderr, disable=args.json)
                finished = [0]

                def on_job(oc: Outcome) -> None:
                    finished[0] += 1
                    if bar is not None:
                        bar.set_postfix_str(f"datasets {finished[0]}/{len(pending)}")

                gone: list[str] = []

                def on_gone(message: str) -> None:
                    gone.append(message)
                    runner.cancel()

                try:
                    runner.submit()
                    with _job_watch(client, slurm_ids, on_gone):
                        runner.wait(on_planes=None if bar is None else bar.update,
                                    on_job=on_job)
                    if gone:
                        code = EXIT_FAILED
                        print(f"cpi-cl batch: stopped: {gone[0]}; finished outputs are kept, "
                              "a rerun resumes the rest", file=sys.stderr)
                except KeyboardInterrupt:
                    runner.cancel()
                    code = EXIT_CANCELLED
                    print("cpi-cl batch: cancelled; finished outputs are kept, a rerun "
                          "resumes the rest", file=sys.stderr)
                finally:
                    if bar is not None:
                        bar.close()
        finally:
            signal.signal(signal.SIGTERM, old_term)
            with contextlib.suppress(OSError):
                scratch.rmdir()  # only when empty: kept chunks let a rerun resume
    rows = []
    for oc in sorted(outcomes, key=lambda o: o.job.index):
        row = oc.row()
        row["note"] = oc.job.note
        rows.append(row)
    if code == 0 and any(r["status"] == "failed" for r in rows):
        code = EXIT_FAILED
    summary = {"cluster": where, "seconds": round(time.perf_counter() - t0, 3),
               "jobs": rows, "exit": code}
    if args.json:
        print(json.dumps(summary))
    else:
        print(_table(rows))
        counts = {s: sum(r["status"] == s for r in rows) for s in
                  ("done", "skipped", "failed", "cancelled", "would run")}
        started = not (args.dry_run or not pending)
        print(", ".join(f"{v} {k}" for k, v in counts.items() if v)
              + f" in {summary['seconds']:.1f} s " + (f"on {where}" if started else f"({where})"))
    return code
