"""Small test helpers."""

from __future__ import annotations

import socket
import time

import numpy as np


def rel_err(a: np.ndarray, ref: np.ndarray) -> float:
    """``||a - ref|| / ||ref||`` in float64; ``||a||`` when ``ref`` is all zeros (a random
    aperture can cut every sample of a plane: both engines must then give exactly 0, and 0/0
    must not read as a failure)."""
    ref = np.asarray(ref, dtype=np.float64)
    diff = float(np.linalg.norm(np.asarray(a, dtype=np.float64) - ref))
    scale = float(np.linalg.norm(ref))
    return diff / scale if scale > 0 else diff


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout: float = 60.0, interval: float = 0.05, what: str = "condition"):
    """Poll ``pred()`` until it returns something truthy (returned); fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def write_camera_stack(path, rng) -> None:
    """400 frames of 512 x 512 uint16 (200 MiB) written through a memory map, 100 at a time,
    so that the test process itself never holds the stack."""
    mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(400, 512, 512))
    for k in range(0, 400, 100):
        mm[k : k + 100] = rng.integers(900, 1100, size=(100, 512, 512), dtype=np.uint16)
    mm.flush()
    del mm
