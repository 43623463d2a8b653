"""Service settings: one frozen object built from the ``cpi-cl serve`` flags (all have defaults)."""

from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from cpi_cl.files.isolated import ValidatorLimits

GiB = 1 << 30


def default_data_dir() -> Path:
    """``$CPI_CL_DATA_DIR`` or ``~/.local/share/cpi-cl/service``."""
    env = os.environ.get("CPI_CL_DATA_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "cpi-cl" / "service"


#: environment variable naming the server process that started a worker (it checks it at start)
SERVER_PID_ENV = "CPI_CL_SERVER_PID"

@dataclass(frozen=True)
class Settings:
    """Everything the server and its workers need to agree on."""

    data_dir: Path = field(default_factory=default_data_dir)
    host: str = "127.0.0.1"
    port: int = 8765
    workers: int | None = None  #: None: one per OpenCL device
    no_auth: bool = False
    engine: str = "auto"
    #: bytes one job's refocus may hold, host and device (None: the engine's default, half the
    #: available memory); a chunked HDF5/Zarr Gamma above it is streamed in slabs
    memory_budget: int | None = None
    #: bytes of host memory all live acquisitions may hold together (None: memory_budget, else
    #: 75 % of the memory available when the server starts); each holds ~5 copies of its Gamma
    live_memory_bytes: int | None = None
    #: what the child process that first parses an uploaded HDF5/TIFF/Zarr file may use:
    #: bytes of address space, and seconds of CPU time (twice that of wall-clock time)
    validator_memory_bytes: int = 2 * GiB
    validator_seconds: float = 60.0
    shared_root: Path | None = None
    max_upload_bytes: int = 64 * GiB
    max_dataset_bytes: int = 64 * GiB  #: uncompressed bytes of one dataset's primary array
    min_free_bytes: int = 1 * GiB  #: keep at least this much disk free after an upload
    quota_bytes: int = 500 * GiB  #: per user: datasets + uploads in progress
    max_active_jobs: int = 16  #: per user: accepted + running
    lease_seconds: float = 30.0
    max_attempts: int = 3  #: lost-worker retries before a job fails
    upload_expiry_seconds: float = 24 * 3600.0
    request_timeout: float = 60.0  #: idle time allowed while reading a request body
    poll_seconds: float = 0.1  #: how often an idle worker looks for work
    # -- the HTTP layer (server/guard.py, server/serving.py) ---------------------------------
    max_json_bytes: int = 1 << 20  #: bytes of any request body other than a tus PATCH
    header_timeout: float = 10.0  #: seconds to receive a whole request head
    body_timeout: float = 30.0  #: seconds any body may take before min_body_rate applies
    min_body_rate: float = 1024.0  #: bytes/s a body must average once body_timeout passed
    keep_alive_timeout: float = 5.0  #: seconds an idle keep-alive connection stays open
    max_connections: int | None = None  #: open sockets; None: from RLIMIT_NOFILE
    public_url: str | None = None  #: absolute links start with it (else the local address)
    trusted_proxies: str = ""  #: comma-separated peers whose X-Forwarded-Proto/-Host count
    metrics_public: bool = False  #: /metrics without a token

    @property
    def validator_limits(self) -> ValidatorLimits:
        return ValidatorLimits(memory_bytes=self.validator_memory_bytes,
                               cpu_seconds=max(1, math.ceil(self.validator_seconds)),
                               wall_seconds=2 * self.validator_seconds)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "store.sqlite"

    def to_json(self) -> str:
        d = asdict(self)
        d["data_dir"] = str(self.data_dir)
        d["shared_root"] = None if self.shared_root is None else str(self.shared_root)
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> Settings:
        d = json.loads(text)
        d["data_dir"] = Path(d["data_dir"])
        d["shared_root"] = None if d.get("shared_root") is None else Path(d["shared_root"])
        return cls(**d)

    def prepare(self) -> None:
        """Create the folder layout under ``data_dir``, private to the service's account:
        folders 0700 and the store 0600 (existing ones are narrowed too)."""
        self.data_dir.mkdir(parents=True, exist_ok=True, mode=PRIVATE_DIR)
        os.chmod(self.data_dir, PRIVATE_DIR)
        for sub in ("uploads", "datasets", "jobs"):
            (self.data_dir / sub).mkdir(exist_ok=True, mode=PRIVATE_DIR)
            os.chmod(self.data_dir / sub, PRIVATE_DIR)
        # SQLite gives the -wal and -shm files the main file's mode, so create that one 0600
        os.close(os.open(self.db_path, os.O_WRONLY | os.O_CREAT, PRIVATE_FILE))
        for suffix in ("", "-wal", "-shm"):
            with contextlib.suppress(FileNotFoundError):
                os.chmod(f"{self.db_path}{suffix}", PRIVATE_FILE)


PRIVATE_DIR = 0o700
PRIVATE_FILE = 0o600


def private_umask() -> None:
    """Files and folders the service creates from now on are its account's alone (umask 077).

    Call it before :mod:`cpi_cl.system.atomic` is imported: that module reads the umask once."""
    os.umask(0o077)
