"""COORDINATING and ARRIVED: the guidance of one control tick around the coordination core.

From t = −T (the run-up, `guidance.run_up_tick`) to t = 0 it flies the flying start; from
t = 0: telemetry → mission frame (the newest position carried forward by its age, at most
0.1 s) → `VehicleCoordinator.step` (in-neighbour samples taken from the inbox; those `lost`
returns, `liveness.Liveness.excluded`, left out of the consensus) → maybe publish
an event → the e_PF integral correction (`guidance.pf_integral`) → after arrival the braking
along the path's tangent (`guidance.braking_tick`) → the setpoint in local NED → one
flight-log row (pos_*_m the measured position; loop_pos_*_m the extrapolated one the loop
used). The tick that first arrives ends COORDINATING; `arrival_hold_s` (or the braking, if
longer) after it ends ARRIVED.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np

from agent.core.coordination import Sample, Tick, VehicleCoordinator
from agent.core.maneuvers import Segment
from agent.runtime.clock import Clock, MissionClock, Ticker, slot
from agent.runtime.guidance import (
    Guided,
    SetpointNed,
    arrival_brake,
    braking_tick,
    pf_integral,
    run_up_tick,
)
from agent.runtime.link import VehicleLink, VehicleState
from protocol.frames import VehicleFrame
from protocol.lifecycle import Event
from protocol.wire import FLAG_ARRIVED, FLAG_INITIAL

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
    "tx_keepalives",  # last: `cpf simulate`'s logs write the others at fixed positions
)
MAX_EXTRAPOLATION_S = 0.1  # a position sample is carried forward by at most this


class Coordination:
    """The guidance of COORDINATING and ARRIVED (module docstring), with its flight log
    (`<log_dir>/flight-<id>.csv`) and its ticker: absolute deadlines from the epoch, from
    t = −`run_up_s` plus the vehicle's turn (`clock.slot` of a period), the first one at or
    after `clock`'s now."""

    def __init__(
        self,
        *,
        mission,
        coordinator: VehicleCoordinator,
        frame: VehicleFrame,
        clock: Clock,
        mission_clock: MissionClock,
        period_s: float,
        run_up: Segment,
        run_up_s: float,
        tuning,  # agent.runtime.config.FlightTuning
        events,  # agent.runtime.events.EventLog
        inbox,  # agent.runtime.intake.Inbox
        vehicle: VehicleLink,
        log_dir: str | Path,
        send_event: Callable[[Sample, int], None],
        send_keepalive: Callable[[Sample, int], None],
        lost: Callable[[], Collection[int]] = frozenset,
    ) -> None:
        from agent.flightlog import FlightLogWriter, log_path

        path = log_path(Path(log_dir), coordinator.vehicle_id)  # the CLI created log_dir
        self.log = FlightLogWriter(path, coordinator.params.neighbours, EXTRA_COLUMNS)
        offset_s = slot(mission.ids, coordinator.vehicle_id) * period_s  # the fleet's turns
        self.ticker = Ticker(clock, period_s, mission_clock.monotonic_at(-run_up_s) + offset_s)
        self.ticker.k = self.ticker.first_index_at_or_after(clock.monotonic_s())
        self.mission = mission
        self.coord = coordinator
        self.frame = frame
        self.mission_clock = mission_clock
        self.run_up = run_up
        self.tuning = tuning
        self.events = events
        self.inbox = inbox
        self.vehicle = vehicle
        self.send_event = send_event
        self.send_keepalive = send_keepalive
        self.lost = lost
        self.gamma = 0.0
        self.gamma_dot = 0.0
        self.last_tick: Tick | None = None
        self.tx_events = 0
        self.tx_keepalives = 0  # repeats of the last event sample (`agent.core.keepalive`)
        self.pf_int_enu_m = np.zeros(3)
        self.brake: Segment | None = None
        self._brake_t0 = 0.0
        self._pf_last: float | None = None
        self._first = True
        self.arrived_at_s: float | None = None

    def ned(self, pos_enu_m, vel_enu_m_s, acc_enu_m_s2) -> SetpointNed:
        f = self.frame
        return SetpointNed(
            f.ned_pos_from_mission(pos_enu_m),
            f.ned_vector_from_mission(vel_enu_m_s),
            f.ned_vector_from_mission(acc_enu_m_s2),
        )

    def __call__(self, now: float, st: VehicleState, measured_enu: np.ndarray | None) -> Guided:
        """One tick; `measured_enu`: the snapshot's position in the mission frame."""
        t_s = self.mission_clock.t_s(now)
        self.events.mission_t_s = t_s
        if t_s < -1e-9:  # flying start: uniform acceleration onto p_d(0) + offset
            ru = run_up_tick(self.run_up, t_s)
            return Guided(self.ned(ru.pos_enu_m, ru.vel_enu_m_s, ru.acc_enu_m_s2))
        frame = self.frame
        assert st.pos_ned_m is not None and st.vel_ned_m_s is not None
        assert measured_enu is not None
        age_s = min(max(st.age_s(now), 0.0), MAX_EXTRAPOLATION_S)
        pos_enu = frame.carried_forward(measured_enu, st.vel_ned_m_s, age_s)  # pos + vel·age
        received = self.inbox.take_samples()
        sent = False
        if self._first:  # on time (this vehicle's turn of the first period): from t = 0,
            # where its run-up put it on p_d(0); else (a START too late) from now
            start_s = 0.0 if 0.0 <= t_s < self.ticker.period_s else t_s
            self._send(self.coord.start(start_s), FLAG_INITIAL)
            sent = True
        tick = self.coord.step(t_s, pos_enu, received, self.lost())
        if tick.event is not None:
            self._send(tick.event, FLAG_ARRIVED if tick.arrived else 0)
            sent = True
        elif tick.keepalive is not None:
            self.send_keepalive(tick.keepalive, FLAG_ARRIVED if tick.arrived else 0)
            self.tx_keepalives += 1
        pace_before = self.gamma_dot
        self.gamma, self.gamma_dot = tick.gamma, tick.gamma_dot
        correction = self._pf_integral(tick, now)
        if tick.arrived:
            tick, correction = self._braking(tick, pos_enu, pace_before, correction)
        sp = tick.setpoint
        setpoint = self.ned(sp.pos_enu_m + correction, sp.vel_enu_m_s, sp.acc_enu_m_s2)
        self.last_tick = tick
        self._write_row(tick, measured_enu, pos_enu, correction, sent, st.age_s(now))
        self._first = False
        if tick.arrived and self.arrived_at_s is None:
            self.arrived_at_s = t_s
            why = {"gamma": tick.gamma, "e_pf_m": tick.e_pf_m}
            return Guided(setpoint, tick.e_pf_m, Event.ARRIVED, why, done=True)
        if self.arrived_at_s is not None:
            hold_s = max(self.tuning.arrival_hold_s, self.brake.duration_s if self.brake else 0.0)
            if t_s - self.arrived_at_s >= hold_s:
                return Guided(setpoint, tick.e_pf_m, Event.HOLD_DONE, done=True)
        return Guided(setpoint, tick.e_pf_m)

    def _send(self, sample: Sample, flags: int) -> None:
        self.send_event(sample, flags)
        self.tx_events += 1

    def _write_row(self, tick, measured_enu, pos_enu, correction, sent, age_s) -> None:
        """One flight-log row; the extra values in `EXTRA_COLUMNS`' order."""
        inbox = self.inbox
        self.log.write_tick(
            tick,
            measured_enu,
            sent,
            (
                inbox.rx_messages,
                inbox.state_rx.dropped,
                self.tx_events,
                self.ticker.late_ticks,
                age_s,
                getattr(self.vehicle, "setpoints_sent", math.nan),
                *correction.tolist(),  # pf_int_e_m, pf_int_n_m, pf_int_u_m
                *pos_enu.tolist(),  # loop_pos_e_m, loop_pos_n_m, loop_pos_u_m
                self.tx_keepalives,
            ),
        )

    def _braking(self, tick: Tick, pos_enu: np.ndarray, pace: float, correction: np.ndarray):
        """After arrival: brake along the path's tangent (`guidance.braking_tick`)."""
        if self.brake is None:
            traj = self.coord.params.trajectory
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

    def _pf_integral(self, tick: Tick, now: float) -> np.ndarray:
        """The integral correction added to the position setpoint (mission ENU, metres)."""
        dt = now - self._pf_last if self._pf_last is not None else 0.0
        self._pf_last = now
        self.pf_int_enu_m = pf_integral(self.pf_int_enu_m, tick, dt, self.tuning)
        return self.pf_int_enu_m
