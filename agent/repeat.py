"""One way to send an operator command (START, ABORT) over a lossy bus: publish it again and
again (each copy a new record with a new sequence number; the agents take repeats of the same
command as one) until what should follow from it is seen, within a bound.

`cpf fleet` repeats START until every vehicle is seen past READY on its STATUS, and ABORT until
every agent still running is seen holding or landing; `cpf mission start|abort` repeats until
an agent of the mission is seen alive.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

REPEAT_EVERY_S = 0.1


async def repeat_until(
    send: Callable[[], None],
    seen: Callable[[], bool],
    *,
    max_s: float,
    min_s: float = 0.0,
    every_s: float = REPEAT_EVERY_S,
    stop: asyncio.Event | None = None,
) -> bool:
    """Call `send()` now and every `every_s` seconds, for at least `min_s` and until `seen()`
    holds, at most `max_s` seconds (or until `stop` is set). Returns whether `seen()` held."""
    t0 = time.monotonic()
    while True:
        send()
        elapsed_s = time.monotonic() - t0
        done = seen()
        if (done and elapsed_s >= min_s) or elapsed_s >= max_s or (stop and stop.is_set()):
            return done
        await asyncio.sleep(every_s)
