"""The coordination law of `agent.core.coordination`, vectorised over the N vehicles of a fleet.

Same law, same estimator, same trigger, same clamping at t_f, same believability checks and the
same order of floating-point operations as `coordinator_step` (which stays the per-vehicle
reference the agent flies, on floats): one tick of all N vehicles at a common mission time is a
handful of numpy operations over (N,) and (N, 3) arrays instead of N Python calls. The closed
form of the pace propagation is the one function `agent.core.pace._segment_step`, here given
arrays. A property test holds both to 1e-12 on random missions (tests/test_fleetcore.py).

Vehicles are indexed 0..N−1 in `params.ids` order. The communication digraph is a list of E
edges e = (recv[e] ← send[e]), grouped by receiver in id order and, per receiver, in the order
of its `in_neighbours` (so the coupling sum adds in the scalar reference's order); each edge
holds the latest sample its receiver has of its sender. Received samples arrive as `Received`
arrays addressed to edges (routing a sample to the edges of its sender's out-neighbours is the
bus's business); malformed tuples and strangers are the wire's and the scalar receiver's
business, not this one's.

Public API (pure):
    FleetParams.from_mission(mission)
    fleet_start(params, t_s) -> FleetState        (every vehicle's initial transmission is seq 0)
    fleet_step(params, state, t_s, pos_enu_m (N, 3), received: Received | None)
        -> (FleetState, FleetTick)
    propagate_many(pace, b, x0, v0, t0_s, t1_s, u=0.0) -> (x1, v1)    arrays, as pace.propagate
    BezierStack(trajectories): .position(γ (N,)), .velocity, .acceleration -> (N, 3)
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from agent.core.bezier import Bezier, _binomials
from agent.core.coordination import (
    MAX_CLOCK_SKEW_S,
    MAX_GAMMA_DOT,
    threshold,
    vehicle_trajectory,
)
from agent.core.pace import PaceSchedule, _segment_step, propagate
from protocol.mission import Gains, Mission, Trigger


class BezierStack:
    """N Bezier curves on the same [0, t_f], evaluated at one time per curve: one batched
    Bernstein evaluation per degree present (the paper's missions have one)."""

    def __init__(self, trajectories: list[Bezier] | tuple[Bezier, ...]) -> None:
        self.t_f_s = float(trajectories[0].t_f_s)
        self.n = len(trajectories)
        self.trajectories = tuple(trajectories)
        degrees = sorted({b.degree for b in trajectories})
        self._groups = []
        for m in degrees:
            idx = np.array([k for k, b in enumerate(trajectories) if b.degree == m])
            sel = [trajectories[k] for k in idx]
            self._groups.append(
                (
                    idx,
                    np.stack([b.points for b in sel]),
                    np.stack([b._d1 for b in sel]),
                    np.stack([b._d2 for b in sel]),
                )
            )
        self._one = len(self._groups) == 1

    def _eval(self, which: int, t_s: np.ndarray) -> np.ndarray:
        tau_all = np.minimum(np.maximum(np.asarray(t_s, float) / self.t_f_s, 0.0), 1.0)
        out: np.ndarray | None = None
        for group in self._groups:
            idx, pts = group[0], group[which]
            tau = (tau_all if self._one else tau_all[idx])[:, None]
            c, k, rest = _binomials(pts.shape[1] - 1)
            val = np.einsum("nk,nkd->nd", c * tau**k * (1.0 - tau) ** rest, pts)
            if self._one:
                return val
            if out is None:
                out = np.empty((self.n, pts.shape[2]))
            out[idx] = val
        assert out is not None, "a fleet has at least one vehicle, so one group"
        return out

    def all(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at once, the powers of τ and 1 − τ shared."""
        if not self._one:
            return self.position(t_s), self.velocity(t_s), self.acceleration(t_s)
        _, pts, d1, d2 = self._groups[0]
        m = pts.shape[1] - 1
        tau = np.minimum(np.maximum(np.asarray(t_s, float) / self.t_f_s, 0.0), 1.0)[:, None]
        k = np.arange(m + 1)
        up, down = tau**k, (1.0 - tau) ** k
        out = []
        for q in (pts, d1, d2):
            d = q.shape[1] - 1
            basis = _binomials(d)[0] * up[:, : d + 1] * down[:, d::-1]
            out.append(np.einsum("nk,nkd->nd", basis, q))
        return out[0], out[1], out[2]

    def position(self, t_s: np.ndarray) -> np.ndarray:
        return self._eval(1, t_s)

    def velocity(self, t_s: np.ndarray) -> np.ndarray:
        return self._eval(2, t_s)

    def acceleration(self, t_s: np.ndarray) -> np.ndarray:
        return self._eval(3, t_s)


@lru_cache(maxsize=32)
def _table(pace: PaceSchedule):
    """The schedule's segments as arrays: start, end, rate at start, slope, finite start."""
    starts = np.asarray(pace._starts, dtype=float)
    ends = np.append(starts[1:], math.inf)
    rate0 = np.array([s.rate0 for s in pace._segs])
    slope = np.array([s.slope for s in pace._segs])
    return starts, ends, rate0, slope, np.where(np.isfinite(starts), starts, 0.0)


def propagate_many(pace: PaceSchedule, b, x0, v0, t0_s, t1_s: float, u=0.0):
    """`pace.propagate` for (n,) arrays from their times `t0_s` to the common time `t1_s`: the
    same segments in the same order, element by element (pass j runs every element's j-th
    segment of [t0, t1]; usually one pass)."""
    starts, ends, rate0, slope, start_fin = _table(pace)
    ramps = bool(slope.any())
    x, v = np.array(x0, dtype=float), np.array(v0, dtype=float)
    t0 = np.broadcast_to(np.asarray(t0_s, dtype=float), x.shape)
    t1 = float(t1_s)
    ub = np.asarray(u, dtype=float) / b
    back = t0 > t1
    k0 = np.searchsorted(starts, t0, side="right") - 1
    k1 = np.maximum(k0, bisect.bisect_left(pace._starts, t1) - 1)
    span = k1 - k0  # 0 where back
    top = len(starts) - 1
    with np.errstate(all="ignore"):  # lanes past their last segment compute garbage, unused
        for j in range(int(span.max(initial=0)) + 1):
            k = k0 if j == 0 else np.minimum(k0 + j, top)
            a = t0 if j == 0 else starts[k]
            c = np.where(k == k1, t1, ends[k]) if j or span.any() else t1
            sl = slope[k] if ramps else 0.0
            ra = np.where(sl != 0.0, rate0[k] + sl * (a - start_fin[k]), rate0[k]) if ramps \
                else rate0[k]  # fmt: skip
            xs, vs = _segment_step(x, v, ra + ub, sl, b, c - a, np.exp)
            if j == 0:  # every lane has a first segment (the back lanes are redone below)
                x, v = xs, vs
            else:
                live = j <= span
                x, v = np.where(live, xs, x), np.where(live, vs, v)
    for n in np.flatnonzero(back):  # samples stamped in the future: rare, the scalar form
        uu = float(np.broadcast_to(u, x.shape)[n])
        bb = float(np.broadcast_to(b, x.shape)[n])
        x[n], v[n] = propagate(pace, bb, float(x0[n]), float(v0[n]), float(t0[n]), t1, uu)
    return x, v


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
        return cls(tuple(range(int(offs[-1]))),
                   np.concatenate([f.recv + o for f, o in zip(fleets, offs, strict=False)]),
                   np.concatenate([f.send + o for f, o in zip(fleets, offs, strict=False)]),
                   first.gains, first.trigger, first.pace, first.t_f_s, BezierStack(trajs),
                   first.gamma0, first.gamma_dot0, per)  # fmt: skip

    @classmethod
    def from_mission(cls, mission: Mission) -> FleetParams:
        pace = PaceSchedule.from_spec(mission.pace)
        ids = mission.ids
        index = {vid: n for n, vid in enumerate(ids)}
        edges = [(index[i], index[j]) for i in ids for j in mission.in_neighbours(i)]
        recv = np.array([e[0] for e in edges], dtype=int)
        send = np.array([e[1] for e in edges], dtype=int)
        return cls(ids, recv, send, mission.gains, mission.trigger, pace, mission.duration_s,
                   BezierStack([vehicle_trajectory(mission, i) for i in ids]),
                   0.0, pace.rate(0.0))  # fmt: skip

    @property
    def n(self) -> int:
        return len(self.ids)

    def edges_of_receiver(self, index: int) -> np.ndarray:
        return np.flatnonzero(self.recv == index)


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


def fleet_start(params: FleetParams, t_s: float) -> FleetState:
    """Initial state (γ0, γ̇0) of every vehicle; each sends (seq 0, t_s, γ0, γ̇0) now."""
    n, e = params.n, params.recv.size
    full = np.full
    return FleetState(
        float(t_s), full(n, params.gamma0), full(n, params.gamma_dot0), np.zeros(n),
        np.zeros(n, bool), np.zeros(n, int), full(n, float(t_s)), full(n, params.gamma0),
        full(n, params.gamma_dot0), np.zeros(e), full(e, -1), full(e, params.gamma0),
        full(e, params.gamma_dot0), np.zeros(n, int), np.zeros(n, int),
    )  # fmt: skip


def _receive(params: FleetParams, state: FleetState, rx: Received | None, t_s: float):
    held = [state.held_t_s, state.held_seq, state.held_gamma, state.held_gamma_dot]
    stale, bad = state.ignored_stale, state.ignored_malformed
    if rx is None or len(rx) == 0:  # states are never changed in place: share the arrays
        return held, stale, bad
    held = [a.copy() for a in held]
    stale, bad = stale.copy(), bad.copy()
    t, g, gd = rx.t_s, rx.gamma, rx.gamma_dot
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(t) & np.isfinite(g) & np.isfinite(gd)
        ok &= (t <= t_s + MAX_CLOCK_SKEW_S) & (t >= -MAX_CLOCK_SKEW_S)
        ok &= (g >= -params.t_f_s) & (g <= 2.0 * params.t_f_s) & (np.abs(gd) <= MAX_GAMMA_DOT)
    bad += np.bincount(params.recv[rx.edge[~ok]], minlength=params.n)
    rest = np.flatnonzero(ok)
    while rest.size:  # one sample per edge per round, in delivery order
        _, first = np.unique(rx.edge[rest], return_index=True)
        now, rest = rest[first], np.delete(rest, first)
        e = rx.edge[now]
        newer = (t[now] > held[0][e]) | ((t[now] == held[0][e]) & (rx.seq[now] > held[1][e]))
        stale += np.bincount(params.recv[e[~newer]], minlength=params.n)
        e, now = e[newer], now[newer]
        for a, src in zip(held, (t, rx.seq, g, gd), strict=True):
            a[e] = src[now]
    return held, stale, bad


def _clamped(params: FleetParams, g: np.ndarray, gd: np.ndarray):
    done = g >= params.t_f_s
    return np.where(done, params.t_f_s, g), np.where(done, 0.0, gd)


def fleet_step(
    params: FleetParams,
    state: FleetState,
    t_s: float,
    pos_enu_m: np.ndarray,
    received: Received | None = None,
) -> tuple[FleetState, FleetTick]:
    """Advance every vehicle to mission time `t_s` (≥ the previous tick), at `pos_enu_m`."""
    t_s = float(t_s)
    if t_s < state.t_s:
        raise ValueError(f"coordinator time went backwards: {t_s} < {state.t_s}")
    t_f = params.t_f_s
    a: float | np.ndarray  # scalars for one set of gains, arrays (N,) per vehicle
    b: float | np.ndarray
    k_pf: float | np.ndarray
    eta: float | np.ndarray
    b_lanes: float | np.ndarray
    if params.per_vehicle is None:
        g = params.gains
        a, b, k_pf, eta, b_lanes = g.a, g.b, g.k_pf, g.eta, g.b
    else:
        a, b, k_pf, eta = params.per_vehicle[:4]
        b_lanes = np.concatenate([b, b[params.recv], b])  # an estimator runs its receiver's b
    held, stale, bad = _receive(params, state, received, t_s)
    # One propagation for all: own (γ, γ̇) under the held u, each held sample and each own last
    # transmission (the self-estimator), each from its own time to t_s.
    n, e = params.n, params.recv.size
    x, v = propagate_many(
        params.pace,
        b_lanes,
        np.concatenate([state.gamma, held[2], state.own_gamma]),
        np.concatenate([state.gamma_dot, held[3], state.own_gamma_dot]),
        np.concatenate([np.full(n, state.t_s), held[0], state.own_t_s]),
        t_s,
        np.concatenate([state.u, np.zeros(e + n)]),
    )
    g, gd = x[:n], v[:n]
    arrived = state.arrived | (g >= t_f)
    some = bool(arrived.any())  # else the np.where's below would change nothing
    gamma = np.where(arrived, t_f, g) if some else g
    gamma_dot = np.where(arrived, 0.0, gd) if some else gd
    gh, gdh = _clamped(params, x[n : n + e], v[n : n + e])
    coupling = np.bincount(params.recv, weights=gamma[params.recv] - gh, minlength=params.n)

    pd, pd_dot, pd_ddot = params.trajectories.all(gamma)
    e_pf = np.asarray(pos_enu_m, dtype=float) - pd
    speed = np.sqrt(np.einsum("nd,nd->n", pd_dot, pd_dot))
    alpha = k_pf * np.einsum("nd,nd->n", pd_dot, e_pf) / (speed + eta)
    gamma_dot_d = params.pace.rate(t_s)
    u = -a * coupling + alpha
    gamma_ddot = -b * (gamma_dot - gamma_dot_d) + u
    if some:
        u, gamma_ddot = np.where(arrived, 0.0, u), np.where(arrived, 0.0, gamma_ddot)

    if params.per_vehicle is None:
        h = threshold(params.trigger, t_s)
    else:
        c1, c2, c3, periodic = params.per_vehicle[4:]
        h = c1 + c2 * np.exp(-c3 * t_s)
    own_hat, _ = _clamped(params, x[n + e :], v[n + e :])
    self_error = np.abs(own_hat - gamma)
    if params.per_vehicle is not None:
        fire = np.where(periodic, t_s > state.own_t_s, self_error > h)
    elif params.trigger.kind == "periodic":
        fire = t_s > state.own_t_s
    else:
        fire = self_error > h
    seq = state.seq + fire
    vel = pd_dot * gamma_dot[:, None]
    acc = pd_ddot * (gamma_dot**2)[:, None] + pd_dot * gamma_ddot[:, None]
    if some:
        keep = arrived[:, None]
        vel, acc = np.where(keep, 0.0, vel), np.where(keep, 0.0, acc)
    new_state = FleetState(
        t_s, gamma, gamma_dot, u, arrived, seq,
        np.where(fire, t_s, state.own_t_s), np.where(fire, gamma, state.own_gamma),
        np.where(fire, gamma_dot, state.own_gamma_dot), held[0], held[1], held[2], held[3],
        stale, bad,
    )  # fmt: skip
    tick = FleetTick(
        t_s, gamma, gamma_dot, gamma_ddot, gamma_dot_d, alpha, e_pf,
        np.sqrt(np.einsum("nd,nd->n", e_pf, e_pf)), h, self_error, fire, seq, pd, vel, acc,
        gh, gdh, arrived, stale, bad,
    )  # fmt: skip
    return new_state, tick
