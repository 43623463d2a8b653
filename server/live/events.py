"""Changes of a live acquisition that the event stream waits on, without polling.

Pushes, previews and expiry change an acquisition in threads (the request's worker thread,
the preview thread, the expiry thread); each :meth:`Changes.bump` wakes the event streams that
wait on it, in their own event loop. A stream that waits longer than its keep-alive interval
wakes anyway, to send a comment that keeps the connection open.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading


class Changes:
    """A version number, bumped on every change, that coroutines can await from any loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._version = 0
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()

    @property
    def version(self) -> int:
        return self._version

    @property
    def waiting(self) -> int:
        """How many coroutines wait now."""
        with self._lock:
            return len(self._waiters)

    def bump(self) -> None:
        """One more change: wake every waiter (safe from any thread)."""
        with self._lock:
            self._version += 1
            waiters = list(self._waiters)
        for loop, event in waiters:
            with contextlib.suppress(RuntimeError):  # its loop closed meanwhile
                loop.call_soon_threadsafe(event.set)

    async def wait(self, seen: int, timeout: float) -> int:
        """Return the version once it differs from ``seen``, or after ``timeout`` seconds."""
        event = asyncio.Event()
        key = (asyncio.get_running_loop(), event)
        with self._lock:
            if self._version != seen:
                return self._version
            self._waiters.add(key)
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(event.wait(), timeout)
        finally:
            with self._lock:
                self._waiters.discard(key)
        return self._version
