"""Service settings: one frozen object built from the ``cpi-cl serve`` flags (all have defaults)."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

GiB = 1 << 30


def default_data_dir() -> Path:
    """``$CPI_CL_DATA_DIR`` or ``~/.local/share/cpi-cl/service``."""
    env = os.environ.get("CPI_CL_DATA_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "cpi-cl" / "service"


@dataclass(frozen=True)
class Settings:
    """Everything the server and its workers need to agree on."""

    data_dir: Path = field(default_factory=default_data_dir)
    host: str = "127.0.0.1"
    port: int = 8765
    workers: int | None = None  #: None: one per OpenCL device
    no_auth: bool = False
    engine: str = "opencl"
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
        """Create the folder layout under ``data_dir``."""
        for sub in ("uploads", "datasets", "jobs"):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)
