"""Child processes that do not outlive their parent."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Callable

#: Linux prctl option: the signal a process receives when the thread that started it dies
_PR_SET_PDEATHSIG = 1


def stop_with_parent(parent: int | None = None) -> bool:
    """In a child: SIGTERM when the parent's starting thread dies, however it dies (Linux
    ``PR_SET_PDEATHSIG``; a kill -9 of the parent included), so that no child runs on
    orphaned. ``parent``: the pid the child was started by; False when it is already gone
    (it died before this call, while the child was starting: no signal will come, so the
    caller must stop). Best effort where prctl is not available (then True)."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    return parent is None or os.getppid() == parent


def child_preexec() -> Callable[[], None] | None:
    """The ``preexec_fn`` of a child that must stop with its parent (None off Linux). Start it
    from a thread that lives as long as the child should: the signal follows that thread."""
    if not sys.platform.startswith("linux"):
        return None
    parent = os.getpid()

    def preexec() -> None:
        if not stop_with_parent(parent):
            os._exit(0)  # the parent died between fork and here

    return preexec
