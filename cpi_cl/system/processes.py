"""Child processes that do not outlive their parent."""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Callable

#: Linux prctl option: the signal a process receives when the thread that started it dies
_PR_SET_PDEATHSIG = 1


def stop_with_parent() -> None:
    """In a child, before exec: SIGTERM when the parent's starting thread dies, however it dies
    (Linux ``PR_SET_PDEATHSIG``; a kill -9 of the parent included), so that no child runs on
    orphaned. Best effort: nothing happens where prctl is not available."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def child_preexec() -> Callable[[], None] | None:
    """The ``preexec_fn`` of a child that must stop with its parent (None off Linux). Start it
    from a thread that lives as long as the child should: the signal follows that thread."""
    return stop_with_parent if sys.platform.startswith("linux") else None
