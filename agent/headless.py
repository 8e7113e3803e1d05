"""Headless fleet: every vehicle's real coordinator and the agent's guidance, an in-memory bus,
a vehicle model, a virtual clock. `cpf simulate` runs it.

One process flies the whole mission as fast as the CPU allows, the way each agent flies it
(`agent.runtime.agent`, with the same pure guidance of `agent.runtime.guidance` and the same
`FlightTuning`):

- from the earliest run-up start (t = −max T_i) every vehicle is at rest at its run-up start
  and hovers there until its own run-up begins (the agent hovers at the run-up point waiting
  for START), then accelerates onto p_d,i(0) + offset_i (`vehicle_run_up`, at
  `run_up_accel_m_s2`; 0 hovers at the staging point until t = 0);
- from t = 0 each control tick t_k = k / rate_hz: every vehicle takes the samples the bus has
  delivered by t_k, steps its `VehicleCoordinator` with its model's position (sending its
  initial sample on the first tick, as the agent does), publishes its event (if any), adds the
  e_PF integral correction (`pf_integral`) to the position setpoint and, once arrived, flies
  the braking along the path's tangent (`arrival_brake`, `braking_tick`); it writes one
  flight-log row with the agent's columns;
- every model is then advanced to t_{k+1} with the setpoint of that tick.

A sample published at t_k is delivered to each in-neighbour, lost with probability `loss`
(independently per receiver, seeded), at t_k + delay_s, and never before the next tick;
receivers propagate it from its own time, so delay is compensated. The run ends when the last
vehicle has held `arrival_hold_s` (or its braking, if longer) after its arrival, as the agent
does before landing; every log covers the same ticks. Or it ends at `max_time_factor`·t_f.

What the agent does and this does not: lifecycle (arm, takeoff, staging, START), safety
limits, MAVLink/MAVSDK and Zenoh, latency extrapolation (here the position is exact at t_k).

Public API:
    InMemoryBus(mission, loss=0.0, delay_s=0.0, seed=0): publish(sample, t_s),
        deliver(vehicle_id, t_s) -> list[Sample], .sent, .lost
    FleetRun (result: out_dir, sim_time_s, wall_time_s, messages per vehicle, ...)
    run_fleet(mission, out_dir, *, loss=0.0, delay_s=0.0, seed=0, model=None, tuning=None,
              max_time_factor=2.0) -> FleetRun
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.core.coordination import Sample, Setpoint, VehicleCoordinator
from agent.flightlog import FlightLogWriter, log_path
from agent.runtime.agent import EXTRA_COLUMNS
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


class InMemoryBus:
    """Lossy, delayed delivery of samples to the in-neighbour receivers of their sender."""

    def __init__(
        self, mission: Mission, loss: float = 0.0, delay_s: float = 0.0, seed: int = 0
    ) -> None:
        if not 0.0 <= loss <= 1.0:
            raise ValueError("loss must be within [0, 1]")
        if delay_s < 0.0:
            raise ValueError("delay_s must not be negative")
        self.loss, self.delay_s = loss, delay_s
        self._rng = np.random.default_rng(seed)
        self._receivers = {j: mission.out_neighbours(j) for j in mission.ids}
        self._queues: dict[int, list[tuple[float, int, Sample]]] = {i: [] for i in mission.ids}
        self._order = 0
        self.sent = 0
        self.lost = 0

    def publish(self, sample: Sample, t_s: float) -> None:
        self.sent += 1
        for i in self._receivers[sample.vehicle_id]:
            if self.loss and self._rng.random() < self.loss:
                self.lost += 1
                continue
            self._order += 1
            heapq.heappush(self._queues[i], (t_s + self.delay_s, self._order, sample))

    def deliver(self, vehicle_id: int, t_s: float) -> list[Sample]:
        q, out = self._queues[vehicle_id], []
        while q and q[0][0] <= t_s + 1e-12:
            out.append(heapq.heappop(q)[2])
        return out


@dataclass(frozen=True)
class FleetRun:
    out_dir: Path
    vehicles: tuple[int, ...]
    sim_time_s: float  # mission time flown from t = 0 (the run-up before it not counted)
    wall_time_s: float
    messages_sent: int
    messages_lost: int
    loss: float
    delay_s: float
    seed: int


class _Flyer:
    """One vehicle as its agent flies it from t = 0: coordinator, e_PF integral, braking."""

    def __init__(self, mission: Mission, vid: int, tuning: FlightTuning, path: Path) -> None:
        self.coord = VehicleCoordinator(mission, vid)
        self.envelope = mission.envelope
        self.tuning = tuning
        self.correction = np.zeros(3)
        self.gamma_dot = 0.0  # the agent's γ̇ before the tick (its brake's pace)
        self.brake = None
        self.brake_t0_s = 0.0
        self.arrived_s: float | None = None
        self.rx = 0
        self.tx = 0
        self.setpoints = 0
        self.started = False
        self.log = FlightLogWriter(path, self.coord.params.neighbours, EXTRA_COLUMNS)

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
            },
        )
        sp = tick.setpoint
        return Setpoint(sp.pos_enu_m + correction, sp.vel_enu_m_s, sp.acc_enu_m_s2)


def run_fleet(
    mission: Mission,
    out_dir: str | Path,
    *,
    loss: float = 0.0,
    delay_s: float = 0.0,
    seed: int = 0,
    model: VehicleModel | None = None,
    tuning: FlightTuning | None = None,
    max_time_factor: float = 2.0,
) -> FleetRun:
    """Fly `mission` headless and write flight-<id>.csv for every vehicle into `out_dir`."""
    wall0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model or PointMass()
    tuning = tuning or FlightTuning()
    bus = InMemoryBus(mission, loss, delay_s, seed)
    dt = 1.0 / mission.rate_hz
    flyers = {i: _Flyer(mission, i, tuning, log_path(out, i)) for i in mission.ids}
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
    )
