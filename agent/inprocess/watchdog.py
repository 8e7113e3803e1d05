"""The agent's watchdog on the event loop's clock, for the in-process world.

The real watchdog (`agent.runtime.threads.Watchdog`) is a thread on real time: it catches an
event loop that stalls. On virtual time a callback that blocks does not advance the clock, so
this one sees a control loop that stops ticking (awaiting something for longer than
`timeout_s`), and the loop's blocking measurement (`agent.inprocess.loop.assert_not_blocked`)
sees a callback that blocks (computing or waiting). Same interface and rule: `on_stall` once
when `kick()` has not come for `timeout_s`. Passed to the agent as
`Agent(..., watchdog_factory=VirtualWatchdog)`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable


class VirtualWatchdog:
    """`Watchdog` on the event loop's clock (module docstring)."""

    def __init__(self, timeout_s: float, on_stall: Callable[[float], None]) -> None:
        self.timeout_s = timeout_s
        self._on_stall = on_stall
        self.fired_after_s: float | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last = 0.0
        self._timer: asyncio.TimerHandle | None = None

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._last = self._loop.time()
        self._arm()

    def _arm(self) -> None:
        assert self._loop is not None
        self._timer = self._loop.call_at(self._last + self.timeout_s + 1e-6, self._check)

    def _check(self) -> None:
        assert self._loop is not None
        silent = self._loop.time() - self._last
        if silent > self.timeout_s:
            self.fired_after_s = silent
            self._timer = None
            self._on_stall(silent)
            return
        self._arm()

    def kick(self) -> None:
        if self._loop is not None:
            self._last = self._loop.time()

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def join(self, timeout_s: float) -> None:
        pass
