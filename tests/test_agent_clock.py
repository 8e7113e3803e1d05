"""The runtime's clock: mission time from the START epoch, absolute deadlines, late ticks."""

from __future__ import annotations

import asyncio

import pytest

from agent.runtime.clock import MissionClock, Ticker, WallClock, next_on_grid, slot


class FakeClock:
    """Injectable clock: sleeping jumps to the deadline plus whatever `lag_s` says."""

    def __init__(self, wall_s: float = 1000.0, monotonic_s: float = 50.0) -> None:
        self.offset = wall_s - monotonic_s
        self.now = monotonic_s
        self.lag_s: list[float] = []

    def wall_s(self) -> float:
        return self.now + self.offset

    def monotonic_s(self) -> float:
        return self.now

    async def sleep_until(self, monotonic_s: float) -> None:
        self.now = max(self.now, monotonic_s) + (self.lag_s.pop(0) if self.lag_s else 0.0)


def test_mission_time_is_wall_time_since_the_epoch_read_on_the_monotonic_clock():
    clock = FakeClock()
    mission = MissionClock.from_epoch(clock, epoch_wall_s=1003.0)
    assert mission.t_s(clock.monotonic_s()) == pytest.approx(-3.0)
    assert mission.monotonic_at(0.0) == pytest.approx(53.0)
    clock.offset += 0.5  # the wall clock is stepped (NTP): ticks keep their spacing
    assert mission.t_s(53.0) == pytest.approx(0.0)


async def test_ticks_keep_absolute_deadlines_and_skip_ahead_after_an_overrun():
    clock = FakeClock()
    ticker = Ticker(clock, 0.02, clock.monotonic_s())
    starts = [await ticker.wait() for _ in range(3)]
    assert starts == pytest.approx([50.0, 50.02, 50.04])
    clock.lag_s = [0.071]  # one tick starts 3.5 periods late
    late = await ticker.wait()
    assert late == pytest.approx(50.131)
    following = await ticker.wait()
    assert following == pytest.approx(50.14)  # back on the grid, not 50.151
    assert ticker.late_ticks == 4  # the late tick and the three deadlines it swallowed
    clock.lag_s = [0.005]  # a quarter period late is on time
    await ticker.wait()
    assert ticker.late_ticks == 4
    assert ticker.ticks == 6


def test_first_tick_index_after_a_late_start():
    clock = FakeClock()
    ticker = Ticker(clock, 0.02, 50.0)
    assert ticker.first_index_at_or_after(49.0) == 0
    assert ticker.first_index_at_or_after(50.0) == 0
    assert ticker.first_index_at_or_after(50.031) == 2


async def test_ticks_on_the_real_clock_run_the_body_on_the_deadlines_until_it_returns():
    clock = WallClock()
    ticker = Ticker(clock, 0.01, clock.monotonic_s() + 0.01)
    starts: list[float] = []

    def body(now: float) -> str | None:
        starts.append(now)
        return "done" if len(starts) == 5 else None

    assert await ticker.run(body) == "done"
    assert ticker.ticks == 5
    assert all(now >= ticker.origin + k * 0.01 for k, now in enumerate(starts))  # never early
    assert all(b > a for a, b in zip(starts, starts[1:], strict=False))


async def test_a_tick_that_raises_ends_the_ticks_with_its_error_and_cancelling_stops_them():
    clock = WallClock()
    ticker = Ticker(clock, 0.005, clock.monotonic_s())

    def failing(now: float) -> None:
        if ticker.ticks == 3:
            raise RuntimeError("tick 3 failed")

    with pytest.raises(RuntimeError, match="tick 3 failed"):
        await ticker.run(failing)
    assert ticker.ticks == 3
    calls: list[float] = []
    task = asyncio.ensure_future(Ticker(clock, 0.005, clock.monotonic_s()).run(calls.append))
    await asyncio.sleep(0.03)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    seen = len(calls)
    await asyncio.sleep(0.03)
    assert seen > 0 and len(calls) == seen  # no tick after the cancel


def test_each_vehicle_has_its_own_turn_of_a_period_by_its_rank_in_the_mission():
    assert [slot([7, 2, 5, 9], vid) for vid in (2, 5, 7, 9)] == [0.0, 0.25, 0.5, 0.75]
    assert slot([4], 4) == 0.0
    with pytest.raises(ValueError):
        slot([1, 2], 3)  # not a vehicle of the mission


def test_a_grid_step_is_always_strictly_after_the_instant_asked_about():
    assert next_on_grid(1.0, 0.25, 3.0) == 3.25
    assert next_on_grid(1.0, 0.25, 3.25) == 4.25  # on a step: the next one
    assert next_on_grid(0.1, 10.025, 3.0) == pytest.approx(3.025)  # any phase, any sign
    assert next_on_grid(1.0, -7.5, -2.0) == -1.5
