"""The service's one clock: deadlines, queue waits and idle timeouts read it and wait on it.

``Clock`` is ``time.monotonic`` with a timer; tests inject a clock they move by hand
(``tests/service/servicekit.ManualClock``), so a 504 or an idle close happens when the test
says so, not after a real time window.

    clock = Clock()
    deadline = clock() + 30.0
    await clock.sleep_until(deadline)
"""

from __future__ import annotations

import asyncio
import time


class Clock:
    """Monotonic seconds (``clock()``) and ``await clock.sleep_until(t)``."""

    def __call__(self) -> float:
        return time.monotonic()

    async def sleep_until(self, when: float) -> None:
        """Return once ``clock() >= when`` (at once if it already is)."""
        delay = when - self()
        if delay > 0:
            await asyncio.sleep(delay)


async def first_of(work: asyncio.Future[object], clock: Clock, deadline: float) -> bool:
    """Wait for ``work`` or ``deadline`` on ``clock``; True if ``work`` finished first. The
    caller owns ``work`` (it is neither cancelled nor awaited for its result here)."""
    if work.done():
        return True
    timer = asyncio.ensure_future(clock.sleep_until(deadline))
    try:
        await asyncio.wait({work, timer}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        timer.cancel()
    return work.done()
