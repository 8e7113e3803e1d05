"""The agent's hands on the vehicle: commands, the offboard loop, the watchdog, landing.

- Every vehicle command is remembered as commanded before it is sent and as acknowledged
  after (`commanded.CommandedState`), and awaited while the agent's checks keep running
  (`guard`): a signal, an ABORT or a lost link ends the wait.
- `wait` polls telemetry until a predicate holds, with every check, bounded.
- `start_offboard` streams a hold-here setpoint, switches to OFFBOARD and starts the watchdog
  (`watchdog_factory`, default the real-time thread of `threads.Watchdog`), which commands
  HOLD from its own thread if the loop stops kicking it.
- `offboard_loop(guide, ticker)` is the one offboard loop: on each of the ticker's deadlines it
  kicks the watchdog, takes what the bus deferred to the tick (`bus.defer`,
  `agent.runtime.bus`), reads the telemetry snapshot once and converts its position into the
  mission frame once (`frame`, fixed at HEALTH), runs the checks, asks `guide` for the
  setpoint, sends it, checks e_PF; until the guidance says it is done. `go` flies a straight
  leg with it (`guidance.go_to`).
- `stop_offboard` stops the watchdog, then the stream, and holds; `land_and_wait` lands and
  waits (bounded) until telemetry newer than the LAND says landed and disarmed; `abort` is the
  ABORT sequence: nothing if never armed, else hold, then (unless the link is lost: the
  autopilot's failsafe takes over) land; `fatal` runs it after an unexpected error,
  shielded and bounded.

Every sleep goes through the injected clock.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from traceback import format_exception
from typing import Any, Protocol

import numpy as np

from agent.runtime import guidance, safety
from agent.runtime.clock import Clock, Ticker
from agent.runtime.commanded import (
    Belief,
    CommandedState,
    TelemetryFlags,
    armed,
    on_ground,
    takeoff_done,
)
from agent.runtime.guidance import Guided
from agent.runtime.link import VehicleDenied, VehicleLink, VehicleState, position_rate_hz
from agent.runtime.preflight import AUTOPILOT_LIMITS, failsafe_check, read_autopilot_limits
from agent.runtime.safety import Abort
from agent.runtime.threads import Watchdog, WatchdogFactory, WatchdogLike
from protocol.errors import CpfError
from protocol.frames import VehicleFrame
from protocol.lifecycle import AbortKind, Event

LAND_FAILED = "land failed"  # the outcome of an abort whose landing was not confirmed
COMMAND_TIMEOUTS_S = 2 * 10.0  # the MAVSDK adapter's command timeouts (stop offboard, land)
POLL_S = 0.1  # while waiting on telemetry (health, takeoff, touchdown) or a vehicle command
WATCHDOG_JOIN_S = 2.0  # a hold the watchdog is sending finishes within this


class Check(Protocol):
    """The agent's check: raises `Abort` if the nominal flight must end now (`pos_enu_m`: the
    snapshot's position in the mission frame, for the position limits; None: not judged)."""

    def __call__(
        self, now: float, st: VehicleState, *, link: bool = True,
        pos_enu_m: np.ndarray | None = None,
    ) -> None: ...  # fmt: skip


# A phase's guidance: (now, the telemetry snapshot, its position in the mission frame or None
# before the frame is fixed) → this tick's `Guided`.
Guide = Callable[[float, VehicleState, np.ndarray | None], Guided]


def height_above_home(st: VehicleState) -> float:
    if st.pos_ned_m is None:
        return -math.inf
    return float(st.home_local_ned_m[2] - st.pos_ned_m[2])


class Pilot:
    def __init__(
        self,
        vehicle: VehicleLink,
        clock: Clock,
        events: Any,  # agent.runtime.events.EventLog
        limits: Any,  # agent.runtime.config.SafetyLimits
        tuning: Any,  # agent.runtime.config.FlightTuning
        period_s: float,
        check: Check,
        watchdog_factory: WatchdogFactory | None = None,
        bus: Any = None,  # agent.runtime.bus.Bus: its samples wait for the loop's ticks
    ) -> None:
        self.vehicle, self.clock, self.events, self.bus = vehicle, clock, events, bus
        self.limits, self.tuning, self.period_s, self.check = limits, tuning, period_s, check
        self.watchdog_factory: WatchdogFactory = watchdog_factory or Watchdog
        self.watchdog: WatchdogLike | None = None
        self.commanded = CommandedState()  # what the agent asked the vehicle, and when
        self.offboard = False  # OFFBOARD commanded and the stream not yet stopped
        self.force_exit = False  # a second signal: stop waiting for touchdown
        self._takeoff_report_s = -math.inf
        self._autopilot_limits: dict[str, float] | None = None
        self.frame: VehicleFrame | None = None  # the vehicle's frame, once fixed (HEALTH)

    # --- commands and waits ------------------------------------------------------------------

    async def connect(self, control_rate_hz: float) -> float:
        """Connect the vehicle within the health timeout, asking for its position at
        half the control rate within the link's bounds (`link.position_rate_hz`); that rate."""
        hz = position_rate_hz(control_rate_hz)
        await self.guard(self.vehicle.connect(self.limits.health_timeout_s, hz), link=False)
        return hz

    async def guard(self, coro: Awaitable[Any], *, link: bool = True) -> Any:
        """Await a vehicle command while still honouring signals, ABORT and the link."""
        task = asyncio.ensure_future(coro)
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=POLL_S)
                if done:
                    return task.result()
                st = self.vehicle.state
                self.check(self.clock.monotonic_s(), st, link=link and st.pos_samples > 0)
        finally:
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

    async def command(self, name: str, coro: Awaitable[Any]) -> None:
        """A vehicle command, guarded, remembered as sent before and acknowledged after."""
        self.commanded = self.commanded.sent(name, self.clock.monotonic_s())
        try:
            await self.guard(coro)
        except VehicleDenied:
            self.commanded = self.commanded.denied(name)
            raise
        self.commanded = self.commanded.acked(name, self.clock.monotonic_s())

    async def wait(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Poll telemetry (with every check) until `predicate` holds."""
        deadline = self.clock.monotonic_s() + timeout_s
        while not predicate():
            now = self.clock.monotonic_s()
            st = self.vehicle.state
            self.check(now, st, link=st.pos_samples > 0)
            if now > deadline:
                raise Abort(AbortKind.VEHICLE, f"{what} within {timeout_s:g} s")
            await self.clock.sleep(POLL_S)

    def takeoff_done(self, altitude_m: float) -> bool:
        """`commanded.takeoff_done`, with the height above home logged about once a second."""
        st = self.vehicle.state
        height = height_above_home(st)
        done = takeoff_done(self.commanded, TelemetryFlags.of(st), height, altitude_m)
        now = self.clock.monotonic_s()
        if done.holds or now >= self._takeoff_report_s:
            self._takeoff_report_s = now + 1.0
            self.events.write(
                "takeoff_complete" if done.holds else "takeoff_climbing",
                height_above_home_m=height, altitude_m=altitude_m,
                mode=st.flight_mode, landed=st.landed, why=done.why,
            )  # fmt: skip
        return done.holds

    async def secure_failsafe(self, vehicle_id: int) -> None:
        """Pre-flight: the autopilot's offboard-loss action set or verified so that the vehicle
        lands by itself if this agent dies (`preflight.failsafe_check`, as the agent file's
        `safety.offboard_loss` says); one `autopilot_failsafe` event; Abort if it cannot be."""
        check = failsafe_check(self.vehicle, vehicle_id, self.limits.offboard_loss)
        fields, why = await self.guard(check)
        self.events.write("autopilot_failsafe", **fields, refused=why)
        if why is not None:
            raise Abort(AbortKind.PREFLIGHT, why)

    # --- offboard --------------------------------------------------------------------------

    async def start_offboard(self) -> None:
        pos = np.array(self.vehicle.state.pos_ned_m)
        await self.vehicle.start_offboard(pos, self.tuning.yaw_deg)
        self.offboard = True
        self.watchdog = self.watchdog_factory(self.limits.watchdog_s, self._on_stall)
        self.watchdog.start()

    def _on_stall(self, silent_s: float) -> None:  # the watchdog's thread
        held = self.vehicle.hold_now()
        self.events.write("watchdog", stalled_s=silent_s, hold_acknowledged=held)

    async def offboard_loop(self, guide: Guide, ticker: Ticker) -> Guided:
        """The one offboard loop (module docstring), on `ticker`'s deadlines (`Ticker.run`);
        returns the guidance that ended it."""

        bus = self.bus

        def tick(now: float) -> Guided | None:
            if self.watchdog is not None:
                self.watchdog.kick()
            if bus is not None:
                bus.deliver()
            st = self.vehicle.state
            pos_enu = None
            if self.frame is not None and st.pos_ned_m is not None:
                pos_enu = self.frame.mission_pos_from_ned(st.pos_ned_m)
            self.check(now, st, pos_enu_m=pos_enu)
            out = guide(now, st, pos_enu)
            if out.setpoint is not None:
                self.vehicle.send_setpoint(*out.setpoint, self.tuning.yaw_deg)
            if (abort := safety.check_e_pf(out.e_pf_m, self.limits)) is not None:
                raise abort
            return out if out.done else None

        if bus is None:
            return await ticker.run(tick)
        bus.defer(True)  # one wake-up a tick, not one more a sample
        try:
            return await ticker.run(tick)
        finally:
            bus.defer(False)

    def remember_limits(self, read: dict[str, float]) -> None:
        """The autopilot limits pre-flight read (`preflight.autopilot_check`'s fields), logged
        as `autopilot_limits` and kept, so the legs need no second read (a MAVSDK parameter
        read takes up to ~0.4 s each)."""
        self.events.write("autopilot_limits", **read)
        self._autopilot_limits = {n: float(read[n]) for n, _, _ in AUTOPILOT_LIMITS if n in read}

    async def autopilot_limits(self) -> dict[str, float]:
        """The autopilot's MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP and MPC_Z_VEL_MAX_DN, as
        pre-flight read them (`remember_limits`), else read from the vehicle once and kept;
        what could not be read is missing (pre-flight refuses to arm on an unreadable one)."""
        if self._autopilot_limits is None:
            limits, why = await self.guard(read_autopilot_limits(self.vehicle, 0))
            if why is not None:
                self.events.write("autopilot_limits_unread", why=why)
            self._autopilot_limits = limits
        return self._autopilot_limits

    async def go(self, leg: guidance.Leg, tol_m: float, timeout_s: float, what: str) -> None:
        """Fly `leg` until `guidance.leg_done`, no faster on any axis than the autopilot's
        velocity limits and with the trapezoidal profile at `FlightTuning.leg_accel_m_s2`
        (`guidance.within_autopilot`); Abort `timeout_s` later than the leg takes."""
        leg = guidance.within_autopilot(leg, await self.autopilot_limits(),
                                        self.tuning.leg_accel_m_s2)  # fmt: skip
        self.events.write(
            "leg", what=what, distance_m=leg.distance_m, speed_m_s=leg.speed_m_s,
            peak_speed_m_s=leg.peak_speed_m_s, accel_m_s2=leg.accel_m_s2,
            duration_s=leg.duration_s, down_m_s=float(leg.unit[2] * leg.peak_speed_m_s),
        )  # fmt: skip
        ticker = Ticker(self.clock, self.period_s, self.clock.monotonic_s())
        t0 = ticker.origin

        def guide(now: float, st: VehicleState, _pos_enu: np.ndarray | None) -> Guided:
            setpoint, _ = guidance.go_to(leg, now - t0)
            assert st.pos_ned_m is not None and st.vel_ned_m_s is not None
            if guidance.leg_done(leg, now - t0, st.pos_ned_m, st.vel_ned_m_s, tol_m):
                return Guided(setpoint, done=True)
            if now - t0 > timeout_s + leg.duration_s:
                here = float(np.linalg.norm(np.asarray(st.pos_ned_m) - leg.target_ned_m))
                why = f"{what}: still {here:.1f} m away after {now - t0:.0f} s"
                raise Abort(AbortKind.VEHICLE, why)
            return Guided(setpoint)

        await self.offboard_loop(guide, ticker)

    async def stop_watchdog(self) -> None:
        """Stop the watchdog without blocking the loop; a hold it is sending finishes first,
        so it cannot arrive after the LAND that follows."""
        watchdog, self.watchdog = self.watchdog, None
        if watchdog is not None:
            watchdog.stop()
            await asyncio.to_thread(watchdog.join, WATCHDOG_JOIN_S)

    async def stop_offboard(self) -> None:
        """End the offboard stream (MAVSDK would resend the last setpoint at 20 Hz) and hold."""
        await self.stop_watchdog()
        if self.offboard:
            self.offboard = False
            await self.vehicle.stop_offboard()

    async def hold(self) -> None:
        """Stream stopped, then HOLD; or HOLD alone if not in offboard."""
        if self.offboard:
            await self.stop_offboard()
        else:
            await self.vehicle.hold()

    # --- landing ---------------------------------------------------------------------------

    async def land_and_wait(self) -> tuple[bool, str]:
        """LAND, then wait (bounded) until telemetry newer than the LAND says landed and
        disarmed (`commanded.on_ground`): (on the ground, the outcome)."""
        await self.stop_offboard()
        self.events.write("land_command", height_above_home_m=height_above_home(self.vehicle.state))
        self.commanded = self.commanded.sent("land", self.clock.monotonic_s())
        await self.vehicle.land()
        self.commanded = self.commanded.acked("land", self.clock.monotonic_s())
        timeout_s = self.limits.land_timeout_s
        deadline = self.clock.monotonic_s() + timeout_s
        while True:
            st = self.vehicle.state
            down: Belief = on_ground(self.commanded, TelemetryFlags.of(st))
            if down.holds:
                return True, down.why
            if self.force_exit:
                self.events.write("land_not_awaited", why="second signal")
                return False, f"not awaiting touchdown (second signal): {down.why}"
            now = self.clock.monotonic_s()
            if now > deadline:
                why = f"not landed and disarmed within land_timeout_s = {timeout_s:g} s"
                raise Abort(AbortKind.VEHICLE, f"{why}: {down.why}")
            if st.age_s(now) > self.limits.link_loss_timeout_s:
                raise Abort(AbortKind.LINK, "vehicle link lost while landing")
            await self.clock.sleep(POLL_S)

    async def abort(
        self, exc: Abort, step: Callable[..., Awaitable[None]]
    ) -> tuple[bool, str]:
        """After the ABORT transition: hold, then land, each bounded; never raises. A lost
        link: hold, then land if telemetry is heard again within link_loss_timeout_s
        (`_link_back`), or else the vehicle is left to its failsafe.
        `step(event, **fields)` makes the lifecycle's next transitions. Returns (on the
        ground, the outcome); a landing not confirmed is `LAND_FAILED: why`."""
        await self.stop_watchdog()
        # Armed (commanded or reported) counts as flying, whatever the landed state says: only
        # a vehicle never armed, or seen disarmed by a heartbeat newer than our commands, is
        # left alone (`commanded.armed`).
        belief = armed(self.commanded, TelemetryFlags.of(self.vehicle.state))
        if not belief.holds and not self.offboard:
            await step(Event.SETTLED, why=belief.why)
            return True, belief.why
        if exc.kind is AbortKind.LINK:
            why = "the autopilot's own offboard-loss failsafe takes over"
            heard = getattr(self.vehicle, "systems_heard", lambda: None)()  # (MAVSDK's count)
            self.events.write("link_lost", silent_s=exc.details.get("silent_s"), why=why,
                              mavlink_systems=heard)  # fmt: skip
        try:
            async with asyncio.timeout(self.limits.link_loss_timeout_s + 1.0):
                await self.hold()
        except (CpfError, OSError, TimeoutError) as err:
            self.events.write("hold_failed", why=str(err) or "not acknowledged")
        if exc.kind is AbortKind.LINK and not await self._link_back():
            outcome = "link lost; vehicle left to its failsafe"
            await step(Event.SETTLED, why=outcome)
            return False, outcome
        await self.clock.sleep(self.tuning.abort_hold_s)
        await step(Event.HELD)
        try:
            down, outcome = await self.land_and_wait()
        except (Abort, CpfError, OSError) as err:
            self.events.write("land_failed", why=str(err))
            return False, f"{LAND_FAILED}: {err}"
        await step(Event.LANDED, why=outcome)
        return down, outcome

    async def _link_back(self) -> bool:
        """After a lost link's hold: whether telemetry came back within link_loss_timeout_s
        more (a stall, not a dead link). Then the abort lands the vehicle as any other: a
        vehicle held out of offboard has no offboard-loss failsafe to land it, and PX4 holds
        it in the air until its battery runs low."""
        limit_s = self.limits.link_loss_timeout_s
        deadline = self.clock.monotonic_s() + limit_s
        while (age_s := self.vehicle.state.age_s(self.clock.monotonic_s())) > limit_s:
            if self.clock.monotonic_s() > deadline:
                return False
            await self.clock.sleep(POLL_S)
        self.events.write("link_back", telemetry_age_s=round(age_s, 3),
                          why="telemetry heard again: holding, then landing")  # fmt: skip
        return True

    async def fatal(self, exc: Exception, abort: Callable[[Abort], Awaitable[None]]) -> None:
        """An unexpected error: log its traceback, then `abort` (hold and land), shielded
        from cancellation and bounded in time; never raises."""
        why = f"{type(exc).__name__}: {exc}"
        self._write_quietly("fatal_error", why=why, traceback="".join(format_exception(exc)))
        bound_s = (self.limits.link_loss_timeout_s + 1.0 + self.tuning.abort_hold_s
                   + self.limits.land_timeout_s + COMMAND_TIMEOUTS_S)  # fmt: skip
        task = asyncio.ensure_future(abort(Abort(AbortKind.FATAL, why)))
        try:
            await asyncio.wait_for(asyncio.shield(task), bound_s)
        except TimeoutError:
            task.cancel()
            self._write_quietly("abort_timeout", why=f"hold and land not done in {bound_s:g} s")
        except asyncio.CancelledError:
            await asyncio.wait({task}, timeout=bound_s)
            raise
        except Exception as err:  # the last line of defence
            self._write_quietly("abort_failed", why=f"{type(err).__name__}: {err}")

    def _write_quietly(self, event: str, **fields: object) -> None:
        try:
            self.events.write(event, **fields)
        except Exception:  # the event log itself may be what failed
            pass
