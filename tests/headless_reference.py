"""The headless fleet flown vehicle by vehicle: the reference the vectorised fleet is held to.

Each vehicle as its agent flies it: its own `VehicleCoordinator` (publishing its events and
the keepalives `Tick.keepalive` asks for, as the agent's tick should) and the scalar guidance of
`agent.runtime.guidance` (run-up, e_PF integral, braking), one `FlightLogWriter` row per tick,
its own model state. `agent.headless.run_fleet` flies the same fleet with every vehicle stepped
at once; tests/test_headless_vector.py holds the two to the same logs. Slower (one Python
call chain per vehicle and tick); kept as the definition of what the vectorised fleet flies.

Public API:
    run_fleet_per_vehicle(mission, out_dir, *, loss=0.0, delay_s=0.0, seed=0, model=None,
                          tuning=None, max_time_factor=2.0, keepalive=None)
        -> FleetRun
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agent.core.coordination import Sample, Setpoint, VehicleCoordinator
from agent.core.keepalive import KeepaliveSchedule
from agent.flightlog import FlightLogWriter, log_path
from agent.headless import FleetRun, InMemoryBus
from agent.headless_guidance import LOG_EXTRA_COLUMNS
from agent.runtime.config import FlightTuning
from agent.runtime.guidance import (
    arrival_brake,
    braking_tick,
    pf_integral,
    run_up_tick,
    vehicle_run_up,
)
from protocol.mission import Mission
from sim.pointmass import PointMass, VehicleModel


class _Flyer:
    """One vehicle as its agent flies it from t = 0: coordinator, e_PF integral, braking."""

    def __init__(
        self,
        mission: Mission,
        vid: int,
        tuning: FlightTuning,
        path: Path,
        keepalive: KeepaliveSchedule | None = None,
    ) -> None:
        self.coord = VehicleCoordinator(mission, vid, keepalive)
        self.envelope = mission.envelope
        self.tuning = tuning
        self.correction = np.zeros(3)
        self.gamma_dot = 0.0  # the agent's γ̇ before the tick (its brake's pace)
        self.brake = None
        self.brake_t0_s = 0.0
        self.arrived_s: float | None = None
        self.rx = 0
        self.tx = 0
        self.keepalives = 0
        self.setpoints = 0
        self.started = False
        self.log = FlightLogWriter(path, self.coord.params.neighbours, LOG_EXTRA_COLUMNS)

    @property
    def done_s(self) -> float | None:
        """When the agent would end ARRIVED (hold or braking, whichever is longer)."""
        if self.arrived_s is None:
            return None
        brake_s = self.brake.duration_s if self.brake is not None else 0.0
        return self.arrived_s + max(self.tuning.arrival_hold_s, brake_s)

    def tick(
        self, t_s: float, dt_s: float, pos: np.ndarray, inbox: list[Sample], bus: InMemoryBus
    ) -> Setpoint:
        self.rx += len(inbox)
        first = not self.started
        self.started = True
        if first:
            bus.publish(self.coord.start(t_s), t_s)
            self.tx += 1
        tick = self.coord.step(t_s, pos, inbox)
        if tick.event is not None:
            bus.publish(tick.event, t_s)
            self.tx += 1
        if tick.keepalive is not None:
            bus.publish(tick.keepalive, t_s)
            self.keepalives += 1
        pace_before, self.gamma_dot = self.gamma_dot, tick.gamma_dot
        self.correction = pf_integral(self.correction, tick, 0.0 if first else dt_s, self.tuning)
        correction = self.correction
        if tick.arrived:
            if self.brake is None:
                traj = self.coord.params.trajectory
                self.brake = arrival_brake(traj, pace_before, self.envelope)
                self.brake_t0_s = tick.t_s
            tick, correction = braking_tick(
                tick, self.brake, tick.t_s - self.brake_t0_s, pos, correction
            )
            if self.arrived_s is None:
                self.arrived_s = t_s
        self.setpoints += 1
        self.log.write_tick(
            tick,
            pos,
            first or tick.event is not None,
            {
                "rx_messages": self.rx,
                "rx_dropped": 0,
                "tx_messages": self.tx,
                "late_ticks": 0,
                "telemetry_age_s": 0.0,
                "setpoints_sent": self.setpoints,
                "pf_int_e_m": correction[0],
                "pf_int_n_m": correction[1],
                "pf_int_u_m": correction[2],
                "loop_pos_e_m": pos[0],
                "loop_pos_n_m": pos[1],
                "loop_pos_u_m": pos[2],
                "tx_keepalives": self.keepalives,
            },
        )
        sp = tick.setpoint
        return Setpoint(sp.pos_enu_m + correction, sp.vel_enu_m_s, sp.acc_enu_m_s2)


def run_fleet_per_vehicle(
    mission: Mission,
    out_dir: str | Path,
    *,
    loss: float = 0.0,
    delay_s: float = 0.0,
    seed: int = 0,
    model: VehicleModel | None = None,
    tuning: FlightTuning | None = None,
    max_time_factor: float = 2.0,
    keepalive: KeepaliveSchedule | None = None,
) -> FleetRun:
    """Fly `mission` headless and write flight-<id>.csv for every vehicle into `out_dir`."""
    wall0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model or PointMass()
    tuning = tuning or FlightTuning()
    bus = InMemoryBus(mission, loss, delay_s, seed)
    dt = 1.0 / mission.rate_hz
    flyers = {i: _Flyer(mission, i, tuning, log_path(out, i), keepalive) for i in mission.ids}
    run_ups, states = {}, {}
    for i, f in flyers.items():
        staging = f.coord.params.trajectory.position(0.0) + np.array(
            mission.vehicle(i).initial_offset_enu_m
        )
        run_ups[i] = vehicle_run_up(f.coord.params, staging, tuning.run_up_accel_m_s2, dt)
        states[i] = model.initial_state(run_ups[i].start_enu_m, np.zeros(3))
    k = -int(round(max(ru.duration_s for ru in run_ups.values()) / dt))
    k_max = int(np.ceil(max_time_factor * mission.duration_s / dt))
    try:
        while k < 0:  # hover at the run-up start, then the run-up (no log rows, as the agent)
            t = k * dt
            for i in flyers:
                states[i] = model.step(states[i], run_up_tick(run_ups[i], t), dt)
            k += 1
        while k <= k_max:
            t = k * dt
            # Everyone's inbox is taken before anyone steps, so the vehicle order is irrelevant.
            inboxes = {i: bus.deliver(i, t) for i in flyers}
            setpoints = {
                i: f.tick(t, dt, model.position_enu_m(states[i]), inboxes[i], bus)
                for i, f in flyers.items()
            }
            ends = [f.done_s for f in flyers.values()]
            if None not in ends and t >= max(ends) - 1e-9:
                break
            for i in flyers:
                states[i] = model.step(states[i], setpoints[i], dt)
            k += 1
    finally:
        for f in flyers.values():
            f.log.close()
    return FleetRun(
        out_dir=out,
        vehicles=mission.ids,
        sim_time_s=min(k, k_max) * dt,
        wall_time_s=time.perf_counter() - wall0,
        messages_sent=bus.sent,
        messages_lost=bus.lost,
        loss=loss,
        delay_s=delay_s,
        seed=seed,
        keepalives_sent=sum(f.keepalives for f in flyers.values()),
    )
