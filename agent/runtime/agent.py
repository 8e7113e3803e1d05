"""The agent of one vehicle: an explicit lifecycle around the coordination core.

    CONNECT → HEALTH → ARM → TAKEOFF → STAGING → READY → COORDINATING → ARRIVED → LAND → DONE
          any phase ──(operator ABORT, safety limit, lost link, stall, any error)──→ ABORT
    ABORT: stop the offboard stream, hold, then land and wait until telemetry newer than the
    LAND says landed and disarmed (bounded by land_timeout_s; a timeout is logged and is the
    final report's outcome). Whether the vehicle may be flying comes from what the agent
    commanded (`commanded.py`: an ARM sent means armed, a TAKEOFF flying), which telemetry
    confirms or, only once newer than the command, contradicts: PX4's armed flag follows its
    1 Hz HEARTBEAT, and its HOLD does not stop a takeoff already commanded. SIGINT/SIGTERM:
    the same, cleanly (a second signal stops waiting for touchdown). An unexpected exception
    is logged with its traceback and takes the same path (exit code 1). Every transition is a
    line of the JSON-lines event log.

- Before ARM the plan is checked against the safety limits (p_d,i(t) and p_d,i(t) + offset
  over [0, t_f], the run-up start and home inside the geofence, at least min_altitude_m above
  home), and its peak speeds at the schedule's highest pace against the autopilot's
  MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN, read from the vehicle
  (`preflight.py`); the agent refuses to arm with one line saying why.
- TAKEOFF is over when the height above home reaches 0.8 × the takeoff altitude, or when
  telemetry newer than the command says the autopilot left TAKEOFF, is in the air and no longer
  climbing (PX4 ends its takeoff near 82 % of the altitude, and its home may move at arming);
  the height is logged about once a second meanwhile.
- STAGING flies (offboard, a carrot at `staging_speed_m_s`) towards p_d,i(0) + the mission's
  initial offset for this vehicle, converted into the vehicle's own local NED frame
  (`protocol.frames.VehicleFrame` from its home position and the mission origin). With a
  flying start (`run_up_accel_m_s2` > 0) it stops short of that point, back along ṗ_d(0), so
  that accelerating from there for T = |ṗ_d(0)·γ̇_d(0)| / a passes p_d,i(0) + offset at t = 0
  with the velocity the coordination law starts from (as the paper's vehicles, already flying).
- READY hovers there, declares the liveliness token, announces READY on the status key and
  waits for START (a start epoch on the command key; with `auto_start` the lowest vehicle id
  publishes it once every vehicle of the mission is READY). While waiting it says, every
  `waiting_report_s`, which vehicles are not ready and that no START has arrived, or when the
  START it has is due. A START whose epoch is more than `max_late_start_s` old is refused (γ
  would jump), one more than `MAX_START_AHEAD_S` ahead too; a later START with another epoch
  is logged as a conflict and ignored. Each key accepts only its kinds (state: EVENT and
  KEEPALIVE, status: STATUS and READY, cmd: START and ABORT); others count as malformed.
- COORDINATING (from t = −T) runs the mission's control rate on absolute deadlines from the
  epoch: telemetry → mission frame → `agent.core.coordination.VehicleCoordinator.step`
  (in-neighbour estimates propagated from each sample's own mission time) → maybe publish an
  event → the position-velocity-acceleration setpoint in local NED → one flight-log row
  (pos_*_m the measured position; loop_pos_*_m the latency-extrapolated one the loop used).
  The position setpoint carries a small integral correction of e_PF (`pf_integral_per_s`,
  clamped, off outside `pf_integral_band_m`): PX4's velocity-loop integrator leaves an
  along-track lag at speed for seconds, and ᾱ turns every metre of it into a slower γ.
- ARRIVED keeps ticking and brakes from p_d(t_f) along the path's tangent within the mission's
  envelope (`guidance.py`; the core alone would hold p_d(t_f), and the vehicle overshoot it and
  fly back) for `arrival_hold_s` or until stopped, whichever is longer; then LAND descends in
  offboard to `land_handover_m` above home and hands over to the autopilot's LAND.

Each tick checks the operator, the safety limits (geofence and min altitude on every offboard
tick, e_PF while coordinating), the vehicle link (no position sample for
`link_loss_timeout_s`) and the watchdog (a stalled loop makes the watchdog thread stop the
setpoint stream and command HOLD).
"""

from __future__ import annotations

import asyncio
import enum
import math
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agent.core.maneuvers import Segment
from agent.runtime.bus import Bus
from agent.runtime.clock import Clock, MissionClock, Ticker
from agent.runtime.commanded import CommandedState, TelemetryFlags, armed, on_ground, takeoff_done
from agent.runtime.config import AgentConfig, FlightTuning
from agent.runtime.events import EventLog
from agent.runtime.guidance import (
    arrival_brake,
    braking_tick,
    pf_integral,
    run_up_tick,
    vehicle_run_up,
)
from agent.runtime.preflight import autopilot_check, plan_refusal, planned_points
from agent.runtime.vehicle import VehicleDenied, VehicleLink, VehicleRefused, Watchdog
from protocol import keys
from protocol.errors import CpfError, LinkLost
from protocol.frames import VehicleFrame
from protocol.wire import (
    COMMAND_KINDS,
    FLAG_ARRIVED,
    FLAG_HOLDING,
    FLAG_INITIAL,
    STATE_KINDS,
    Kind,
    Message,
    Receiver,
    Sender,
    with_state,
)

STATUS_KINDS = frozenset({Kind.STATUS, Kind.READY})
LAND_FAILED = "land failed"  # the outcome of an abort whose landing was not confirmed
MAX_START_AHEAD_S = 60.0  # a START epoch further ahead is refused (a wrong clock or a typo)


class Phase(enum.IntEnum):
    CONNECT = 1
    HEALTH = 2
    ARM = 3
    TAKEOFF = 4
    STAGING = 5
    READY = 6
    COORDINATING = 7
    ARRIVED = 8
    LAND = 9
    DONE = 10
    ABORT = 11


class Abort(CpfError):
    """Ends the nominal flight: `kind` is operator, safety, link, stall or shutdown."""

    def __init__(self, kind: str, why: str, **details: float) -> None:
        super().__init__(why)
        self.kind = kind
        self.why = why
        self.details = details


EXTRA_COLUMNS = (
    "rx_messages",
    "rx_dropped",
    "tx_messages",
    "late_ticks",
    "telemetry_age_s",
    "setpoints_sent",
    "pf_int_e_m",
    "pf_int_n_m",
    "pf_int_u_m",
    # The position the loop used: the newest sample carried forward by its age (pos_*_m are
    # the measured sample itself).
    "loop_pos_e_m",
    "loop_pos_n_m",
    "loop_pos_u_m",
)


class Agent:
    def __init__(
        self,
        config: AgentConfig,
        mission,  # protocol.mission.Mission
        vehicle: VehicleLink,
        bus: Bus,
        clock: Clock,
        events: EventLog,
        *,
        key: bytes | None = None,
        auto_start: bool = False,
        tuning: FlightTuning | None = None,
    ) -> None:
        from agent.core.coordination import VehicleCoordinator

        self.cfg = config
        self.mission = mission
        self.vehicle = vehicle
        self.bus = bus
        self.clock = clock
        self.events = events
        self.auto_start = auto_start
        self.tuning = tuning or config.flight
        self.vid = config.vehicle_id
        self.mid = mission.mission_id
        self.coordinator = VehicleCoordinator(mission, self.vid)
        self.neighbours = mission.in_neighbours(self.vid)
        self.period_s = 1.0 / mission.rate_hz
        self.phase = Phase.CONNECT
        self.frame: VehicleFrame | None = None
        self.mission_clock: MissionClock | None = None
        self.sender = Sender(self.mid, self.vid, key=key)
        self.state_rx = Receiver(self.mid, key=key, neighbours=self.neighbours)
        self.status_rx = Receiver(self.mid, key=key)
        self.cmd_rx = Receiver(self.mid, key=key)
        self.pending: dict[int, object] = {}  # latest Sample per in-neighbour, not yet consumed
        self.rx_messages = 0
        self.tx_events = 0
        self.peer_phase: dict[int, tuple[int, float]] = {}  # vehicle → (phase code, monotonic)
        self.start_epoch_s: float | None = None
        self.start_from: int | None = None
        self.abort_request: str | None = None
        self.stop_request: str | None = None
        self.force_exit = False
        self.fault_request: str | None = None  # test-only fault injection (--fault-injection)
        self.watchdog: Watchdog | None = None
        self.ticker: Ticker | None = None
        self.last_tick = None
        self.offboard = False
        self.gamma = 0.0
        self.gamma_dot = 0.0
        self._flightlog = None
        self._alive_declared = False
        self._misfiled_seen: set[tuple[str, Kind]] = set()  # logged once per channel and kind
        self._starts_seen: set[float] = set()  # START epochs already refused or reported
        self.run_up_s = 0.0
        self.run_up: Segment | None = None
        self.brake: Segment | None = None
        self.commanded = CommandedState()  # what the agent asked the vehicle, and when
        self.outcome = ""  # how the flight ended, for the final report
        self.on_ground = False  # landed and disarmed per telemetry after our LAND
        self._takeoff_report_s = -math.inf
        self._brake_t0 = 0.0
        self.staging_ned = np.zeros(3)
        self.pf_int_enu_m = np.zeros(3)
        self._pf_last: float | None = None
        self._above_min_altitude = False  # min_altitude_m applies once the climb has passed it

    # --- bus -----------------------------------------------------------------------------

    def _subscribe(self) -> None:
        self.bus.subscribe(keys.all_states(self.mid), self._on_state)
        self.bus.subscribe(keys.all_status(self.mid), self._on_status)
        self.bus.subscribe(keys.cmd(self.mid), self._on_cmd)

    def _accept(
        self, rx: Receiver, key: str, payload: bytes, kinds: frozenset[Kind], channel: str
    ) -> Message | None:
        """The message if it passes the receiver's checks, was published on its sender's own
        key and is a kind that belongs on this channel; anything else is counted as
        malformed (in the final report) and the first of each kind per channel is logged."""
        message = rx.accept(payload)
        if message is None:
            return None
        if keys.vehicle_of(key) not in (None, message.sender):
            why = f"sender {message.sender} published on {key}"
        elif message.kind not in kinds:
            why = f"{message.kind.name} from {message.sender} on the {channel} key {key}"
        else:
            return message
        rx.drops["malformed"] += 1
        rx.last_error = why
        if (channel, message.kind) not in self._misfiled_seen:
            self._misfiled_seen.add((channel, message.kind))
            self.events.write("message_dropped", channel=channel, why=why)
        return None

    def _on_state(self, key: str, payload: bytes) -> None:
        if keys.vehicle_of(key) == self.vid:
            return  # our own publication, delivered back locally
        message = self._accept(self.state_rx, key, payload, STATE_KINDS, "state")
        if message is None:
            return
        from agent.core.coordination import Sample

        self.rx_messages += 1
        self.pending[message.sender] = Sample(
            message.sender, message.seq, message.t_s, message.gamma, message.gamma_dot
        )

    def _on_status(self, key: str, payload: bytes) -> None:
        if keys.vehicle_of(key) == self.vid:
            return
        message = self._accept(self.status_rx, key, payload, STATUS_KINDS, "status")
        if message is not None:
            code = Phase.READY if message.kind is Kind.READY else message.state_code
            self.peer_phase[message.sender] = (code, self.clock.monotonic_s())

    def _on_cmd(self, key: str, payload: bytes) -> None:
        message = self._accept(self.cmd_rx, key, payload, COMMAND_KINDS, "cmd")
        if message is None:
            return
        if message.kind is Kind.ABORT and self.abort_request is None:
            self.abort_request = (
                f"ABORT from {'operator' if message.sender == 0 else message.sender}"
            )
        elif message.kind is Kind.START:
            self._on_start(message)

    def _on_start(self, message: Message) -> None:
        """The first acceptable START wins; one too far ahead is refused, a different epoch
        after it is logged as a conflict (each distinct epoch once; repeats are normal)."""
        epoch, sender = message.t_s, message.sender
        if self.start_epoch_s is not None:
            if abs(epoch - self.start_epoch_s) > 1e-3 and epoch not in self._starts_seen:
                self._starts_seen.add(epoch)
                self.events.write(
                    "start_conflict",
                    epoch_s=epoch,
                    sender=sender,
                    why=f"ignored: already starting at epoch {self.start_epoch_s:.3f} "
                    f"(from {self.start_from})",
                )
            return
        ahead_s = epoch - self.clock.wall_s()
        if ahead_s > MAX_START_AHEAD_S:
            if epoch not in self._starts_seen:
                self._starts_seen.add(epoch)
                self.events.write(
                    "start_refused",
                    epoch_s=epoch,
                    sender=sender,
                    why=f"START epoch is {ahead_s:.1f} s ahead, more than "
                    f"{MAX_START_AHEAD_S:g} s; check the sender's clock and send a new START.",
                )
            return
        self.start_epoch_s = epoch
        self.start_from = sender
        self.events.write("start_received", epoch_s=epoch, sender=sender, in_s=ahead_s)

    def _publish(self, key: str, kind: Kind, t_s: float, flags: int = 0) -> None:
        payload = self.sender.encode(kind, t_s, self.gamma, self.gamma_dot, flags)
        self.bus.publish(key, payload)

    def _status_flags(self) -> int:
        flags = 0
        if self.phase in (Phase.ARRIVED, Phase.LAND, Phase.DONE) and self.last_tick is not None:
            flags |= FLAG_ARRIVED
        if self.phase is Phase.ABORT:
            flags |= FLAG_HOLDING
        return with_state(flags, int(self.phase))

    async def _status_loop(self) -> None:
        while True:
            t_s = self._mission_t() if self.mission_clock is not None else -1.0
            kind = Kind.READY if self.phase is Phase.READY else Kind.STATUS
            self._publish(keys.status(self.mid, self.vid), kind, t_s, self._status_flags())
            await asyncio.sleep(self.tuning.status_period_s)

    # --- lifecycle ---------------------------------------------------------------------------

    def transition(self, phase: Phase, **why: object) -> None:
        previous, self.phase = self.phase, phase
        self.events.write("transition", **{"from": previous.name, "to": phase.name}, **why)

    def request_stop(self, signal_name: str) -> None:
        """Called from the signal handler: first signal lands cleanly, second stops waiting."""
        if self.stop_request is None:
            self.stop_request = signal_name
            self.events.write("signal", signal=signal_name, action="hold and land")
        else:
            self.force_exit = True
            self.events.write("signal", signal=signal_name, action="stop waiting for touchdown")

    def inject_stall(self) -> None:
        """Fault injection (SIGUSR1 with --fault-injection): block the event loop past the
        watchdog's timeout."""
        stall_s = 2.0 * self.cfg.safety.watchdog_s + 0.5
        self.events.write("stall_injected", stall_s=stall_s)
        time.sleep(stall_s)

    def inject_error(self) -> None:
        """Fault injection (SIGUSR2 with --fault-injection): the next check raises an error
        that is not an `Abort`, as a failing log write or a library bug would."""
        self.fault_request = "injected fault (SIGUSR2)"
        self.events.write("error_injected")

    def _mission_t(self) -> float:
        assert self.mission_clock is not None
        return self.mission_clock.t_s(self.clock.monotonic_s())

    def _check(self, now: float, *, link: bool = True) -> None:
        """Raise `Abort` if anything says the nominal flight must end now."""
        if self.fault_request is not None:
            why, self.fault_request = self.fault_request, None
            raise RuntimeError(why)
        if self.stop_request is not None:
            raise Abort("shutdown", f"{self.stop_request} received")
        if self.abort_request is not None:
            raise Abort("operator", self.abort_request)
        if self.watchdog is not None and self.watchdog.fired_after_s is not None:
            raise Abort(
                "stall",
                f"control loop stalled for {self.watchdog.fired_after_s:.2f} s; vehicle held",
                stalled_s=self.watchdog.fired_after_s,
            )
        if link:
            age = self.vehicle.state.age_s(now)
            if age > self.cfg.safety.link_loss_timeout_s:
                raise Abort(
                    "link",
                    f"vehicle link lost: no telemetry for {age:.2f} s",
                    silent_s=age,
                )

    async def run(self) -> int:
        """Fly the whole lifecycle; returns the process exit code (0 = landed as planned)."""
        self._subscribe()
        self.events.write(
            "agent_started",
            mission=self.mission.name,
            mission_id=keys.mission_segment(self.mid),
            neighbours=list(self.neighbours),
            url=self.cfg.mavsdk_url,
            auto_start=self.auto_start,
        )
        status = asyncio.create_task(self._status_loop(), name=f"status-{self.vid}")
        code = 0
        try:
            try:
                await self._fly()
            except Abort as exc:
                code = 0 if exc.kind == "shutdown" else 1
                await self._abort(exc)
                if self.outcome.startswith(LAND_FAILED):
                    code = 1  # a clean shutdown, but the vehicle was not seen on the ground
            except (LinkLost, VehicleRefused) as exc:
                code = 1
                await self._abort(
                    Abort("link" if isinstance(exc, LinkLost) else "vehicle", str(exc))
                )
            except Exception as exc:  # anything else mid-flight still holds and lands
                code = 1
                await self._fatal(exc)
        finally:
            if self.watchdog is not None:
                self.watchdog.stop()
            status.cancel()
            await asyncio.gather(status, return_exceptions=True)
            if self._flightlog is not None:
                self._flightlog.close()
            self._final_report(code)
        return code

    async def _fatal(self, exc: Exception) -> None:
        """An unexpected error: log its traceback, then hold and land, shielded from
        cancellation and bounded in time; never raises."""
        why = f"{type(exc).__name__}: {exc}"
        try:
            self.events.write("fatal_error", why=why, traceback=traceback.format_exc())
        except Exception:  # the event log itself may be what failed
            pass
        safety = self.cfg.safety
        bound_s = (
            safety.link_loss_timeout_s + 1.0 + self.tuning.abort_hold_s + safety.land_timeout_s
            + 2 * 10.0  # the adapter's command timeouts (stop offboard, land)
        )
        task = asyncio.ensure_future(self._abort(Abort("fatal", why)))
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
        except Exception:
            pass

    def _final_report(self, code: int) -> None:
        self.events.write(
            "agent_finished",
            exit_code=code,
            phase=self.phase.name,
            outcome=self.outcome,
            on_ground=self.on_ground,
            tx_events=self.tx_events,
            tx_total=self.sender.sent,
            rx_messages=self.rx_messages,
            rx_dropped={
                "state": self.state_rx.drops,
                "status": self.status_rx.drops,
                "cmd": self.cmd_rx.drops,
            },
            ticks=self.ticker.ticks if self.ticker else 0,
            late_ticks=self.ticker.late_ticks if self.ticker else 0,
        )

    async def _fly(self) -> None:
        safety = self.cfg.safety
        self.events.write("transition", **{"from": None, "to": Phase.CONNECT.name})
        self._check(self.clock.monotonic_s(), link=False)
        await self._guard(self.vehicle.connect(safety.health_timeout_s), link=False)
        self.transition(Phase.HEALTH)
        await self._wait(
            lambda: self.vehicle.state.healthy,
            safety.health_timeout_s,
            "vehicle not healthy (position, home)",
        )
        st = self.vehicle.state
        self.frame = VehicleFrame(self.mission.origin, st.local_origin())
        self.events.write(
            "frame",
            home=[st.home.lat_deg, st.home.lon_deg, st.home.alt_m],
            local_origin_enu_m=[float(x) for x in self.frame.local_origin_enu_m],
        )
        self._preflight()
        await self._preflight_autopilot()
        if not (st.armed and st.landed == "in_air"):
            self.transition(Phase.ARM)
            await self._command("arm", self.vehicle.arm())
            self.transition(Phase.TAKEOFF)
            staging_up_m = self._staging_enu()[2] - self._home_up_m()
            altitude = max(1.0, min(safety.takeoff_altitude_m, staging_up_m))
            await self._command("takeoff", self.vehicle.takeoff(altitude))
            await self._wait(
                lambda: self._takeoff_done(altitude),
                safety.staging_timeout_s,
                "takeoff did not complete",
            )
        self.transition(Phase.STAGING)
        await self._start_offboard()
        await self._stage()
        self.transition(Phase.READY)
        if not self._alive_declared:
            self.bus.declare_alive(keys.alive(self.mid, self.vid))
            self._alive_declared = True
        await self._ready()
        self.transition(Phase.COORDINATING, epoch_s=self.start_epoch_s, start_from=self.start_from)
        await self._coordinate()
        self.transition(Phase.LAND)
        await self._land()
        self.transition(Phase.DONE, why=self.outcome)

    # --- helpers for the phases -----------------------------------------------------------

    def _preflight(self) -> None:
        """Refuse to arm if the plan leaves the safety limits (`preflight.plan_refusal`)."""
        assert self.frame is not None
        home = self.frame.mission_pos_from_ned(self.vehicle.state.home_local_ned_m)
        flown = planned_points(self.mission, self.vid, self.coordinator.params.trajectory)
        why = plan_refusal(flown, self._run_up().start_enu_m, home, self.cfg.safety)
        if why is not None:
            raise Abort("preflight", why)

    async def _preflight_autopilot(self) -> None:
        """Refuse to arm if the autopilot would clamp the plan at its highest pace."""
        params = self.coordinator.params
        check = autopilot_check(self.vehicle, self.vid, params.trajectory, params.pace)
        fields, why = await self._guard(check)
        self.events.write("autopilot_limits", **fields)
        if why is not None:
            raise Abort("preflight", why)

    async def _command(self, name: str, coro) -> None:
        """A vehicle command, guarded, remembered as sent before and acknowledged after."""
        self.commanded = self.commanded.sent(name, self.clock.monotonic_s())
        try:
            await self._guard(coro)
        except VehicleDenied:
            self.commanded = self.commanded.denied(name)
            raise
        self.commanded = self.commanded.acked(name, self.clock.monotonic_s())

    def _takeoff_done(self, altitude_m: float) -> bool:
        """`commanded.takeoff_done`, with the height above home logged about once a second."""
        st = self.vehicle.state
        height = self._height_above_home()
        done = takeoff_done(self.commanded, TelemetryFlags.of(st), height, altitude_m)
        now = self.clock.monotonic_s()
        if done.holds or now >= self._takeoff_report_s:
            self._takeoff_report_s = now + 1.0
            self.events.write(
                "takeoff_complete" if done.holds else "takeoff_climbing",
                height_above_home_m=height,
                altitude_m=altitude_m,
                mode=st.flight_mode,
                landed=st.landed,
                why=done.why,
            )
        return done.holds

    def _check_position(self, *, altitude: bool = True) -> None:
        """Geofence (always) and min altitude (once the climb has passed it) of the measured
        position, on every offboard tick; raises `Abort`."""
        st = self.vehicle.state
        if self.frame is None or st.pos_ned_m is None:
            return
        safety = self.cfg.safety
        pos_enu = self.frame.mission_pos_from_ned(st.pos_ned_m)
        self._check_geofence(pos_enu)
        height = self._height_above_home()
        if height >= safety.min_altitude_m:
            self._above_min_altitude = True
        elif altitude and self._above_min_altitude:
            self._below_min_altitude(height)

    def _check_geofence(self, pos_enu: np.ndarray) -> None:
        limit = self.cfg.safety.geofence_radius_m
        radius = float(np.hypot(pos_enu[0], pos_enu[1]))
        if radius > limit:
            raise Abort(
                "safety",
                f"{radius:.0f} m from the mission origin, outside the "
                f"geofence_radius_m = {limit:g}",
            )

    def _below_min_altitude(self, height: float) -> None:
        limit = self.cfg.safety.min_altitude_m
        raise Abort("safety", f"{height:.1f} m above home, below min_altitude_m = {limit:g}")

    def _home_up_m(self) -> float:
        """Home's height in the mission frame (its local-frame point projected to ENU)."""
        assert self.frame is not None
        return float(self.frame.mission_pos_from_ned(self.vehicle.state.home_local_ned_m)[2])

    def _height_above_home(self) -> float:
        st = self.vehicle.state
        if st.pos_ned_m is None:
            return -math.inf
        return float(st.home_local_ned_m[2] - st.pos_ned_m[2])

    def _staging_enu(self) -> np.ndarray:
        traj = self.coordinator.params.trajectory
        offset = np.array(self.mission.vehicle(self.vid).initial_offset_enu_m)
        return traj.position(0.0) + offset

    async def _guard(self, coro, *, link: bool = True):
        """Await a vehicle command while still honouring signals, ABORT and the link."""
        task = asyncio.ensure_future(coro)
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=0.1)
                if done:
                    return task.result()
                self._check(
                    self.clock.monotonic_s(), link=link and self.vehicle.state.pos_samples > 0
                )
        finally:
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

    async def _wait(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Poll telemetry at 10 Hz (with every check) until `predicate` holds."""
        deadline = self.clock.monotonic_s() + timeout_s
        while not predicate():
            now = self.clock.monotonic_s()
            self._check(now, link=self.vehicle.state.pos_samples > 0)
            if now > deadline:
                raise Abort("vehicle", f"{what} within {timeout_s:g} s")
            await asyncio.sleep(0.1)

    async def _start_offboard(self) -> None:
        pos = np.array(self.vehicle.state.pos_ned_m)
        await self.vehicle.start_offboard(pos, self.tuning.yaw_deg)
        self.offboard = True
        self.watchdog = Watchdog(self.cfg.safety.watchdog_s, self._on_stall)
        self.watchdog.start()

    def _on_stall(self, silent_s: float) -> None:  # watchdog thread
        held = self.vehicle.hold_now()
        self.events.write("watchdog", stalled_s=silent_s, hold_acknowledged=held)

    async def _fly_to(
        self,
        target_ned: np.ndarray,
        speed_m_s: float,
        tol_m: float,
        timeout_s: float,
        what: str,
        stop: Callable[[], bool] | None = None,
        *,
        min_altitude: bool = True,
    ) -> None:
        """Carrot from the current position to `target_ned` at `speed_m_s`; returns on arrival
        (within `tol_m`, nearly stopped) or when `stop()` holds. Checks the geofence every tick,
        and min altitude unless `min_altitude` is False (the descent before LAND)."""
        start = np.array(self.vehicle.state.pos_ned_m)
        leg = target_ned - start
        dist = float(np.linalg.norm(leg))
        unit = leg / dist if dist > 1e-6 else np.zeros(3)
        ticker = Ticker(self.clock, self.period_s, self.clock.monotonic_s())
        t0 = ticker.origin
        zero = np.zeros(3)
        while True:
            now = await ticker.wait()
            self.watchdog.kick()
            self._check(now)
            self._check_position(altitude=min_altitude)
            along = min(dist, speed_m_s * (now - t0))
            moving = along < dist
            self.vehicle.send_setpoint(
                start + unit * along,
                unit * speed_m_s if moving else zero,
                zero,
                self.tuning.yaw_deg,
            )
            st = self.vehicle.state
            here = float(np.linalg.norm(st.pos_ned_m - target_ned))
            if stop is not None and stop():
                return
            if not moving and here < tol_m and float(np.linalg.norm(st.vel_ned_m_s)) < 0.3:
                return
            if now - t0 > timeout_s + dist / speed_m_s:
                raise Abort("vehicle", f"{what}: still {here:.1f} m away after {now - t0:.0f} s")

    def _run_up(self) -> Segment:
        """The flying start onto p_d(0) + offset at ṗ_d(0)·γ̇_d(0) (`maneuvers.run_up`, as
        `cpf check` checks it); duration 0: the vehicle starts from the hover."""
        return vehicle_run_up(
            self.coordinator.params,
            self._staging_enu(),
            self.tuning.run_up_accel_m_s2,
            self.period_s,
        )

    async def _stage(self) -> None:
        assert self.frame is not None
        self.run_up = self._run_up()
        self.run_up_s = self.run_up.duration_s
        target = self.frame.ned_pos_from_mission(self.run_up.start_enu_m)
        self.staging_ned = target
        if self.run_up_s:
            self.events.write(
                "run_up",
                duration_s=self.run_up_s,
                start_enu_m=[float(x) for x in self.run_up.start_enu_m],
                staging_enu_m=[float(x) for x in self._staging_enu()],
            )
        await self._fly_to(
            target,
            self.tuning.staging_speed_m_s,
            self.cfg.safety.staging_tolerance_m,
            self.cfg.safety.staging_timeout_s,
            "staging point not reached",
        )

    def _ready_vehicles(self) -> set[int]:
        now = self.clock.monotonic_s()
        ready = {self.vid}
        for vid, (code, seen) in self.peer_phase.items():
            if code == Phase.READY and now - seen < 3 * self.tuning.status_period_s + 1.0:
                ready.add(vid)
        return ready

    async def _ready(self) -> None:
        """Hover at the staging (or run-up) point until the START epoch is one tick (plus the
        run-up) away."""
        tuning = self.tuning
        ticker = Ticker(self.clock, self.period_s, self.clock.monotonic_s())
        self.ticker = ticker
        next_report = ticker.origin + tuning.waiting_report_s
        zero = np.zeros(3)
        leader = self.vid == min(self.mission.ids)
        auto_epoch: float | None = None
        next_auto_publish = 0.0
        while True:
            now = await ticker.wait()
            self.watchdog.kick()
            self._check(now)
            self._check_position()
            self.vehicle.send_setpoint(self.staging_ned, zero, zero, tuning.yaw_deg)
            if self.start_epoch_s is not None:
                late_s = self.clock.wall_s() - self.start_epoch_s
                if late_s > tuning.max_late_start_s:
                    self.events.write(
                        "start_refused",
                        epoch_s=self.start_epoch_s,
                        why=f"START epoch is {late_s:.1f} s in the past; joining late would "
                        "jump γ. Send a new START.",
                    )
                    self.start_epoch_s = None
                elif late_s >= -self.period_s - self.run_up_s:
                    if self.run_up_s and late_s > 2 * self.period_s - self.run_up_s:
                        self.events.write(
                            "run_up_skipped",
                            why=f"START came {-late_s:.2f} s before its epoch; the run-up "
                            f"needs {self.run_up_s:.2f} s, so the vehicle starts from the hover",
                        )
                        self.run_up_s = 0.0
                        if late_s < -self.period_s:
                            continue
                    self.mission_clock = MissionClock.from_epoch(self.clock, self.start_epoch_s)
                    return
            missing = sorted(set(self.mission.ids) - self._ready_vehicles())
            if self.auto_start and leader and not missing and auto_epoch is None:
                auto_epoch = self.clock.wall_s() + tuning.auto_start_delay_s
                self.events.write("auto_start", epoch_s=auto_epoch)
            if auto_epoch is not None and now >= next_auto_publish:
                self._publish(keys.cmd(self.mid), Kind.START, auto_epoch)
                next_auto_publish = now + 0.2
                if self.start_epoch_s is None:
                    self.start_epoch_s, self.start_from = auto_epoch, self.vid
            if now >= next_report and self.start_epoch_s is not None:
                next_report = now + tuning.waiting_report_s
                in_s = self.start_epoch_s - self.clock.wall_s()
                self.events.write(
                    "start_pending",
                    epoch_s=self.start_epoch_s,
                    in_s=in_s,
                    why=f"START at {self.start_epoch_s:.3f} (from {self.start_from}), "
                    f"in {in_s:.1f} s",
                )
            elif now >= next_report:
                next_report = now + tuning.waiting_report_s
                why = "no START received on " + keys.cmd(self.mid)
                if missing:
                    why += f"; vehicles not READY: {missing}"
                elif self.auto_start and not leader:
                    why += f"; vehicle {min(self.mission.ids)} starts the mission"
                self.events.write(
                    "waiting_for_start",
                    why=why,
                    ready=sorted(self._ready_vehicles()),
                    hovering_s=now - ticker.origin,
                )

    async def _coordinate(self) -> None:
        from agent.flightlog import FlightLogWriter, log_path

        assert self.frame is not None and self.mission_clock is not None
        frame, vehicle, coord = self.frame, self.vehicle, self.coordinator
        out = Path(self.cfg.log_dir)  # created by the CLI, with the event log
        self._flightlog = log = FlightLogWriter(
            log_path(out, self.vid), self.neighbours, EXTRA_COLUMNS
        )
        t_run = self.run_up_s
        ticker = Ticker(self.clock, self.period_s, self.mission_clock.monotonic_at(-t_run))
        ticker.k = ticker.first_index_at_or_after(self.clock.monotonic_s())
        self.ticker = ticker
        first = True
        arrived_at: float | None = None
        while True:
            now = await ticker.wait()
            self.watchdog.kick()
            self._check(now)
            t_s = self.mission_clock.t_s(now)
            self.events.mission_t_s = t_s
            st = vehicle.state
            if t_s < -1e-9:  # flying start: uniform acceleration onto p_d(0) + offset
                self._check_position()
                ru = run_up_tick(self.run_up, t_s)  # t_run is the run-up's duration here
                vehicle.send_setpoint(
                    frame.ned_pos_from_mission(ru.pos_enu_m),
                    frame.ned_vector_from_mission(ru.vel_enu_m_s),
                    frame.ned_vector_from_mission(ru.acc_enu_m_s2),
                    self.tuning.yaw_deg,
                )
                continue
            # The newest position sample, carried forward by its age (a few ms at 50 Hz).
            age_s = min(max(st.age_s(now), 0.0), 0.1)
            measured_ned = np.array(st.pos_ned_m)
            measured_enu = frame.mission_pos_from_ned(measured_ned)
            pos_enu = frame.mission_pos_from_ned(measured_ned + st.vel_ned_m_s * age_s)
            received = list(self.pending.values())
            self.pending.clear()
            sent = False
            if first:
                sample = coord.start(t_s)
                self._send_event(sample, FLAG_INITIAL)
                sent = True
            tick = coord.step(t_s, pos_enu, received)
            if tick.event is not None:
                self._send_event(tick.event, FLAG_ARRIVED if tick.arrived else 0)
                sent = True
            pace_before = self.gamma_dot
            self.gamma, self.gamma_dot = tick.gamma, tick.gamma_dot
            correction = self._pf_integral(tick, now)
            if tick.arrived:
                tick, correction = self._braking(tick, pos_enu, pace_before, correction)
            sp = tick.setpoint
            vehicle.send_setpoint(
                frame.ned_pos_from_mission(sp.pos_enu_m + correction),
                frame.ned_vector_from_mission(sp.vel_enu_m_s),
                frame.ned_vector_from_mission(sp.acc_enu_m_s2),
                self.tuning.yaw_deg,
            )
            self.last_tick = tick
            log.write_tick(
                tick,
                measured_enu,
                sent,
                {
                    "rx_messages": self.rx_messages,
                    "rx_dropped": self.state_rx.dropped,
                    "tx_messages": self.tx_events,
                    "late_ticks": ticker.late_ticks,
                    "telemetry_age_s": st.age_s(now),
                    "setpoints_sent": getattr(vehicle, "setpoints_sent", math.nan),
                    "pf_int_e_m": correction[0],
                    "pf_int_n_m": correction[1],
                    "pf_int_u_m": correction[2],
                    "loop_pos_e_m": pos_enu[0],
                    "loop_pos_n_m": pos_enu[1],
                    "loop_pos_u_m": pos_enu[2],
                },
            )
            first = False
            self._check_limits(tick, pos_enu)
            if tick.arrived and arrived_at is None:
                arrived_at = t_s
                self.transition(Phase.ARRIVED, gamma=tick.gamma, e_pf_m=tick.e_pf_m)
            hold_s = max(self.tuning.arrival_hold_s, self.brake.duration_s if self.brake else 0.0)
            if arrived_at is not None and t_s - arrived_at >= hold_s:
                return

    def _braking(self, tick, pos_enu: np.ndarray, pace: float, correction: np.ndarray):
        """After arrival: brake along the path's tangent (`guidance.braking_tick`)."""
        if self.brake is None:
            traj = self.coordinator.params.trajectory
            self.brake = arrival_brake(traj, pace, self.mission.envelope)
            self._brake_t0 = tick.t_s
            self.events.write(
                "braking",
                speed_m_s=float(np.linalg.norm(self.brake.v0_enu_m_s)),
                duration_s=self.brake.duration_s,
                distance_m=self.brake.distance_m,
                stop_enu_m=[float(x) for x in self.brake.end_enu_m],
            )
        return braking_tick(tick, self.brake, tick.t_s - self._brake_t0, pos_enu, correction)

    def _pf_integral(self, tick, now: float) -> np.ndarray:
        """The integral correction added to the position setpoint (mission ENU, metres):
        `guidance.pf_integral` over the time since the previous tick."""
        dt = now - self._pf_last if self._pf_last is not None else 0.0
        self._pf_last = now
        self.pf_int_enu_m = pf_integral(self.pf_int_enu_m, tick, dt, self.tuning)
        return self.pf_int_enu_m

    def _send_event(self, sample, flags: int) -> None:
        payload = self.sender.encode(Kind.EVENT, sample.t_s, sample.gamma, sample.gamma_dot, flags)
        self.bus.publish(keys.state(self.mid, self.vid), payload)
        self.tx_events += 1

    def _check_limits(self, tick, pos_enu: np.ndarray) -> None:
        safety = self.cfg.safety
        if tick.e_pf_m > safety.max_e_pf_m:
            raise Abort(
                "safety",
                f"path-following error {tick.e_pf_m:.1f} m exceeds "
                f"max_e_pf_m = {safety.max_e_pf_m:g}",
                e_pf_m=tick.e_pf_m,
            )
        self._check_geofence(pos_enu)
        height = self._height_above_home()
        if height < safety.min_altitude_m:
            self._below_min_altitude(height)

    async def _land(self) -> None:
        """Descend in offboard to the hand-over height, then the autopilot's LAND."""
        st = self.vehicle.state
        handover = np.array(st.pos_ned_m)
        handover[2] = st.home_local_ned_m[2] - self.tuning.land_handover_m
        if handover[2] > st.pos_ned_m[2]:
            await self._fly_to(
                handover,
                self.tuning.descent_speed_m_s,
                1.0,
                self.cfg.safety.land_timeout_s,
                "descent",
                min_altitude=False,
            )
        await self._land_and_wait()

    async def _stop_watchdog(self) -> None:
        """Stop the watchdog without blocking the loop; a hold it is sending finishes first,
        so it cannot arrive after the LAND that follows."""
        watchdog, self.watchdog = self.watchdog, None
        if watchdog is not None:
            watchdog.stop()
            await asyncio.to_thread(watchdog.join, 2.0)

    async def _stop_offboard(self) -> None:
        """End the offboard stream (MAVSDK would resend the last setpoint at 20 Hz) and hold."""
        await self._stop_watchdog()
        if self.offboard:
            self.offboard = False
            await self.vehicle.stop_offboard()

    async def _land_and_wait(self) -> None:
        """LAND, then wait (bounded) until telemetry newer than the LAND says landed and
        disarmed (`commanded.on_ground`)."""
        await self._stop_offboard()
        self.commanded = self.commanded.sent("land", self.clock.monotonic_s())
        await self.vehicle.land()
        self.commanded = self.commanded.acked("land", self.clock.monotonic_s())
        timeout_s = self.cfg.safety.land_timeout_s
        deadline = self.clock.monotonic_s() + timeout_s
        while not (down := on_ground(self.commanded, TelemetryFlags.of(self.vehicle.state))).holds:
            if self.force_exit:
                self.events.write("land_not_awaited", why="second signal")
                self.outcome = f"not awaiting touchdown (second signal): {down.why}"
                return
            if self.clock.monotonic_s() > deadline:
                raise Abort(
                    "vehicle",
                    f"not landed and disarmed within land_timeout_s = {timeout_s:g} s: {down.why}",
                )
            age_s = self.vehicle.state.age_s(self.clock.monotonic_s())
            if age_s > self.cfg.safety.link_loss_timeout_s:
                raise Abort("link", "vehicle link lost while landing")
            await asyncio.sleep(0.1)
        self.on_ground = True
        self.outcome = down.why

    async def _abort(self, exc: Abort) -> None:
        """Hold, then land; bounded, and never raises."""
        self.transition(Phase.ABORT, kind=exc.kind, why=exc.why, **exc.details)
        await self._stop_watchdog()
        # Armed (commanded or reported) counts as flying, whatever the landed state says: only
        # a vehicle never armed, or seen disarmed by a heartbeat newer than our commands, is
        # left alone (`commanded.armed`).
        belief = armed(self.commanded, TelemetryFlags.of(self.vehicle.state))
        if not belief.holds and not self.offboard:
            self.outcome = belief.why
            self.on_ground = True
            self.transition(Phase.DONE, why=belief.why)
            return
        if exc.kind == "link":
            self.events.write(
                "link_lost",
                silent_s=exc.details.get("silent_s"),
                why="the autopilot's own offboard-loss failsafe takes over",
            )
        try:
            async with asyncio.timeout(self.cfg.safety.link_loss_timeout_s + 1.0):
                if self.offboard:
                    await self._stop_offboard()  # stream stopped, then HOLD
                else:
                    await self.vehicle.hold()
        except (CpfError, OSError, TimeoutError) as err:
            self.events.write("hold_failed", why=str(err) or "not acknowledged")
        if exc.kind == "link":
            self.outcome = "link lost; vehicle left to its failsafe"
            self.transition(Phase.DONE, why=self.outcome)
            return
        await asyncio.sleep(self.tuning.abort_hold_s)
        self.transition(Phase.LAND)
        try:
            await self._land_and_wait()
        except (Abort, CpfError, OSError) as err:
            self.outcome = f"{LAND_FAILED}: {err}"
            self.events.write("land_failed", why=str(err))
            return
        self.transition(Phase.DONE, why=self.outcome)
