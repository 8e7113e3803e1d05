"""What the agent runtime still takes from real time, moved onto the virtual clock here.

Two places of `agent.runtime` read real time directly (issue 9 moves both onto the injected
clock; until then this module adapts them, only while an in-process world runs):

- the watchdog (`agent.runtime.vehicle.Watchdog`, a thread on `time.monotonic`) is replaced
  by `VirtualWatchdog`: the same interface and rule (`on_stall` once when `kick()` has not
  come for `timeout_s`), measured on the loop's clock by a timer. In virtual time a callback
  that blocks does not advance the clock, so this watchdog sees a control loop that stops
  ticking (awaiting something for longer than `timeout_s`), and the loop's blocking
  measurement (`agent.inprocess.loop.assert_not_blocked`) sees real-time blocking;
- the event log's `wall_s` (`agent.runtime.events`, `time.time()`) is read from the virtual
  clock, so event logs are the same from run to run.

`virtual_runtime(clock)` patches both and restores them on exit. If `Agent` accepts a
`watchdog_factory` (issue 9's split), `watchdog_factory()` gives what to pass instead.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import types
from collections.abc import Callable, Iterator

from agent.runtime.clock import Clock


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


def agent_takes_watchdog_factory() -> bool:
    from agent.runtime.agent import Agent

    return "watchdog_factory" in inspect.signature(Agent).parameters


@contextlib.contextmanager
def virtual_runtime(clock: Clock) -> Iterator[None]:
    """Patch the runtime's two real-time readers onto `clock` (module docstring)."""
    import agent.runtime.agent as agent_module
    import agent.runtime.events as events_module

    saved_watchdog = getattr(agent_module, "Watchdog", None)
    saved_time = getattr(events_module, "time", None)  # gone once events.py takes a clock
    if saved_time is not None:
        events_module.time = types.SimpleNamespace(time=clock.wall_s)  # type: ignore[assignment]
    if saved_watchdog is not None and not agent_takes_watchdog_factory():
        agent_module.Watchdog = VirtualWatchdog  # type: ignore[misc,assignment]
    try:
        yield
    finally:
        if saved_time is not None:
            events_module.time = saved_time
        if saved_watchdog is not None:
            agent_module.Watchdog = saved_watchdog  # type: ignore[misc]
