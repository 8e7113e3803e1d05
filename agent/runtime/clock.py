"""Time for the agent runtime: one injectable clock, and the mission clock derived from it.

The mission clock is wall-clock seconds since the START epoch (GNSS/NTP-synchronised in the
field, one machine in simulation), so every vehicle agrees on t = 0 however late START reached
it. Periodic loops run on the monotonic clock, on absolute deadlines: the wall-clock epoch is
mapped once onto the monotonic clock, so a wall-clock step (NTP slew) cannot stretch a tick.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, TypeVar

T = TypeVar("T")


class Clock(Protocol):
    def wall_s(self) -> float: ...  # Unix seconds

    def monotonic_s(self) -> float: ...  # safe to call from any thread

    async def sleep(self, seconds: float) -> None: ...

    async def sleep_until(self, monotonic_s: float) -> None: ...


class WallClock:
    """The real clock."""

    def wall_s(self) -> float:
        return time.time()

    def monotonic_s(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    async def sleep_until(self, monotonic_s: float) -> None:
        """One timer at the deadline (mapped onto the loop's clock) and one future: what
        `asyncio.sleep` does, without its relative delay's extra calls, on every tick."""
        loop = asyncio.get_running_loop()
        delay = monotonic_s - time.monotonic()
        if delay <= 0.0:
            await asyncio.sleep(0)
            return
        woken = loop.create_future()
        timer = loop.call_at(loop.time() + delay, _wake, woken)
        try:
            await woken
        finally:
            timer.cancel()


def _wake(future: asyncio.Future) -> None:
    if not future.done():  # cancelled meanwhile: the sleeper is already gone
        future.set_result(None)


@dataclass(frozen=True)
class MissionClock:
    """t = wall − epoch, read through the monotonic clock."""

    epoch_wall_s: float
    epoch_monotonic_s: float

    @classmethod
    def from_epoch(cls, clock: Clock, epoch_wall_s: float) -> MissionClock:
        offset = clock.wall_s() - clock.monotonic_s()
        return cls(epoch_wall_s, epoch_wall_s - offset)

    def t_s(self, monotonic_s: float) -> float:
        return monotonic_s - self.epoch_monotonic_s

    def monotonic_at(self, t_s: float) -> float:
        return self.epoch_monotonic_s + t_s


def slot(ids: Sequence[int], vehicle_id: int) -> float:
    """The vehicle's place in [0, 1): its rank among the mission's vehicles over their count.

    Periodic work every vehicle does on one shared grid (the coordination ticks from the
    epoch, STATUS on the wall clock) is offset by slot × period, so the vehicles of a fleet
    take turns instead of all waking at one instant. Measured with 40 agents on two cores at
    20 Hz: ticks on one instant started a median 6.6 ms and at worst 25 ms late, each agent
    waiting behind the others; offset, a median 1.0 ms. Vehicles on their own computers lose
    nothing by it: the law is evaluated at the time each tick starts."""
    ranked = sorted(ids)
    return ranked.index(vehicle_id) / len(ranked)


def next_on_grid(step_s: float, phase_s: float, after_s: float) -> float:
    """The first instant `phase_s + k·step_s` (any integer k) strictly after `after_s`."""
    return phase_s + (math.floor((after_s - phase_s) / step_s) + 1) * step_s


class Ticker:
    """Absolute deadlines `origin + k·period`; after an overrun it skips to the next deadline
    still ahead and counts the ticks that were late or skipped."""

    def __init__(self, clock: Clock, period_s: float, origin_monotonic_s: float) -> None:
        self.clock = clock
        self.period_s = period_s
        self.origin = origin_monotonic_s
        self.k = 0
        self.ticks = 0
        self.late_ticks = 0
        self._late_after_s = 0.5 * period_s

    def first_index_at_or_after(self, monotonic_s: float) -> int:
        return max(0, math.ceil((monotonic_s - self.origin) / self.period_s - 1e-9))

    async def wait(self) -> float:
        """Sleep until the next deadline; returns the monotonic time the tick starts."""
        deadline = self.origin + self.k * self.period_s
        await self.clock.sleep_until(deadline)
        return self._started(deadline)

    def _started(self, deadline: float) -> float:
        """Count the tick due at `deadline` as started now (late ones skipped and counted)."""
        now = self.clock.monotonic_s()
        behind = now - deadline
        if behind > self._late_after_s:
            self.late_ticks += 1
            skipped = int(behind / self.period_s)
            self.late_ticks += skipped
            self.k += skipped
        self.k += 1
        self.ticks += 1
        return now

    async def run(self, body: Callable[[float], T | None]) -> T:
        """`body(now)` at every deadline (as `wait` starts them) until it returns something
        other than None, which is returned; what it raises is raised here.

        On the real clock each tick is a timer callback of the loop: a coroutine woken by a
        timer costs a second turn of the loop and a task step (an empty 50 Hz `wait` loop
        measured 1.05-1.19 % of a core on the project's VM, these callbacks 0.67-0.98 %).
        On another clock (virtual time) it is the `wait` loop, so a tick keeps its place
        among the callbacks of its virtual instant."""
        if not isinstance(self.clock, WallClock):
            while (out := body(await self.wait())) is None:
                pass
            return out
        loop = asyncio.get_running_loop()
        done: asyncio.Future[T] = loop.create_future()
        timer: asyncio.TimerHandle | None = None

        def tick(deadline: float) -> None:
            nonlocal timer
            if done.done():
                return
            try:
                out = body(self._started(deadline))
            except Exception as exc:  # handed to the awaiting coroutine
                done.set_exception(exc)
                return
            if out is not None:
                done.set_result(out)
            else:
                timer = _call_at_monotonic(loop, self.origin + self.k * self.period_s, tick)

        timer = _call_at_monotonic(loop, self.origin + self.k * self.period_s, tick)
        try:
            return await done
        finally:
            timer.cancel()


def _call_at_monotonic(
    loop: asyncio.AbstractEventLoop, deadline: float, fn: Callable[[float], None]
) -> asyncio.TimerHandle:
    """`fn(deadline)` at the monotonic time `deadline`, mapped onto the loop's clock."""
    return loop.call_at(loop.time() + (deadline - time.monotonic()), fn, deadline)
