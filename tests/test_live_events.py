"""The changes a live event stream awaits (:class:`cpi_cl.server.live.events.Changes`): a bump
from another thread wakes a waiting coroutine, a wait without a change ends at its timeout with
the version unchanged, and no waiter is left registered either way."""

from __future__ import annotations

import asyncio
import threading

from cpi_cl.server.live.events import Changes


def test_a_bump_from_a_thread_wakes_the_waiter():
    changes = Changes()

    async def main() -> int:
        seen = changes.version
        waiting = asyncio.create_task(changes.wait(seen, timeout=120.0))
        while changes.waiting == 0:  # registered: the bump below cannot be missed
            await asyncio.sleep(0)
        threading.Thread(target=changes.bump).start()
        return await waiting

    assert asyncio.run(main()) == 1
    assert changes.waiting == 0


def test_a_wait_without_change_ends_at_its_timeout():
    changes = Changes()
    assert asyncio.run(changes.wait(changes.version, timeout=0.01)) == 0
    assert changes.waiting == 0


def test_a_change_before_the_wait_returns_at_once():
    changes = Changes()
    changes.bump()
    changes.bump()
    assert asyncio.run(changes.wait(0, timeout=120.0)) == 2
    assert changes.waiting == 0
