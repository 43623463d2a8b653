"""``cpi-cl serve``: the job-queue HTTP service (uploads, jobs, results) on uvicorn."""

from __future__ import annotations

import argparse
from pathlib import Path

from cpi_cl.errors import CPIError

GiB = 1 << 30


def register(sub: argparse._SubParsersAction) -> None:
    from server.config import Settings, default_data_dir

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
    p.add_argument("--engine", choices=("opencl", "reference"), default=d.engine)
    p.add_argument("--shared-root", type=Path, default=None,
                   help="folder whose files may be registered as datasets without upload")
    p.add_argument("--max-upload-gib", type=float, default=d.max_upload_bytes / GiB)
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
    p.add_argument("--upload-expiry-hours", type=float, default=d.upload_expiry_seconds / 3600)
    p.add_argument("--request-timeout", type=float, default=d.request_timeout,
                   help="seconds a request body may stall")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run jobs on the Dask scheduler at ADDRESS (tcp://HOST:8786) instead of "
                   "local workers; the data dir must be on storage every Dask worker shares "
                   "(docs/cluster.md)")
    p.add_argument("--dask-chunk-planes", type=int, default=8, help="planes per Dask task")
    p.add_argument("--dask-chunk-frames", type=int, default=None,
                   help="frames per correlation task of reconstruct jobs (default: a few tasks)")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    from server.config import Settings, default_data_dir

    if args.port < 0 or args.port > 65535:
        raise CPIError(f"--port must be 0-65535, got {args.port}")
    if args.workers is not None and args.workers < 0:
        raise CPIError("--workers must be >= 0")
    if args.max_dataset_bytes < 1:
        raise CPIError("--max-dataset-bytes must be >= 1")
    return Settings(
        data_dir=(args.data_dir or default_data_dir()).resolve(),
        host=args.host, port=args.port, workers=args.workers, no_auth=args.no_auth,
        engine=args.engine,
        shared_root=None if args.shared_root is None else args.shared_root.resolve(),
        max_upload_bytes=int(args.max_upload_gib * GiB),
        max_dataset_bytes=args.max_dataset_bytes,
        min_free_bytes=int(args.min_free_gib * GiB),
        quota_bytes=int(args.quota_gib * GiB),
        max_active_jobs=args.max_active_jobs,
        lease_seconds=args.lease_seconds, max_attempts=args.max_attempts,
        upload_expiry_seconds=args.upload_expiry_hours * 3600,
        request_timeout=args.request_timeout,
    )


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from server import logs
    from server.app import create_app

    settings = settings_from_args(args)
    if args.dask:  # the Dask executor replaces the local worker pool
        import dataclasses

        settings = dataclasses.replace(settings, workers=0)
    logs.setup(args.log_level)
    app = create_app(settings)
    if args.dask:
        from server.dask_executor import attach

        attach(app, args.dask, chunk_planes=args.dask_chunk_planes,
               chunk_frames=args.dask_chunk_frames)
    print(f"cpi-cl service on http://{settings.host}:{settings.port}/ "
          f"(data in {settings.data_dir}{', no auth' if settings.no_auth else ''})", flush=True)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level,
                access_log=False, timeout_keep_alive=30, timeout_graceful_shutdown=10)
    return 0
