"""The coordination law of `agent.core.coordination`, vectorised over the N vehicles of a fleet.

Same law, same estimator, same trigger, same clamping at t_f, same believability checks and the
same order of floating-point operations as `coordinator_step` (which stays the per-vehicle
reference the agent flies, on floats): one tick of all N vehicles at a common mission time is a
handful of numpy operations over (N,) and (N, 3) arrays instead of N Python calls. The closed
form of the pace propagation is `agent.core.pace._segment_step`, given arrays (its flat-segment
form inside one flat segment: `agent.core.fleetlanes`). A property test holds both to 1e-12 on
random missions (tests/test_fleetcore.py).

Vehicles are indexed 0..N−1 in `params.ids` order. The communication digraph is a list of E
edges e = (recv[e] ← send[e]), grouped by receiver in id order and, per receiver, in the order
of its `in_neighbours` (so the coupling sum adds in the scalar reference's order); each edge
holds the latest sample its receiver has of its sender. Received samples arrive as `Received`
arrays addressed to edges (routing a sample to the edges of its sender's out-neighbours is the
bus's business); malformed tuples and strangers are the wire's and the scalar receiver's
business, not this one's. Each tick may also repeat a vehicle's last event sample as a
keepalive (`agent.core.keepalive`, the same schedule `coordinator_step` applies): `FleetTick.
keepalive` says who, with (ka_seq, own_t_s, own_gamma, own_gamma_dot) of the new state.

Public API (pure):
    FleetParams.from_mission(mission, keepalive=None)   (None: the mission's schedule)
    fleet_start(params, t_s) -> FleetState        (every vehicle's initial transmission is seq 0)
    fleet_step(params, state, t_s, pos_enu_m (N, 3), received: Received | None, lost=None)
        -> (FleetState, FleetTick)     lost: (E,) bool, edges whose sender the receiver holds
        lost (`coordinator_step`'s `lost`): out of the consensus, γ̂ NaN
    propagate_many (agent.core.pacelanes): pace.propagate over arrays
    BezierStack (agent.core.bezierstack): the N trajectories evaluated at once
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from agent.core.bezierstack import BezierStack
from agent.core.coordination import threshold, vehicle_trajectory
from agent.core.fleetconsts import Consts, fleet_consts
from agent.core.fleetlanes import Lanes, propagate_fixed, propagate_lanes
from agent.core.fleetreceive import receive
from agent.core.keepalive import DEFAULT_KEEPALIVE, KeepaliveSchedule, schedule_for
from agent.core.npcalls import count_nonzero, einsum
from agent.core.pace import PaceSchedule
from agent.core.pacelanes import propagate_many as propagate_many  # re-exported (Public API)
from protocol.mission import Gains, Mission, Trigger


@dataclass(frozen=True)
class FleetParams:
    ids: tuple[int, ...]
    recv: np.ndarray  # (E,) receiver index of each edge
    send: np.ndarray  # (E,) sender index of each edge
    gains: Gains
    trigger: Trigger
    pace: PaceSchedule
    t_f_s: float
    trajectories: BezierStack
    gamma0: float = 0.0
    gamma_dot0: float = 1.0
    # Several missions' fleets flown as one (FleetParams.batch): per-vehicle gains a, b, k_pf,
    # eta, thresholds c1, c2, c3 and periodic flags, (N,) each; None: the mission's, uniform.
    per_vehicle: tuple[np.ndarray, ...] | None = None
    keepalive: KeepaliveSchedule = DEFAULT_KEEPALIVE  # per-vehicle arrays in a mixed batch
    period_s: float | None = None  # the ticks k·period_s (the lanes' look-ahead); None: any

    @classmethod
    def batch(cls, fleets: list[FleetParams]) -> FleetParams:
        """Independent fleets of one mission geometry (same pace and t_f), side by side: the
        vehicles of fleet r follow those of fleet r − 1, no edges between fleets."""
        first = fleets[0]
        if any(f.pace is not first.pace and (f.pace.initial, f.pace.steps, f.pace.ramp_per_s2)
               != (first.pace.initial, first.pace.steps, first.pace.ramp_per_s2)
               or f.t_f_s != first.t_f_s for f in fleets):  # fmt: skip
            raise ValueError("a batch of fleets needs one pace schedule and one t_f")
        offs = np.cumsum([0] + [f.n for f in fleets])
        cols = []
        for f in fleets:
            g, t = f.gains, f.trigger
            vals = (g.a, g.b, g.k_pf, g.eta, t.c1, t.c2, t.c3, t.kind == "periodic")
            cols.append([np.full(f.n, v) for v in vals])
        per = tuple(np.concatenate([c[k] for c in cols]) for k in range(8))
        trajs = [b for f in fleets for b in f.trajectories.trajectories]
        ka = first.keepalive
        if any(f.keepalive != ka for f in fleets):
            ka = KeepaliveSchedule(*(np.concatenate([np.full(f.n, getattr(f.keepalive, k.name))
                                                     for f in fleets])
                                     for k in dataclasses.fields(KeepaliveSchedule)))  # fmt: skip
        return cls(tuple(range(int(offs[-1]))),
                   np.concatenate([f.recv + o for f, o in zip(fleets, offs, strict=False)]),
                   np.concatenate([f.send + o for f, o in zip(fleets, offs, strict=False)]),
                   first.gains, first.trigger, first.pace, first.t_f_s, BezierStack(trajs),
                   first.gamma0, first.gamma_dot0, per, ka, first.period_s)  # fmt: skip

    @classmethod
    def from_mission(
        cls, mission: Mission, keepalive: KeepaliveSchedule | None = None
    ) -> FleetParams:
        keepalive = schedule_for(mission.trigger) if keepalive is None else keepalive
        pace = PaceSchedule.from_spec(mission.pace)
        ids = mission.ids
        index = {vid: n for n, vid in enumerate(ids)}
        edges = [(index[i], index[j]) for i in ids for j in mission.in_neighbours(i)]
        recv = np.array([e[0] for e in edges], dtype=int)
        send = np.array([e[1] for e in edges], dtype=int)
        return cls(ids, recv, send, mission.gains, mission.trigger, pace, mission.duration_s,
                   BezierStack([vehicle_trajectory(mission, i) for i in ids]),
                   0.0, pace.rate(0.0), None, keepalive, 1.0 / mission.rate_hz)  # fmt: skip

    @property
    def n(self) -> int:
        return len(self.ids)

    def edges_of_receiver(self, index: int) -> np.ndarray:
        return np.flatnonzero(self.recv == index)

    def __getstate__(self) -> dict:
        """Copied or pickled without `_consts`: its scratch arrays are views of one another,
        which a copy would part (the copy builds its own on first use)."""
        return {k: v for k, v in self.__dict__.items() if k != "_consts"}

    @cached_property
    def _consts(self) -> Consts:
        """The arrays every tick uses, built once (`agent.core.fleetconsts`)."""
        return fleet_consts(self)


@dataclass(frozen=True)
class Received:
    """Samples in delivery order, each addressed to the edge (receiver's slot) it lands in."""

    edge: np.ndarray
    seq: np.ndarray
    t_s: np.ndarray
    gamma: np.ndarray
    gamma_dot: np.ndarray

    def __len__(self) -> int:
        return int(self.edge.size)


class FleetState(NamedTuple):  # a tuple: built every tick, cheaply
    t_s: float
    gamma: np.ndarray
    gamma_dot: np.ndarray
    u: np.ndarray
    arrived: np.ndarray  # bool
    seq: np.ndarray  # int, of the last own transmission
    own_t_s: np.ndarray  # last own transmission (the self-estimator's reset point)
    own_gamma: np.ndarray
    own_gamma_dot: np.ndarray
    held_t_s: np.ndarray  # (E,) latest sample per edge
    held_seq: np.ndarray
    held_gamma: np.ndarray
    held_gamma_dot: np.ndarray
    ignored_stale: np.ndarray  # (N,) cumulative
    ignored_malformed: np.ndarray  # (N,) cumulative: unbelievable
    ka_t_s: np.ndarray  # (N,) of the last keepalive (−inf: none yet)
    ka_seq: np.ndarray  # (N,) int, of the last keepalive
    loss_seen_t_s: np.ndarray  # (N,) when a new sample last showed one had been lost
    misses_seen: np.ndarray  # (N,) int, cumulative
    ka_check_t_s: float  # no keepalive is due before this (KeepaliveSchedule.earliest_due_t_s)
    # The held samples' and own last transmissions' (γ, γ̇, t) side by side, the propagation's
    # fixed lanes (agent.core.fleetlanes); None: to be gathered from the fields above.
    lanes: Lanes | None = None


class FleetTick(NamedTuple):
    t_s: float
    gamma: np.ndarray
    gamma_dot: np.ndarray
    gamma_ddot: np.ndarray
    gamma_dot_d: float
    alpha: np.ndarray
    e_pf_enu_m: np.ndarray  # (N, 3)
    e_pf_m: np.ndarray
    h: float | np.ndarray  # (N,) in a batch of fleets
    self_error: np.ndarray
    fire: np.ndarray  # bool: publish (seq, t_s, gamma, gamma_dot) now
    seq: np.ndarray
    sp_pos_enu_m: np.ndarray  # (N, 3)
    sp_vel_enu_m_s: np.ndarray
    sp_acc_enu_m_s2: np.ndarray
    gamma_hat: np.ndarray  # (E,) estimate of each edge's sender by its receiver
    gamma_dot_hat: np.ndarray
    arrived: np.ndarray
    ignored_stale: np.ndarray
    ignored_malformed: np.ndarray
    keepalive: np.ndarray  # bool: repeat (ka_seq, own_t_s, own_gamma, own_gamma_dot) now
    misses_seen: np.ndarray
    # The three flags' any(), computed once by fleet_step (no defaults: a tick is made only
    # there, and a default False would contradict its arrays).
    fired: bool  # fire.any()
    sent_keepalive: bool  # keepalive.any()
    any_arrived: bool  # arrived.any()


def fleet_start(params: FleetParams, t_s: float) -> FleetState:
    """Initial state (γ0, γ̇0) of every vehicle; each sends (seq 0, t_s, γ0, γ̇0) now."""
    n, e = params.n, params.recv.size
    full = np.full
    return FleetState(
        float(t_s), full(n, params.gamma0), full(n, params.gamma_dot0), np.zeros(n),
        np.zeros(n, bool), np.zeros(n, int), full(n, float(t_s)), full(n, params.gamma0),
        full(n, params.gamma_dot0), np.zeros(e), full(e, -1), full(e, params.gamma0),
        full(e, params.gamma_dot0), np.zeros(n, int), np.zeros(n, int), full(n, -math.inf),
        full(n, -1), full(n, -math.inf), np.zeros(n, int), -math.inf,
    )  # fmt: skip


_tuple = tuple.__new__


def _any(flags: np.ndarray) -> bool:
    """flags.any() at a tenth of its cost (0.1-0.2 µs; `True in flags.tolist()` is as fast on
    5 flags but 2.4 µs on 150, a 50-vehicle fleet's lanes)."""
    return bool(count_nonzero(flags))


def _clamped(params: FleetParams, g: np.ndarray, gd: np.ndarray):
    t_f = params._consts.t_f_s
    done = g >= t_f
    if not _any(done):  # np.where would copy them unchanged
        return g, gd
    return np.where(done, t_f, g), np.where(done, 0.0, gd)


def fleet_step(
    params: FleetParams,
    state: FleetState,
    t_s: float,
    pos_enu_m: np.ndarray,
    received: Received | None = None,
    lost: np.ndarray | None = None,
) -> tuple[FleetState, FleetTick]:
    """Advance every vehicle to mission time `t_s` (≥ the previous tick), at `pos_enu_m`."""
    t_s = float(t_s)
    if t_s < state.t_s:
        raise ValueError(f"coordinator time went backwards: {t_s} < {state.t_s}")
    consts = params._consts
    t_f = consts.t_f_s
    b, k_pf, eta = consts.b, consts.k_pf, consts.eta  # 0-d, or (N,) per vehicle
    if received is None:  # the common tick
        held, stale, bad = list(state[9:13]), state.ignored_stale, state.ignored_malformed
    else:
        held, stale, bad = receive(params, state, received, t_s)
    # Every vehicle arrived (for good): γ = t_f, γ̇ = u = γ̈ = 0 and zero velocity and
    # acceleration setpoints, the values the arrived branches below would give, made once.
    n, e = params.n, params.recv.size
    all_arrived = count_nonzero(state.arrived) == n
    # One propagation for all: own (γ, γ̇) under the held u (unless all_arrived), each held sample
    # and each own last transmission (the self-estimator), each from its own time to t_s.
    g, gd, x, v, lanes, at_t_f = propagate_lanes(
        params, state, state.lanes if held[0] is state.held_t_s else None, held, t_s,
        not all_arrived)  # fmt: skip
    reached = consts.no if all_arrived else g >= t_f  # (not asked when all_arrived)
    if all_arrived:
        arrived, some, (gamma, gamma_dot, zero3) = state.arrived, True, consts.all_arrived
        x, v = _clamped(params, x, v)
    elif _any(state.arrived) or _any(reached) or (_any(x >= t_f) if at_t_f is None else at_t_f):
        arrived = state.arrived | reached
        some = _any(arrived)
        gamma = np.where(arrived, t_f, g) if some else g
        gamma_dot = np.where(arrived, 0.0, gd) if some else gd
        x, v = _clamped(params, x, v)
    else:
        arrived, some, gamma, gamma_dot = state.arrived, False, g, gd
    gh, gdh = x[:e], v[:e]
    if consts.h is not None:
        h = consts.h
    elif params.per_vehicle is None:
        h = threshold(params.trigger, t_s)
    else:
        periodic = params.per_vehicle[7]
        triples, which = consts.h_runs  # (`agent.core.fleetconsts`: math.exp, as alone)
        h = np.array([c1 + c2 * math.exp(-c3 * t_s) for c1, c2, c3 in triples])[which]
    loss_seen, misses, seen = state.loss_seen_t_s, state.misses_seen, False
    if held[0] is not state.held_t_s:  # something was received: did an estimate jump?
        ch = np.flatnonzero((held[0] != state.held_t_s) | (held[1] != state.held_seq))
        if ch.size:
            rc = params.recv[ch]
            xo, vo = propagate_fixed(params, b if np.ndim(b) == 0 else np.asarray(b)[rc],
                                     state.held_gamma[ch], state.held_gamma_dot[ch],
                                     state.held_t_s[ch], t_s)  # fmt: skip
            jump = np.abs(gh[ch] - _clamped(params, xo, vo)[0])
            miss = params.keepalive.missed(jump, h if np.ndim(h) == 0 else np.asarray(h)[rc], rc)
            if _any(miss):
                loss_seen, misses = loss_seen.copy(), misses + np.bincount(rc[miss], minlength=n)
                loss_seen[rc[miss]] = t_s
                seen = True
    if lost is not None:
        gh, gdh = np.where(lost, math.nan, gh), np.where(lost, math.nan, gdh)

    pd, pd_dot, pd_ddot, chain = params.trajectories.all_chain(gamma)
    # ṗ, e_PF side by side (new each tick: e_PF stays in the tick), their dot products one
    # einsum (into scratch), the norms one sqrt; e_PF as np.asarray(pos, float) - pd for float64
    # or narrower positions.
    both = np.empty((2, *pd.shape))
    both[0] = pd_dot
    e_pf = np.subtract(pos_enu_m, pd, both[1])
    dots, diagonal, cross = consts.dots
    einsum("knd,jnd->kjn", both, both, out=dots)  # (einsum sums each one as "nd,nd->n" does)
    norms = np.sqrt(diagonal)
    speed, e_pf_m = norms[0], norms[1]
    alpha = k_pf * cross / (speed + eta)
    # Each edge's γ_i − γ̂ (x[:e]: the held γ̂) and each vehicle's γ − γ̂_self (x[e:]; the
    # self error |γ − γ̂_self| is |γ̂_self − γ| exactly): one gather, one subtraction.
    gaps = gamma[consts.ext] - x
    gamma_dot_d = params.pace.rate(t_s)
    if all_arrived:
        u = gamma_ddot = gamma_dot
    else:
        diff = gaps[:e]
        if lost is not None:  # + 0.0 for a lost edge: the scalar sum without its term, exactly
            diff = np.where(lost, 0.0, diff)
        u = consts.neg_a * np.bincount(params.recv, diff, n) + alpha  # (weights, minlength)
        # γ̇_d as a 0-d array, made once per value; a zero stays the float it is (−0.0 and
        # 0.0 are one key, and the sign of γ̇ − γ̇_d would follow the first one memoised)
        rate = consts.rates.get(gamma_dot_d) if gamma_dot_d else gamma_dot_d
        if rate is None:
            if len(consts.rates) >= 256:  # a ramp's many rates (a NaN is never found again)
                consts.rates.clear()
            rate = consts.rates[gamma_dot_d] = np.array(gamma_dot_d)
        gamma_ddot = consts.neg_b * (gamma_dot - rate) + u
        if some:
            u, gamma_ddot = np.where(arrived, 0.0, u), np.where(arrived, 0.0, gamma_ddot)

    self_error = np.abs(gaps[e:])
    if params.per_vehicle is not None:
        fire = np.where(periodic, t_s > state.own_t_s, self_error > h)
    elif params.trigger.kind == "periodic":
        fire = t_s > state.own_t_s
    else:
        fire = self_error > (h if consts.h_0d is None else consts.h_0d)
    fired = _any(fire)
    if not fired:  # the shared all-False (ticks that share their flags are logged at once)
        fire = consts.no
    seq = state.seq + fire if fired else state.seq
    own = (np.where(fire, t_s, state.own_t_s), np.where(fire, gamma, state.own_gamma),
           np.where(fire, gamma_dot, state.own_gamma_dot)) if fired else state[6:9]  # fmt: skip
    # Keepalives: the schedule is asked only from the earliest time one can be due (what it
    # would answer before is False), found again whenever its arguments change.
    ka, ka_t, ka_seq, ka_check = consts.no, state.ka_t_s, state.ka_seq, state.ka_check_t_s
    sent_ka = False
    if t_s >= ka_check - 2e-9 or seen:  # a loss seen now may make one due at once
        ka = params.keepalive.due(t_s, state.own_t_s, state.ka_t_s, loss_seen) & ~fire
        sent_ka = _any(ka)
        if sent_ka:
            ka_t, ka_seq = np.where(ka, t_s, state.ka_t_s), state.ka_seq + ka
    if fired or sent_ka or seen or ka_check == -math.inf:
        ka_check = float(params.keepalive.earliest_due_t_s(t_s, own[0], ka_t, loss_seen).min())
    if all_arrived:
        vel = acc = zero3
    elif chain is not None:  # [ṗ, p̈, ṗ]·[γ̇, γ̇², γ̈] in one product (scratch multipliers)
        g0, g1, g2, col = consts.chain
        g0[...], g2[...] = gamma_dot, gamma_ddot
        np.multiply(gamma_dot, gamma_dot, g1)  # γ̇² as γ̇**2 does
        prod = chain * col
        vel, acc = prod[0], prod[1] + prod[2]
    else:
        gd_col = gamma_dot[:, None]
        vel = pd_dot * gd_col
        acc = pd_ddot * (gd_col * gd_col) + pd_dot * gamma_ddot[:, None]  # γ̇² as γ̇**2 does
    if some and not all_arrived:
        keep = arrived[:, None]
        vel, acc = np.where(keep, 0.0, vel), np.where(keep, 0.0, acc)
    # Both tuples made as tuple.__new__ makes them (a NamedTuple's __new__ is one more call).
    new_state = _tuple(FleetState, (
        t_s, gamma, gamma_dot, u, arrived, seq,
        *own, *held, stale, bad, ka_t, ka_seq, loss_seen, misses, ka_check,
        None if fired else lanes,  # built from this tick's held samples: valid unless it fired
    ))  # fmt: skip
    tick = _tuple(FleetTick, (
        t_s, gamma, gamma_dot, gamma_ddot, gamma_dot_d, alpha, e_pf,
        e_pf_m, h, self_error, fire, seq, pd, vel, acc,
        gh, gdh, arrived, stale, bad, ka, misses, fired, sent_ka, some,
    ))  # fmt: skip
    return new_state, tick
