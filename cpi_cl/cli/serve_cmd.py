"""``cpi-cl serve``: the job-queue HTTP service (uploads, jobs, results) on uvicorn."""

from __future__ import annotations

import argparse
from pathlib import Path

from cpi_cl.cli import options
from cpi_cl.engines import ENGINES
from cpi_cl.errors import CPIError
from cpi_cl.system.memory import parse_size

GiB = 1 << 30


def register(sub: argparse._SubParsersAction) -> None:
    from cpi_cl.server.config import Settings, default_data_dir

    d = Settings()
    p = sub.add_parser("serve", help="run the HTTP service (tus uploads, OGC processes/jobs)")
    p.add_argument("--data-dir", type=Path, default=None,
                   help=f"store, uploads, datasets and results (default {default_data_dir()})")
    p.add_argument("--host", default=d.host, help=f"address to bind (default {d.host})")
    p.add_argument("--port", type=int, default=d.port, help=f"port (default {d.port})")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: one per OpenCL device; 0: none)")
    p.add_argument("--no-auth", action="store_true",
                   help="single-user laptop mode: no tokens, every request is the admin 'local'")
    p.add_argument("--engine", choices=ENGINES, default=d.engine,
                   help="refocus engine of the workers: auto (default: opencl when a device "
                   "can run the kernels, else host), opencl (float32 on the device, no "
                   "fallback), host (NumPy/SciPy float32) or reference (NumPy float64, slow; "
                   "for checking)")
    p.add_argument("--shared-root", type=Path, default=None,
                   help="folder whose files may be registered as datasets without upload")
    p.add_argument("--max-upload-gib", type=float, default=d.max_upload_bytes / GiB,
                   help="largest file one upload may declare, in GiB (default %(default)g)")
    p.add_argument("--memory-budget", default=None, metavar="SIZE",
                   help="bytes one job's refocus may hold, host and device together (512M, 4G; "
                   "default: half the available memory): a chunked HDF5 or Zarr Gamma larger "
                   "than fits is read and refocused slab by slab")
    p.add_argument("--live-memory", default=None, metavar="SIZE",
                   help="host memory all live acquisitions may hold together (each holds about "
                   "5 copies of its float32 Gamma; default: --memory-budget, else 75%% of the "
                   "memory available at start)")
    p.add_argument("--validator-memory", default=None, metavar="SIZE",
                   help="address space of the child process that first parses an uploaded "
                   "HDF5, TIFF or Zarr file (default 2G): a file whose parser needs more is "
                   "refused")
    p.add_argument("--validator-seconds", type=float, default=d.validator_seconds,
                   help="CPU seconds that child may use (twice that of wall-clock time; "
                   "default %(default)g)")
    p.add_argument("--max-dataset-bytes", type=int, default=d.max_dataset_bytes,
                   help="uncompressed bytes of one dataset's Gamma or frame stack (a small "
                   "compressed upload can declare a huge array; default %(default)s)")
    p.add_argument("--min-free-gib", type=float, default=d.min_free_bytes / GiB,
                   help="disk kept free: uploads that would eat into it are refused")
    p.add_argument("--quota-gib", type=float, default=d.quota_bytes / GiB,
                   help="per-user bytes of datasets and uploads in progress")
    p.add_argument("--max-active-jobs", type=int, default=d.max_active_jobs,
                   help="per-user accepted + running jobs")
    p.add_argument("--lease-seconds", type=float, default=d.lease_seconds,
                   help="a worker that misses heartbeats this long loses its job")
    p.add_argument("--max-attempts", type=int, default=d.max_attempts,
                   help="lost-worker attempts before a job fails")
    p.add_argument("--upload-expiry-hours", type=float, default=d.upload_expiry_seconds / 3600,
                   help="an unfinished upload is discarded this long after it was created "
                   "(default %(default)g)")
    p.add_argument("--request-timeout", type=float, default=d.request_timeout,
                   help="seconds a request body may stall")
    # -- the HTTP layer: slow clients, body sizes, links, metrics (server/guard.py, serving.py)
    p.add_argument("--max-json-kib", type=float, default=d.max_json_bytes / 1024,
                   help="bytes of any request body but a tus PATCH, counted as they arrive "
                   f"(default {d.max_json_bytes // 1024} KiB)")
    p.add_argument("--header-timeout", type=float, default=d.header_timeout,
                   help="seconds a connection has to send a whole request head "
                   f"(default {d.header_timeout:g})")
    p.add_argument("--body-timeout", type=float, default=d.body_timeout,
                   help="seconds a body may take before --min-body-rate applies "
                   f"(default {d.body_timeout:g})")
    p.add_argument("--min-body-rate", type=float, default=d.min_body_rate,
                   help="bytes/s a body must average after --body-timeout "
                   f"(default {d.min_body_rate:g}; 0: no rate)")
    p.add_argument("--keep-alive-timeout", type=float, default=d.keep_alive_timeout,
                   help=f"seconds an idle connection stays open (default {d.keep_alive_timeout:g})")
    p.add_argument("--max-connections", type=int, default=None,
                   help="open client sockets (default and ceiling: from the file-descriptor "
                   "limit, raised to its hard limit at start)")
    p.add_argument("--public-url", default=None,
                   help="absolute links and Location start with this URL (behind a reverse "
                   "proxy); default: the address the connection arrived on, never Host")
    p.add_argument("--trusted-proxy", action="append", default=[], metavar="ADDRESS",
                   help="a peer address whose X-Forwarded-Proto/-Host are believed (repeatable)")
    p.add_argument("--metrics-public", action="store_true",
                   help="serve /metrics without a token (default: an admin or metrics token)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                   help="JSON log lines on stderr at this level and above")
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run jobs on the Dask scheduler at ADDRESS (tcp://HOST:8786) instead of "
                   "local workers; the data dir must be on storage every Dask worker shares "
                   "(docs/cluster.md)")
    p.add_argument("--dask-chunk-planes", type=int, default=8, help="planes per Dask task")
    p.add_argument("--dask-chunk-frames", type=int, default=None,
                   help="frames per correlation task of reconstruct jobs (default: a few tasks)")
    p.add_argument("--dask-slab-threshold", type=options.slab_threshold, default="2G",
                   metavar="SIZE",
                   help="refocus one dataset whose Gamma (chunked HDF5 or Zarr) exceeds SIZE in "
                   "slabs across the Dask workers (default 2G; 0: always; off: never)")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    from cpi_cl.server.config import Settings, default_data_dir
    from cpi_cl.server.urls import check_public_url

    if args.port < 0 or args.port > 65535:
        raise CPIError(f"--port must be 0-65535, got {args.port}")
    if args.workers is not None and args.workers < 0:
        raise CPIError("--workers must be >= 0")
    for flag in ("header_timeout", "body_timeout", "keep_alive_timeout", "max_json_kib",
                 "validator_seconds"):
        if not getattr(args, flag) > 0:
            raise CPIError(f"--{flag.replace('_', '-')} must be positive")
    if args.min_body_rate < 0:
        raise CPIError("--min-body-rate must be >= 0")
    if args.max_connections is not None and args.max_connections < 1:
        raise CPIError("--max-connections must be >= 1")
    try:
        public_url = None if args.public_url is None else check_public_url(args.public_url)
    except ValueError as exc:
        raise CPIError(str(exc)) from exc
    if args.max_dataset_bytes < 1:
        raise CPIError("--max-dataset-bytes must be >= 1")
    return Settings(
        data_dir=(args.data_dir or default_data_dir()).resolve(),
        host=args.host, port=args.port, workers=args.workers, no_auth=args.no_auth,
        engine=args.engine,
        memory_budget=None if args.memory_budget is None else parse_size(args.memory_budget),
        live_memory_bytes=None if args.live_memory is None else parse_size(args.live_memory),
        validator_memory_bytes=(Settings.validator_memory_bytes if args.validator_memory is None
                                else parse_size(args.validator_memory)),
        validator_seconds=args.validator_seconds,
        shared_root=None if args.shared_root is None else args.shared_root.resolve(),
        max_upload_bytes=int(args.max_upload_gib * GiB),
        max_dataset_bytes=args.max_dataset_bytes,
        min_free_bytes=int(args.min_free_gib * GiB),
        quota_bytes=int(args.quota_gib * GiB),
        max_active_jobs=args.max_active_jobs,
        lease_seconds=args.lease_seconds, max_attempts=args.max_attempts,
        upload_expiry_seconds=args.upload_expiry_hours * 3600,
        request_timeout=args.request_timeout,
        max_json_bytes=int(args.max_json_kib * 1024), header_timeout=args.header_timeout,
        body_timeout=args.body_timeout, min_body_rate=args.min_body_rate,
        keep_alive_timeout=args.keep_alive_timeout, max_connections=args.max_connections,
        public_url=public_url, trusted_proxies=",".join(args.trusted_proxy),
        metrics_public=args.metrics_public,
    )


def run(args: argparse.Namespace) -> int:
    from cpi_cl.extras import require

    require("service")
    if args.dask:
        require("cluster", ("dask", "distributed"))
    from cpi_cl.server.config import private_umask

    private_umask()  # first: cpi_cl.system.atomic reads the umask once, when imported
    from cpi_cl.server import logs
    from cpi_cl.server.app import create_app
    from cpi_cl.server.serving import serve

    settings = settings_from_args(args)
    if args.dask:  # the Dask executor replaces the local worker pool
        import dataclasses

        settings = dataclasses.replace(settings, workers=0)
    logs.setup(args.log_level)
    app = create_app(settings)
    if args.dask:
        from cpi_cl.server.dask_executor import attach

        attach(app, args.dask, chunk_planes=args.dask_chunk_planes,
               chunk_frames=args.dask_chunk_frames, slab_threshold=args.dask_slab_threshold)
    print(f"cpi-cl service on http://{settings.host}:{settings.port}/ "
          f"(data in {settings.data_dir}{', no auth' if settings.no_auth else ''})", flush=True)
    serve(app, settings, args.log_level)
    return 0
