"""Headless fleet harness: every vehicle's real coordinator, an in-memory bus, a virtual clock.

One process flies the whole mission as fast as the CPU allows. Each control tick at
t_k = k / rate_hz: every vehicle takes the samples the bus has delivered by t_k, steps its
`agent.core.coordination.VehicleCoordinator` with its model's position, publishes its event
(if any) and writes one flight-log row; then every vehicle model is advanced to t_{k+1} with
the setpoint of that tick. A sample published at t_k is delivered to each in-neighbour, lost
with probability `loss` (independently per receiver, seeded), at t_k + delay_s, and never
before the next tick; receivers propagate it from its own time, so delay is compensated.
Vehicles start at p_d,i(0) + initial_offset_i, at rest or (default) at the desired velocity.
The run ends `hold_s` after the last arrival, or at `max_time_factor`·t_f.

Public API:
    InMemoryBus(mission, loss=0.0, delay_s=0.0, seed=0): publish(sample, t_s),
        deliver(vehicle_id, t_s) -> list[Sample], .sent, .lost
    FleetRun (result: out_dir, sim_time_s, wall_time_s, messages per vehicle, ...)
    run_fleet(mission, out_dir, *, loss=0.0, delay_s=0.0, seed=0, model=None,
              start_moving=True, hold_s=1.0, max_time_factor=2.0) -> FleetRun
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.core.coordination import Sample, VehicleCoordinator
from agent.flightlog import FlightLogWriter, log_path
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
    sim_time_s: float
    wall_time_s: float
    messages_sent: int
    messages_lost: int
    loss: float
    delay_s: float
    seed: int


def run_fleet(
    mission: Mission,
    out_dir: str | Path,
    *,
    loss: float = 0.0,
    delay_s: float = 0.0,
    seed: int = 0,
    model: VehicleModel | None = None,
    start_moving: bool = True,
    hold_s: float = 1.0,
    max_time_factor: float = 2.0,
) -> FleetRun:
    """Fly `mission` headless and write flight-<id>.csv for every vehicle into `out_dir`."""
    wall0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model or PointMass()
    bus = InMemoryBus(mission, loss, delay_s, seed)
    dt = 1.0 / mission.rate_hz
    coords = {i: VehicleCoordinator(mission, i) for i in mission.ids}
    states = {}
    logs = {}
    for i, c in coords.items():
        traj = c.params.trajectory
        pos0 = traj.position(0.0) + np.array(mission.vehicle(i).initial_offset_enu_m)
        vel0 = traj.velocity(0.0) * c.params.gamma_dot0 if start_moving else np.zeros(3)
        states[i] = model.initial_state(pos0, vel0)
        logs[i] = FlightLogWriter(
            log_path(out, i), c.params.neighbours, ("rx_messages",)
        )
    rx = dict.fromkeys(coords, 0)
    try:
        for c in coords.values():
            bus.publish(c.start(0.0), 0.0)
        k, last_arrival = 0, None
        k_max = int(np.ceil(max_time_factor * mission.duration_s / dt))
        while k <= k_max:
            t = k * dt
            ticks = {}
            # Everyone's inbox is taken before anyone steps, so the vehicle order is irrelevant.
            inboxes = {i: bus.deliver(i, t) for i in coords}
            for i, c in coords.items():
                inbox = inboxes[i]
                rx[i] += len(inbox)
                pos = model.position_enu_m(states[i])
                tick = c.step(t, pos, inbox)
                sent = k == 0 or tick.event is not None
                if tick.event is not None:
                    bus.publish(tick.event, t)
                logs[i].write_tick(tick, pos, sent, {"rx_messages": rx[i]})
                ticks[i] = tick
            if last_arrival is None and all(tk.arrived for tk in ticks.values()):
                last_arrival = t
            if last_arrival is not None and t >= last_arrival + hold_s - 1e-9:
                break
            for i in coords:
                states[i] = model.step(states[i], ticks[i].setpoint, dt)
            k += 1
    finally:
        for w in logs.values():
            w.close()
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
