"""Timestamps in documents: RFC 3339 UTC strings (``2026-01-02T03:04:05.678Z``) from the store's
epoch seconds."""

from __future__ import annotations

import time


def rfc3339(t: float) -> str:
    """``t`` (seconds since the epoch, UTC) as an RFC 3339 date-time with milliseconds."""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"
