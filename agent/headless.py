"""Headless fleet: every vehicle's real coordinator and the agent's guidance, an in-memory bus,
a vehicle model, a virtual clock. `cpf simulate` runs it.

One process flies the whole mission as fast as the CPU allows, the way each agent flies it
(`agent.runtime.agent`, with the same pure guidance of `agent.runtime.guidance` and the same
`FlightTuning`):

- from the earliest run-up start (t = −max T_i) every vehicle is at rest at its run-up start
  and hovers there until its own run-up begins (the agent hovers at the run-up point waiting
  for START), then accelerates onto p_d,i(0) + offset_i (`vehicle_run_up`, at
  `run_up_accel_m_s2`; 0 hovers at the staging point until t = 0);
- from t = 0 each control tick t_k = k / rate_hz (one instant for all: an agent ticks at
  t_k + slot·period, its turn of the period, `agent.runtime.clock.slot`, but starts its
  coordinator at t = 0 all the same): every vehicle takes the samples the bus has
  delivered by t_k, steps its `VehicleCoordinator` with its model's position (sending its
  initial sample on the first tick, as the agent does), publishes its event (if any), adds the
  e_PF integral correction (`pf_integral`) to the position setpoint and, once arrived, flies
  the braking along the path's tangent (`arrival_brake`, `braking_tick`); it writes one
  flight-log row with the agent's columns;
- every model is then advanced to t_{k+1} with the setpoint of that tick.

All N vehicles are stepped at once: the coordination law over arrays (`agent.core.fleetcore`),
the guidance over arrays (`agent.headless_guidance`, the agent's `agent.runtime.guidance` on
(N, 3) arrays), and the model over (N, 3) arrays when it says `vectorised` (the point mass; any
other model is stepped vehicle by vehicle). The logs are written when the run ends, with the
flight-log writer's columns and text. `tests/headless_reference.py` flies the same fleet vehicle
by vehicle with the agent's own objects; tests hold the two to the same logs.

A sample published at t_k is delivered to each in-neighbour, lost with probability `loss`
(independently per receiver, seeded: `agent.runtime.membus.Delivery`, the same draws as the
in-memory bus of the in-process fleet), at t_k + delay_s, and never before the next tick;
receivers propagate it from its own time, so delay is compensated. The run ends when the last
vehicle has held `arrival_hold_s` (or its braking, if longer) after its arrival, as the agent
does before landing; every log covers the same ticks. Or it ends at `max_time_factor`·t_f.

Keepalives (each vehicle repeating its last event sample on `agent.core.keepalive`'s
schedule; `keepalive=KEEPALIVE_OFF` sends none) go the same way, with the same draws,
stamped with the sample's own time.

What the agent does and this does not: lifecycle (arm, takeoff, staging, START), safety
limits, MAVLink/MAVSDK and Zenoh, latency extrapolation (here the position is exact at t_k).

Public API:
    InMemoryBus(mission, loss=0.0, delay_s=0.0, seed=0): publish(sample, t_s),
        deliver(vehicle_id, t_s) -> list[Sample], .sent, .lost
    FleetRun (result: out_dir, sim_time_s, wall_time_s, messages (events and keepalives),
        keepalives_sent, ...)
    run_fleet(mission, out_dir, *, loss=0.0, delay_s=0.0, seed=0, model=None, tuning=None,
              max_time_factor=2.0, keepalive=None) -> FleetRun   (None: the mission's)
"""

from __future__ import annotations

import dataclasses
import heapq
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.core.coordination import Sample, Setpoint
from agent.core.fleetcore import FleetParams, FleetState, Received, fleet_start, fleet_step
from agent.core.keepalive import KeepaliveSchedule
from agent.core.npcalls import count_nonzero as _count
from agent.headless_guidance import FleetGuidance, fleet_logs, write_flight_logs
from agent.runtime.config import FlightTuning
from agent.runtime.membus import Delivery
from protocol.mission import Mission
from sim.pointmass import PointMass, VehicleModel


class InMemoryBus:
    """Lossy, delayed delivery of samples to the in-neighbour receivers of their sender."""

    def __init__(
        self, mission: Mission, loss: float = 0.0, delay_s: float = 0.0, seed: int = 0
    ) -> None:
        self.delivery = Delivery(loss, delay_s, seed)
        self.loss, self.delay_s = loss, delay_s
        self._receivers = {j: mission.out_neighbours(j) for j in mission.ids}
        self._queues: dict[int, list[tuple[float, int, Sample]]] = {i: [] for i in mission.ids}
        self._order = 0
        self.sent = 0
        self.lost = 0

    def publish(self, sample: Sample, t_s: float) -> None:
        self.sent += 1
        for i in self._receivers[sample.vehicle_id]:
            if not self.delivery.keep():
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
    out_dir: Path | None
    vehicles: tuple[int, ...]
    sim_time_s: float  # mission time flown from t = 0 (the run-up before it not counted)
    wall_time_s: float
    messages_sent: int  # every publication: initial, events and keepalives
    messages_lost: int
    loss: float
    delay_s: float
    seed: int
    logs: dict | None = None  # {id: FlightLog} when asked for (run_fleet(keep_logs=True))
    keepalives_sent: int = 0  # of messages_sent


class FleetBus:
    """`InMemoryBus` for the vectorised fleet: the same deliveries, losses and random draws
    (one per receiver, in publication order, only when `loss` > 0), over edge arrays."""

    def __init__(self, params: FleetParams, loss: float = 0.0, delay_s: float = 0.0,
                 seed: int = 0) -> None:  # fmt: skip
        self.delivery = Delivery(loss, delay_s, seed)  # checks loss and delay, draws if lossy
        self.params, self.loss, self.delay_s = params, loss, delay_s
        self._out = [np.flatnonzero(params.send == j) for j in range(params.n)]
        self._routes: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # senders -> (edges, which)
        self._queue: deque = deque()  # batches in delivery order (the delay is constant)
        self.sent = 0
        self.lost = 0

    def publish(self, sender, seq, t_s: float, gamma, gamma_dot, stamp_s=None) -> None:
        """Samples of `sender` (indices, in publication order) published at `t_s`, stamped
        `t_s` or, given, `stamp_s` (their own times: keepalives repeat older samples)."""
        sender = np.asarray(sender, dtype=int)
        if sender.size == 0:
            return
        self.sent += int(sender.size)
        key = tuple(sender.tolist())
        if key not in self._routes:  # a fleet has few sets of senders: route each once
            counts = np.array([self._out[j].size for j in sender])
            route = (np.concatenate([self._out[j] for j in sender]),
                     np.repeat(np.arange(sender.size), counts))
            for a in route:
                a.flags.writeable = False  # shared by every publication of these senders
            self._routes[key] = route
        edges, which = self._routes[key]
        if edges.size == 0:
            return
        if self.loss:  # without loss every copy arrives: no mask
            kept = self.delivery.kept(edges.size)
            self.lost += int(edges.size - kept.sum())
            edges, which = edges[kept], which[kept]
        stamp = np.full(edges.size, float(t_s)) if stamp_s is None else np.asarray(stamp_s)[which]
        fields = (np.asarray(seq)[which], stamp,
                  np.asarray(gamma)[which], np.asarray(gamma_dot)[which])  # fmt: skip
        self._queue.append((t_s + self.delay_s, edges, fields))

    def deliver(self, t_s: float) -> Received | None:
        got = []
        while self._queue and self._queue[0][0] <= t_s + 1e-12:
            got.append(self._queue.popleft())
        if not got:
            return None
        if len(got) == 1:  # one publication's batch (the usual delivery): its arrays as they are
            edge, cols = got[0][1], list(got[0][2])
        else:
            edge = np.concatenate([g[1] for g in got])
            cols = [np.concatenate([g[2][c] for g in got]) for c in range(4)]
        return Received(edge, cols[0].astype(int, copy=False), cols[1], cols[2], cols[3])


class _Models:
    """The model's state of every vehicle: one (N, 3) state if the model is vectorised."""

    def __init__(self, model: VehicleModel, start_enu_m: np.ndarray) -> None:
        self.model = model
        self.vectorised = bool(getattr(model, "vectorised", False))
        self._step = getattr(model, "step_arrays", None)  # the setpoint as three arrays
        zero = np.zeros_like(start_enu_m)
        if self.vectorised:
            self.states = model.initial_state(start_enu_m, zero)
        else:
            self.states = [
                model.initial_state(p, z) for p, z in zip(start_enu_m, zero, strict=True)
            ]

    def position_enu_m(self) -> np.ndarray:
        if self.vectorised:
            return np.asarray(self.model.position_enu_m(self.states))
        return np.array([self.model.position_enu_m(s) for s in self.states])

    def step(self, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, dt_s: float) -> None:
        if self.vectorised:
            self.states = self._step(self.states, pos, vel, acc, dt_s) if self._step \
                else self.model.step(self.states, Setpoint(pos, vel, acc), dt_s)  # fmt: skip
            return
        self.states = [self.model.step(s, Setpoint(pos[n], vel[n], acc[n]), dt_s)
                       for n, s in enumerate(self.states)]  # fmt: skip


def run_fleet(
    mission: Mission,
    out_dir: str | Path | None,
    *,
    loss: float = 0.0,
    delay_s: float = 0.0,
    seed: int = 0,
    model: VehicleModel | None = None,
    tuning: FlightTuning | None = None,
    max_time_factor: float = 2.0,
    keep_logs: bool = False,
    keepalive: KeepaliveSchedule | None = None,
) -> FleetRun:
    """Fly `mission` headless and write flight-<id>.csv for every vehicle into `out_dir`
    (`out_dir` None: write nothing; `keep_logs`: the logs in memory in `FleetRun.logs`)."""
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    (run,) = run_batch([mission], [(loss, delay_s, seed)], model=model, tuning=tuning,
                       max_time_factor=max_time_factor, out_dirs=[out],
                       keepalives=[keepalive])  # fmt: skip
    return run if keep_logs else dataclasses.replace(run, logs=None)


def run_batch(
    missions: list[Mission],
    buses: list[tuple[float, float, int]],
    *,
    model: VehicleModel | None = None,
    tuning: FlightTuning | None = None,
    max_time_factor: float = 2.0,
    out_dirs: list[Path | None] | None = None,
    keepalives: Sequence[KeepaliveSchedule | None] | None = None,
) -> list[FleetRun]:
    """Fly independent fleets of one mission geometry (the same paths, pace and t_f; gains,
    thresholds, trigger kinds and offsets may differ) as one vectorised fleet, each with its
    own bus (loss, delay_s, seed) and its own end; each run exactly as alone. The logs of run
    r are kept in memory and, if `out_dirs[r]`, written there; wall_time_s is the batch's
    wall time shared out evenly. `keepalives`: each run's schedule (None: its mission's)."""
    wall0 = time.perf_counter()
    tuning = tuning or FlightTuning()
    kas = keepalives or [None] * len(missions)
    fleets = [FleetParams.from_mission(m, ka) for m, ka in zip(missions, kas, strict=True)]
    params = fleets[0] if len(fleets) == 1 else FleetParams.batch(fleets)
    nets = [FleetBus(f, *b) for f, b in zip(fleets, buses, strict=True)]
    edge0 = np.cumsum([0] + [f.recv.size for f in fleets])
    dt = 1.0 / missions[0].rate_hz
    guide = FleetGuidance(missions, params, tuning, dt)
    models = _Models(model or PointMass(), guide.run_up_start_enu_m)
    k = -int(round(float(guide.run_up_s.max()) / dt))
    k_max = int(np.ceil(max_time_factor * missions[0].duration_s / dt))
    ends: list[int | None] = [None] * len(missions)
    if k < 0:  # hover at the run-up start, then the run-up (no log rows, as the agent)
        ups = guide.run_ups(np.arange(k, 0) * dt)  # each k·dt, as the loop below computes t
        for sp_up in zip(*ups, strict=True):
            models.step(*sp_up, dt)
        k = 0
    state: FleetState | None = None
    while k <= k_max:
        t = k * dt
        if len(nets) == 1:  # before anyone steps
            inbox = nets[0].deliver(t)
        else:
            got = [(r, net.deliver(t)) for r, net in enumerate(nets)]
            inbox = _merge([(rx, edge0[r]) for r, rx in got if rx is not None])
        first = state is None
        if state is None:
            state = fleet_start(params, t)
        pos = models.position_enu_m()
        state, tick = fleet_step(params, state, t, pos, inbox)
        if first or tick.fired or tick.sent_keepalive:
            for r, (net, sl) in enumerate(zip(nets, guide.runs, strict=True)):
                if ends[r] is None:  # a run that has ended (its last row written) sends no more
                    _publish(net, tick, state, sl, t, first, fleets[r])
        sp = guide.tick(tick, pos, inbox, first, dt)
        if guide.any_done(t):
            for r, done in enumerate(guide.done(t)):
                if done and ends[r] is None:
                    ends[r] = k
            if None not in ends:
                break
        models.step(*sp, dt)
        k += 1
    mats, hats = guide.table()  # the rows (the flight's; not yet each vehicle's log)
    wall = (time.perf_counter() - wall0) / len(missions)
    out = []
    for r, m in enumerate(missions):
        end_r = ends[r]
        end = k_max if end_r is None else end_r
        sl, es = guide.runs[r], slice(int(edge0[r]), int(edge0[r + 1]))
        logs = fleet_logs(m, fleets[r], mats[: end + 1, sl], hats[: end + 1, es])
        out_dir = out_dirs[r] if out_dirs else None
        if out_dir is not None:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            write_flight_logs(Path(out_dir), logs)
        out.append(FleetRun(out_dir, m.ids, end * dt, wall,
                            nets[r].sent, nets[r].lost, *buses[r], logs,
                            int(guide.keepalives[sl].sum())))  # fmt: skip
    return out


def _merge(parts: list[tuple[Received, int]]) -> Received | None:
    if not parts:
        return None
    if len(parts) == 1 and parts[0][1] == 0:
        return parts[0][0]
    cols = [np.concatenate([getattr(rx, f) + (o if f == "edge" else 0) for rx, o in parts])
            for f in ("edge", "seq", "t_s", "gamma", "gamma_dot")]  # fmt: skip
    return Received(*cols)


def _publish(net: FleetBus, tick, state, sl: slice, t: float, first: bool,
             fleet: FleetParams) -> None:  # fmt: skip
    """Fleet `sl`'s transmissions of this tick: on the first, each vehicle's initial sample
    and then its event, in id order; afterwards its event or its keepalive (never both), in id
    order: a keepalive is the vehicle's last event sample (`state.own_*`) with its own seq."""
    fire = tick.fire[sl]
    if first:
        n = np.arange(fire.size)
        who = np.repeat(n, 1 + fire.astype(int))
        seq = np.concatenate([[0, 1] if f else [0] for f in fire]).astype(int)
        g = np.where(seq == 0, fleet.gamma0, tick.gamma[sl][who])
        gd = np.where(seq == 0, fleet.gamma_dot0, tick.gamma_dot[sl][who])
        net.publish(who, seq, t, g, gd)
        return
    ka = tick.keepalive[sl]
    if not _count(ka):
        if _count(fire):
            who = np.flatnonzero(fire)
            net.publish(who, tick.seq[sl][who], t, tick.gamma[sl][who], tick.gamma_dot[sl][who])
        return
    who = np.flatnonzero(fire | ka)
    seq = np.where(fire, tick.seq[sl], state.ka_seq[sl])[who]
    net.publish(who, seq, t, state.own_gamma[sl][who], state.own_gamma_dot[sl][who],
                state.own_t_s[sl][who])  # fmt: skip
