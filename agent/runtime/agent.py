"""The agent of one vehicle: the wiring of the lifecycle's parts to a vehicle link, a bus,
a clock and the logs.

    CONNECT → HEALTH → ARM → TAKEOFF → STAGING → READY → COORDINATING → ARRIVED → LAND → DONE
          any phase ──(operator ABORT, safety limit, lost link, stall, any error)──→ ABORT

The order is the table of `protocol.lifecycle`: each phase runs one activity (a method here)
that ends with an event, and `step` gives the next phase and the edge's actions; `transition`
accepts only what the table allows. The parts, each in its own module:

- `safety`: the one monitor (the pre-flight plan check; then stop and operator requests, the
  watchdog, the link, geofence, min altitude with one latch, e_PF), read by `_check`;
- `guidance`: hover, go-to, descend, run-up, e_PF integral, braking (pure);
- `start`: START negotiation; `rejoin`: a restart mid-mission; `intake`, `outbox`: the bus;
- `coordinate`: one COORDINATING/ARRIVED tick around `agent.core.coordination`, its flight log;
- `liveness` (+ `policy`): who still flies and the bus, judged in `_check` while COORDINATING;
- `pilot`: commands (remembered in `commanded`), the one offboard loop every offboard phase
  runs (tick, watchdog, one telemetry snapshot, checks, guidance, setpoint), the abort
  sequence (hold, then land and wait for telemetry to say landed and disarmed).

SIGINT/SIGTERM abort cleanly (a second one stops waiting for touchdown); an unexpected
exception, or the status loop dying, is logged with its traceback and aborts too (exit 1).
Every transition is a line of the event log. Every sleep and time stamp goes through the
injected clock; the watchdog (default `threads.Watchdog`, a thread on real time that catches a
stalled event loop) comes from `watchdog_factory`.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np

from agent.core.coordination import VehicleCoordinator
from agent.core.maneuvers import staging_point
from agent.runtime import guidance, rejoin, safety
from agent.runtime.bus import Bus
from agent.runtime.clock import Clock, MissionClock, Ticker
from agent.runtime.config import AgentConfig, FlightTuning
from agent.runtime.coordinate import EXTRA_COLUMNS, Coordination
from agent.runtime.events import EventLog
from agent.runtime.guidance import Guided
from agent.runtime.intake import Inbox
from agent.runtime.link import VehicleLink, VehicleRefused, VehicleState
from agent.runtime.liveness import Liveness
from agent.runtime.outbox import Outbox
from agent.runtime.pilot import LAND_FAILED, Pilot, height_above_home
from agent.runtime.preflight import autopilot_check
from agent.runtime.safety import Abort
from agent.runtime.start import StartNegotiation
from agent.runtime.threads import WatchdogFactory
from protocol import keys
from protocol.errors import LinkLost
from protocol.frames import VehicleFrame
from protocol.lifecycle import AbortKind, Action, Event, IllegalTransition, Phase, step, successors
from protocol.wire import Sender

__all__ = ["EXTRA_COLUMNS", "LAND_FAILED", "Abort", "Agent", "Phase"]

Outcome = tuple[Event, dict[str, Any]]  # how a phase's activity ended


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
        watchdog_factory: WatchdogFactory | None = None,
    ) -> None:
        self.cfg, self.mission, self.vehicle, self.bus = config, mission, vehicle, bus
        self.clock, self.events, self.auto_start = clock, events, auto_start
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
        self.outbox = Outbox(bus, self.sender, self.mid, self.vid, mission.ids)
        self.start = StartNegotiation(
            self.vid, mission.ids, self.tuning, self.period_s, auto_start=auto_start,
            cmd_key=keys.cmd(self.mid),
        )  # fmt: skip
        self.inbox = Inbox(self.mid, self.vid, self.neighbours, self.start, clock, events, key=key)
        self.liveness = Liveness(mission, self.vid, clock, events, key=key, outbox=self.outbox)
        self.pilot = Pilot(vehicle, clock, events, config.safety, self.tuning, self.period_s,
                           self._check, watchdog_factory, bus)  # fmt: skip
        self.stop_request: str | None = None
        self.fault: BaseException | None = None  # raised by the next check (a task died, or
        # fault injection); the fatal path then holds and lands
        self.ticker: Ticker | None = None  # READY's, then COORDINATING's (the final report)
        self.flight: Coordination | None = None  # from COORDINATING on
        self._alive_declared = False
        self.run_up = guidance.vehicle_run_up(self.coordinator.params, self._staging_enu(),
                                              self.tuning.run_up_accel_m_s2, self.period_s)
        self.run_up_s = self.run_up.duration_s  # 0 once skipped (a START too late for it)
        self.outcome = ""  # how the flight ended, for the final report
        self.on_ground = False  # landed and disarmed per telemetry after our LAND
        self.staging_ned = np.zeros(3)
        self._above_min_altitude = False  # the min-altitude latch (`safety`)

    @property
    def abort_request(self) -> str | None:
        return self.inbox.abort_request

    @property
    def last_tick(self):
        return None if self.flight is None else self.flight.last_tick

    def _status(self) -> tuple[Phase, float, bool, float, float]:
        """What the next STATUS announces (`outbox.Outbox.status_loop`)."""
        mc, flight = self.mission_clock, self.flight
        t_s = -1.0 if mc is None else mc.t_s(self.clock.monotonic_s())
        if flight is None:
            return self.phase, t_s, False, 0.0, 0.0
        return self.phase, t_s, flight.last_tick is not None, flight.gamma, flight.gamma_dot

    # --- lifecycle -------------------------------------------------------------------------

    def transition(self, phase: Phase, **fields: object) -> None:
        """Enter `phase`, if the lifecycle table allows it from the current one."""
        if phase not in successors(self.phase):
            raise IllegalTransition(f"{self.phase.name} → {phase.name}: not in the table")
        record: dict[str, Any] = {"from": self.phase.name, "to": phase.name, **fields}
        self.phase = phase
        self.events.write("transition", **record)
        self.outbox.phase_changed()

    async def _step(self, event: Event, **fields: object) -> None:
        edge = step(self.phase, event)
        self.transition(edge.phase, **fields)
        for action in edge.actions:
            if action is Action.START_OFFBOARD:
                await self.pilot.start_offboard()
            elif action is Action.DECLARE_ALIVE and not self._alive_declared:
                self.bus.declare_alive(keys.alive(self.mid, self.vid))
                self._alive_declared = True
            elif action is Action.OPEN_FLIGHT_LOG:
                self._open_flight()
            elif action is Action.DESCEND:
                await self._descend()

    def request_stop(self, signal_name: str) -> None:
        """Called from the signal handler: first signal lands cleanly, second stops waiting."""
        if self.stop_request is None:
            self.stop_request = signal_name
            self.events.write("signal", signal=signal_name, action="hold and land")
        else:
            self.pilot.force_exit = True
            self.events.write("signal", signal=signal_name, action="stop waiting for touchdown")

    def inject_stall(self) -> None:
        """Fault injection (SIGUSR1 with --fault-injection): block the event loop past the
        watchdog's timeout (on purpose with a blocking sleep)."""
        stall_s = 2.0 * self.cfg.safety.watchdog_s + 0.5
        self.events.write("stall_injected", stall_s=stall_s)
        time.sleep(stall_s)

    def inject_error(self) -> None:
        """Fault injection (SIGUSR2 with --fault-injection): the next check raises an error
        that is not an `Abort`, as a failing log write or a library bug would."""
        self.fault = RuntimeError("injected fault (SIGUSR2)")
        self.events.write("error_injected")

    def _check(
        self, now: float, st: VehicleState | None = None, *, link: bool = True,
        pos_enu_m: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        """Raise `Abort` if the safety monitor says the nominal flight must end now."""
        if self.fault is not None:
            fault, self.fault = self.fault, None
            raise fault
        st = self.vehicle.state if st is None else st
        w = self.pilot.watchdog
        snap = safety.Snapshot(self.phase, self.stop_request, self.inbox.abort_request,
                               stalled_s=None if w is None else w.fired_after_s,
                               telemetry_age_s=st.age_s(now) if link else None,
                               pos_enu_m=pos_enu_m, height_m=height_above_home(st))  # fmt: skip
        abort, self._above_min_altitude = safety.check(snap, self.cfg.safety,
                                                       self._above_min_altitude)  # fmt: skip
        if abort is None and self.phase is Phase.COORDINATING:  # a vehicle or the bus lost?
            abort = self.liveness.check(now)
        if abort is not None:
            raise abort

    async def run(self) -> int:
        """Fly the whole lifecycle; returns the process exit code (0 = landed as planned)."""
        self.inbox.subscribe(self.bus, also=self.liveness)  # one subscription per key
        self.liveness.subscribe(self.bus)  # tokens: the records come through the inbox
        self.events.write(
            "agent_started", mission=self.mission.name, mission_id=keys.mission_segment(self.mid),
            neighbours=list(self.neighbours), url=self.cfg.mavsdk_url, auto_start=self.auto_start,
        )  # fmt: skip
        status = asyncio.create_task(
            self.outbox.status_loop(self.clock, self.tuning.status_period_s, self._status),
            name=f"status-{self.vid}",
        )
        status.add_done_callback(self._on_status_done)
        code = 0
        try:
            try:
                await self._fly()
            except Abort as exc:
                code = 0 if exc.kind is AbortKind.SHUTDOWN else 1
                await self._abort(exc)
                if self.outcome.startswith(LAND_FAILED):
                    code = 1  # a clean shutdown, but the vehicle was not seen on the ground
            except (LinkLost, VehicleRefused) as exc:
                code = 1
                kind = AbortKind.LINK if isinstance(exc, LinkLost) else AbortKind.VEHICLE
                await self._abort(Abort(kind, str(exc)))
            except Exception as exc:  # anything else mid-flight still holds and lands
                code = 1
                await self.pilot.fatal(exc, self._abort)
        finally:
            if self.pilot.watchdog is not None:
                self.pilot.watchdog.stop()
            status.cancel()
            await asyncio.gather(status, return_exceptions=True)
            if self.flight is not None:
                self.flight.log.close()
            self._final_report(code)
        return code

    def _on_status_done(self, task: asyncio.Task) -> None:
        """The status loop never ends but cancelled: if it died, the next check raises its
        error (the fatal path: logged with its traceback, hold and land)."""
        if not task.cancelled() and (error := task.exception()) is not None:
            self.fault = error

    async def _fly(self) -> None:
        first: dict[str, Any] = {"from": None, "to": Phase.CONNECT.name}
        self.events.write("transition", **first)
        activities = {
            Phase.CONNECT: self._connect, Phase.HEALTH: self._health, Phase.ARM: self._arm,
            Phase.TAKEOFF: self._takeoff, Phase.STAGING: self._stage, Phase.READY: self._ready,
            Phase.COORDINATING: self._coordinate, Phase.ARRIVED: self._coordinate,
            Phase.LAND: self._land, Phase.REJOIN: lambda: rejoin.rejoin(self),
        }  # fmt: skip
        while self.phase is not Phase.DONE:
            event, fields = await activities[self.phase]()
            await self._step(event, **fields)

    # --- the phases' activities ------------------------------------------------------------

    async def _connect(self) -> Outcome:
        self._check(self.clock.monotonic_s(), link=False)
        position_hz = await self.pilot.connect(self.mission.rate_hz)
        return Event.CONNECTED, {"position_asked_hz": position_hz}  # in the transition's record

    async def _health(self) -> Outcome:
        """Healthy, the frame fixed, the plan and the autopilot's limits checked."""
        healthy = lambda: self.vehicle.state.healthy  # noqa: E731
        await self.pilot.wait(healthy, self.cfg.safety.health_timeout_s, "vehicle not healthy "
                              "(position, home)")  # fmt: skip
        st = self.vehicle.state
        assert st.home is not None
        self.frame = self.pilot.frame = frame = VehicleFrame(self.mission.origin,
                                                             st.local_origin())
        origin = [float(x) for x in frame.local_origin_enu_m]
        home = [st.home.lat_deg, st.home.lon_deg, st.home.alt_m]
        self.events.write("frame", home=home, local_origin_enu_m=origin)
        home_enu = frame.mission_pos_from_ned(st.home_local_ned_m)
        traj = self.coordinator.params.trajectory
        refusal = safety.preflight(self.mission, self.vid, traj, self.run_up.start_enu_m,
                                   home_enu, self.cfg.safety)  # fmt: skip
        if refusal is not None:
            raise refusal
        check = autopilot_check(self.vehicle, self.vid, traj, self.coordinator.params.pace)
        fields, why = await self.pilot.guard(check)
        self.pilot.remember_limits(fields)  # logged; the legs keep within them (`Pilot.go`)
        if why is not None:
            raise Abort(AbortKind.PREFLIGHT, why)
        await self.pilot.secure_failsafe(self.vid)  # the vehicle lands by itself if we die
        return await rejoin.after_health(self, st)  # in the air: a restart (`rejoin`)

    async def _arm(self) -> Outcome:
        await self.pilot.command("arm", self.vehicle.arm())
        return Event.ARMED, {}

    async def _takeoff(self) -> Outcome:
        assert self.frame is not None
        home_up_m = float(self.frame.mission_pos_from_ned(self.vehicle.state.home_local_ned_m)[2])
        staging_up_m = self._staging_enu()[2] - home_up_m
        altitude = max(1.0, min(self.cfg.safety.takeoff_altitude_m, staging_up_m))
        await self.pilot.command("takeoff", self.vehicle.takeoff(altitude))
        done = lambda: self.pilot.takeoff_done(altitude)  # noqa: E731
        await self.pilot.wait(done, self.cfg.safety.staging_timeout_s, "takeoff did not complete")
        return Event.TAKEN_OFF, {}

    async def _stage(self) -> Outcome:
        """The carrot to the staging point, or with a flying start to the run-up's start."""
        assert self.frame is not None
        self.staging_ned = self.frame.ned_pos_from_mission(self.run_up.start_enu_m)
        if self.run_up_s:
            self.events.write("run_up", duration_s=self.run_up_s,
                              start_enu_m=[float(x) for x in self.run_up.start_enu_m],
                              staging_enu_m=[float(x) for x in self._staging_enu()])  # fmt: skip
        here = np.array(self.vehicle.state.pos_ned_m)
        leg = guidance.Leg(here, self.staging_ned, self.tuning.staging_speed_m_s)
        safe = self.cfg.safety
        await self.pilot.go(leg, safe.staging_tolerance_m, safe.staging_timeout_s,
                            "staging point not reached")  # fmt: skip
        return Event.STAGED, {}

    async def _ready(self) -> Outcome:
        """Hover until the START epoch is one tick (plus the run-up) away (`start`)."""
        self.ticker = ticker = Ticker(self.clock, self.period_s, self.clock.monotonic_s())
        self.start.begin_waiting(ticker.origin)
        hover = guidance.hover(self.staging_ned)

        def guide(now: float, _st: VehicleState, _pos_enu: np.ndarray | None) -> Guided:
            decision = self.start.poll(now, self.clock.wall_s(), self.run_up_s)
            for event, fields in decision.records:
                self.events.write(event, **fields)
            self.run_up_s = decision.run_up_s
            if decision.publish_epoch_s is not None:
                self.outbox.start(decision.publish_epoch_s)
            if not decision.begin:
                return Guided(hover)
            assert self.start.epoch_s is not None
            self.mission_clock = MissionClock.from_epoch(self.clock, self.start.epoch_s)
            why = {"epoch_s": self.start.epoch_s, "start_from": self.start.start_from}
            return Guided(hover, event=Event.START_DUE, why=why, done=True)

        done = await self.pilot.offboard_loop(guide, ticker)
        assert done.event is not None
        return done.event, done.why

    def _open_flight(self) -> None:
        """From the START on: the coordination tick with its flight log and ticker."""
        assert self.frame is not None and self.mission_clock is not None
        self.flight = Coordination(
            mission=self.mission, coordinator=self.coordinator, frame=self.frame,
            clock=self.clock, mission_clock=self.mission_clock, period_s=self.period_s,
            run_up=self.run_up, run_up_s=self.run_up_s, tuning=self.tuning, events=self.events,
            inbox=self.inbox, vehicle=self.vehicle, log_dir=self.cfg.log_dir,
            send_event=self.outbox.send_event, send_keepalive=self.outbox.send_keepalive,
            lost=lambda: self.liveness.excluded,
        )  # fmt: skip
        self.ticker = self.flight.ticker
        self.liveness.begin(self.clock.monotonic_s())

    async def _coordinate(self) -> Outcome:
        """COORDINATING until γ reaches t_f, then ARRIVED until the hold is over."""
        assert self.flight is not None
        done = await self.pilot.offboard_loop(self.flight, self.flight.ticker)
        assert done.event is not None
        return done.event, done.why

    async def _descend(self) -> None:
        """Offboard straight down to the hand-over height (nothing if already below it)."""
        st, tuning = self.vehicle.state, self.tuning
        assert st.pos_ned_m is not None
        leg = guidance.descent_leg(
            st.pos_ned_m, st.home_local_ned_m, tuning.land_handover_m, tuning.descent_speed_m_s
        )
        if leg is not None:
            await self.pilot.go(leg, 1.0, self.cfg.safety.land_timeout_s, "descent")

    async def _land(self) -> Outcome:
        self.on_ground, self.outcome = await self.pilot.land_and_wait()
        return Event.LANDED, {"why": self.outcome}

    def _staging_enu(self) -> np.ndarray:
        return staging_point(self.coordinator.params.trajectory,
                             self.mission.vehicle(self.vid).initial_offset_enu_m)

    # --- ending: abort, report -------------------------------------------------------------

    async def _abort(self, exc: Abort) -> None:
        """Hold, then land (`pilot.Pilot.abort`); bounded, and never raises."""
        await self._step(Event.ABORT, kind=exc.kind, why=exc.why, **exc.details)
        self.on_ground, self.outcome = await self.pilot.abort(exc, self._step)

    def _final_report(self, code: int) -> None:
        flight = self.flight
        self.events.write(
            "agent_finished", exit_code=code, phase=self.phase.name, outcome=self.outcome,
            on_ground=self.on_ground, tx_events=0 if flight is None else flight.tx_events,
            tx_keepalives=0 if flight is None else flight.tx_keepalives,
            tx_total=self.sender.sent, rx_messages=self.inbox.rx_messages,
            rx_dropped=self.inbox.drops(), ticks=self.ticker.ticks if self.ticker else 0,
            late_ticks=self.ticker.late_ticks if self.ticker else 0,
        )  # fmt: skip

