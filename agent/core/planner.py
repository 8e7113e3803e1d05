"""Collision-free Bezier trajectories with a common arrival time.

In the spirit of the Bernstein/Bezier trajectory generator the paper uses (Cichella et al.):
each vehicle's desired trajectory p_d,i on [0, t_f] is a Bezier curve of degree m whose first and
last control points are fixed at the vehicle's start and end. The interior control points of all
vehicles are optimised together (scipy SLSQP) to minimise the integrated squared acceleration
Σ_i ∫ ‖p̈_d,i‖² dt subject to

- separation: ‖p_d,i(t) − p_d,j(t)‖ ≥ d_min + margin at sample times, for every pair,
- the envelope (protocol.envelope) at the schedule's highest pace r (and its ramp rate ρ, 0 for
  steps), as agent.core.envelope.plan_peaks measures it: horizontal speed ‖(ṗ_E, ṗ_N)‖·r,
  climb ṗ_U·r, descent −ṗ_U·r, horizontal and vertical acceleration of p̈·r² + ṗ·ρ, each at most
  its limit at sample times,
- optional extra limits at pace 1: speed ‖ṗ_d,i(t)‖ ≤ v_max and acceleration ‖p̈_d,i(t)‖ ≤ a_max
  (inf: none),
- optional boundary velocities (start and/or end at rest).

The result is checked again on a dense grid; `PlanResult.min_separation_m` and where it occurs
come from that dense check, not from the optimiser's samples. Everything is deterministic: the
initial guess (straight lines, nudged apart by a seeded perturbation) depends only on `seed`.
Units: metres, seconds, mission ENU frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.bezier import Bezier, bernstein_matrix
from agent.core.envelope import Peaks, plan_peaks
from agent.core.pace import PaceSchedule
from agent.core.planstack import Stack
from protocol.envelope import DEFAULT_ENVELOPE, Envelope


@dataclass(frozen=True)
class PlanRequest:
    starts_enu_m: np.ndarray  # (n, 3)
    ends_enu_m: np.ndarray  # (n, 3)
    t_f_s: float
    min_separation_m: float
    max_speed_m_s: float = float("inf")  # 3-D, at pace 1 (an extra limit; inf = none)
    max_accel_m_s2: float = float("inf")  # 3-D, at pace 1
    envelope: Envelope = DEFAULT_ENVELOPE  # at the highest pace
    pace: float = 1.0  # the schedule's highest desired pace max γ̇_d
    pace_ramp_per_s2: float = 0.0  # its ramp rate (0: steps)
    degree: int = 7
    start_at_rest: bool = False
    end_at_rest: bool = False
    margin_m: float = 0.5
    samples: int = 120
    seed: int = 0


@dataclass(frozen=True)
class Closest:
    """Where two trajectories come closest."""

    distance_m: float
    t_s: float
    pair: tuple[int, int]  # 0-based indices into the request's vehicles


@dataclass(frozen=True)
class PlanResult:
    control_points_enu_m: np.ndarray  # (n, degree+1, 3)
    closest: Closest
    max_speed_m_s: float
    max_accel_m_s2: float
    cost: float
    iterations: int
    converged: bool
    message: str
    peaks: tuple[Peaks, ...] = ()  # per vehicle, at the request's highest pace

    @property
    def min_separation_m(self) -> float:
        return self.closest.distance_m

    def curves(self, t_f_s: float) -> list[Bezier]:
        return [Bezier(pts, t_f_s) for pts in self.control_points_enu_m]


def _difference_matrix(degree: int, order: int, t_f_s: float) -> np.ndarray:
    """D such that D @ P are the control points of the order-th derivative of the curve P."""
    d = np.eye(degree + 1)
    for k in range(order):
        m = degree - k
        d = m * np.diff(d, axis=0) / t_f_s
    return d


def _gram(degree: int, t_f_s: float) -> np.ndarray:
    """G[i, j] = ∫_0^t_f B_i,n(t/t_f) B_j,n(t/t_f) dt (exact)."""
    k = range(degree + 1)
    c = np.array([math.comb(degree, j) for j in k], dtype=float)
    den = np.array([[math.comb(2 * degree, i + j) for j in k] for i in k], dtype=float)
    return t_f_s * np.outer(c, c) / (den * (2 * degree + 1))


def closest_approach(pos_m: np.ndarray, t_s: np.ndarray) -> Closest:
    """Closest approach among all pairs of tracks `pos_m` (n, T, 3) sampled at `t_s` (T,).

    Samples where either track is NaN (not flying there yet, or any more) are skipped; with
    fewer than two tracks the distance is inf."""
    best = Closest(float("inf"), 0.0, (0, 0))
    for i in range(pos_m.shape[0] - 1):  # track i against every later one at once
        dist = np.linalg.norm(pos_m[i] - pos_m[i + 1 :], axis=2)  # (n - i - 1, T)
        dist[np.isnan(dist)] = np.inf
        j, k = np.unravel_index(int(np.argmin(dist)), dist.shape)  # first pair, first time
        if dist[j, k] < best.distance_m:
            best = Closest(float(dist[j, k]), float(t_s[k]), (i, i + 1 + int(j)))
    return best


def min_pairwise_distance(curves: list[Bezier], t_s: np.ndarray) -> Closest:
    """Closest approach over the sample times `t_s` among all pairs of curves."""
    return closest_approach(np.stack([c.position(t_s) for c in curves]), t_s)


def plan(req: PlanRequest) -> PlanResult:
    """Optimise the interior control points of all vehicles; see the module docstring."""
    starts = np.asarray(req.starts_enu_m, dtype=float)
    ends = np.asarray(req.ends_enu_m, dtype=float)
    n, m = starts.shape[0], req.degree
    if m < 3:
        raise ValueError("planner degree must be at least 3")
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    # Interior points that the optimiser moves; boundary-at-rest pins P1 or P(m-1).
    free = list(range(1, m))
    if req.start_at_rest:
        free.remove(1)
    if req.end_at_rest:
        free.remove(m - 1)
    free_idx = np.array(free)

    tau = np.linspace(0.0, 1.0, req.samples)[1:-1]
    b0 = bernstein_matrix(m, tau)  # positions at samples, (T, m+1)
    d1 = _difference_matrix(m, 1, req.t_f_s)
    d2 = _difference_matrix(m, 2, req.t_f_s)
    b1 = bernstein_matrix(m - 1, tau) @ d1  # velocity at samples as a map of P, (T, m+1)
    b2 = bernstein_matrix(m - 2, tau) @ d2
    hess = 2.0 * d2.T @ _gram(m - 2, req.t_f_s) @ d2  # cost per axis = ½ Pᵀ H P

    def full(x: np.ndarray) -> np.ndarray:
        pts = np.empty((n, m + 1, 3))
        pts[:, 0], pts[:, -1] = starts, ends
        if req.start_at_rest:
            pts[:, 1] = starts
        if req.end_at_rest:
            pts[:, m - 1] = ends
        pts[:, free_idx] = x.reshape(n, len(free), 3)
        return pts

    def grad_full_to_x(g: np.ndarray) -> np.ndarray:
        return g[:, free_idx].ravel()

    def cost(x: np.ndarray) -> tuple[float, np.ndarray]:
        pts = full(x)
        hp = np.einsum("ab,nbk->nak", hess, pts)
        return 0.5 * float(np.sum(pts * hp)), grad_full_to_x(hp)

    # The constraints' Jacobians in rectangles of one stacked Jacobian (agent.core.planstack):
    # a per-vehicle block's rows (vehicle, sample) have nonzeros only in the columns (vehicle,
    # free point, axis) of their vehicle, a pair's rows (pair, sample) in those of its two.
    n_free, n_t = len(free), len(tau)
    width = n_free * 3  # the columns of one vehicle's points
    stack = Stack(n * width)
    per_vehicle = [[(i * n_t, i * width) for i in range(n)]]

    def norm_limit(basis: np.ndarray, limit: float, axes: tuple[int, ...] = (0, 1, 2)) -> None:
        """limit² − ‖(basis @ P)[axes]‖² ≥ 0 at every sample of every vehicle."""
        mask = np.zeros(3)
        mask[list(axes)] = 1.0
        grad = (-2.0 * basis)[:, free_idx][None, :, :, None]  # ∂/∂P of −‖v‖², times v

        def fun(x: np.ndarray) -> np.ndarray:
            v = np.einsum("ta,nak->ntk", basis, full(x)) * mask
            return (limit**2 - np.sum(v**2, axis=2)).ravel()

        def fill(x: np.ndarray) -> tuple[np.ndarray]:
            v = np.einsum("ta,nak->ntk", basis, full(x)) * mask
            return ((grad * v[:, :, None, :]).reshape(n, n_t, width),)

        stack.sparse(fun, fill, n * n_t, per_vehicle, [(n_t, width)])

    def vertical_limit(basis: np.ndarray, up: float, down: float) -> None:
        """−down ≤ (basis @ P)_U ≤ up at every sample of every vehicle (linear)."""
        g = np.zeros((n, n_t, n, m + 1, 3))
        for i in range(n):
            g[i, :, i, :, 2] = basis
        lin = g[:, :, :, free_idx].reshape(n * n_t, -1)

        def fun(x: np.ndarray) -> np.ndarray:
            w = np.einsum("ta,na->nt", basis, full(x)[:, :, 2]).ravel()
            return np.concatenate([up - w, w + down])

        stack.dense(fun, np.concatenate([-lin, lin]))

    d_req = req.min_separation_m + req.margin_m
    pairs_t = [[p[k] for p in pairs] for k in (0, 1)]  # each pair's first and second vehicle
    first, second = (np.array(vs, dtype=int) for vs in pairs_t)
    b0_free = b0[:, free_idx][None, :, :, None]

    def separation(x: np.ndarray) -> np.ndarray:
        pos = np.einsum("ta,nak->ntk", b0, full(x))
        return (np.sum((pos[first] - pos[second]) ** 2, axis=2) - d_req**2).ravel()

    def separation_fill(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.einsum("ta,nak->ntk", b0, full(x))
        g = (b0_free * (2.0 * (pos[first] - pos[second]))[:, :, None, :]).reshape(-1, n_t, width)
        return g, -g

    # Initial guess: straight lines at constant speed, nudged apart (seeded) so that
    # symmetric crossings do not start the optimiser on a saddle.
    rng = np.random.default_rng(req.seed)
    s = np.arange(m + 1) / m
    guess = starts[:, None, :] + s[None, :, None] * (ends - starts)[:, None, :]
    bump = np.sin(np.pi * s)[None, :, None] * rng.normal(0.0, req.min_separation_m, (n, 1, 3))
    x0 = grad_full_to_x(guess + bump)

    env, r = req.envelope, req.pace
    vel_at_pace = r * b1  # velocity flown at the highest pace, as a map of P
    acc_at_pace = r * r * b2 + req.pace_ramp_per_s2 * b1
    if pairs:  # rows in the order SLSQP saw them as separate constraints
        corners = [[(p * n_t, v * width) for p, v in enumerate(vs)] for vs in pairs_t]
        stack.sparse(separation, separation_fill, len(pairs) * n_t, corners, [(n_t, width)] * 2)
    norm_limit(vel_at_pace, env.max_speed_h_m_s, (0, 1))
    vertical_limit(vel_at_pace, env.max_speed_up_m_s, env.max_speed_down_m_s)
    norm_limit(acc_at_pace, env.max_accel_h_m_s2, (0, 1))
    vertical_limit(acc_at_pace, env.max_accel_v_m_s2, env.max_accel_v_m_s2)
    if np.isfinite(req.max_speed_m_s):
        norm_limit(b1, req.max_speed_m_s)
    if np.isfinite(req.max_accel_m_s2):
        norm_limit(b2, req.max_accel_m_s2)
    from scipy.optimize import minimize  # only planning needs scipy (the `plan` extra)

    res = minimize(
        cost,
        x0,
        jac=True,
        method="SLSQP",
        constraints=[stack.constraint()],
        options={"maxiter": 500, "ftol": 1e-9},
    )
    pts = full(res.x)
    curves = [Bezier(p, req.t_f_s) for p in pts]
    dense = np.linspace(0.0, req.t_f_s, 4001)
    closest = min_pairwise_distance(curves, dense)
    at_pace = PaceSchedule(req.pace, ramp_per_s2=req.pace_ramp_per_s2 or None)
    speed = max(float(np.linalg.norm(c.velocity(dense), axis=1).max()) for c in curves)
    accel = max(float(np.linalg.norm(c.acceleration(dense), axis=1).max()) for c in curves)
    return PlanResult(
        control_points_enu_m=pts,
        closest=closest,
        max_speed_m_s=speed,
        max_accel_m_s2=accel,
        cost=float(res.fun),
        iterations=int(res.nit),
        converged=bool(res.success),
        message=str(res.message),
        peaks=tuple(plan_peaks(c, at_pace, samples=4001) for c in curves),
    )
