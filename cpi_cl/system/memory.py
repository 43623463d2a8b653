"""Memory budget parsing and resident-set measurements (Linux ``/proc``, ``getrusage``)."""

from __future__ import annotations

import os
import re
import resource
import threading
import time

from cpi_cl.errors import CPIError

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
FALLBACK_BUDGET = 2 << 30


def parse_size(text: str | int | float) -> int:
    """``"2G"``, ``"512MiB"``, ``"1.5g"``, ``"1000000"`` -> bytes (binary units)."""
    if isinstance(text, (int, float)):
        value = int(text)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kmgtKMGT]?)(?:i?[bB])?\s*", str(text))
        if not m:
            raise CPIError(f"cannot read memory size {text!r} (e.g. 2G, 512M, 1500000000)")
        value = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if value <= 0:
        raise CPIError(f"memory size must be positive, got {text!r}")
    return value


def current_rss() -> int:
    """Resident set size of this process now, in bytes."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - non-Linux
        return peak_rss()


def peak_rss() -> int:
    """Peak resident set size of this process so far, in bytes: ``VmHWM`` of
    ``/proc/self/status`` (the high-water mark of this address space; unlike ``ru_maxrss`` it
    does not inherit the RSS of the parent that forked an ``exec``-ed process), else
    ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):  # pragma: no cover - non-Linux
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes, or None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):  # pragma: no cover
        pass
    return None


def default_budget() -> int:
    """The budget when none is given: 75 % of the memory available now (2 GiB if unknown)."""
    avail = available_memory()
    return int(0.75 * avail) if avail else FALLBACK_BUDGET


class RssSampler:
    """Samples the resident set every ``interval`` seconds in a thread; ``peak`` in bytes."""

    def __init__(self, interval: float = 0.02) -> None:
        self.interval = interval
        self.peak = current_rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, current_rss())
            time.sleep(self.interval)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, current_rss())
