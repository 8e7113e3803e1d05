"""Bezier curves of any degree on a time interval [0, t_f], evaluated in Bernstein form.

p(t) = Σ_k P_k B_k,m(t / t_f). Derivatives are Bezier curves of lower degree with control points
from forward differences, scaled by 1/t_f per order. `position`, `velocity` and `acceleration`
are vectorised over t; `at(t)` gives all three at one time as plain floats, the same Bernstein
sums with the powers of τ and 1 − τ shared (the per-tick path of one vehicle's coordination,
where small-array operations would cost more than the arithmetic).
Units: control points in metres; t in seconds; derivatives in m/s and m/s².
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from agent.core.vec3 import Vec3


@lru_cache(maxsize=64)
def _binomials(degree: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = np.arange(degree + 1)
    binomials = np.array([math.comb(degree, j) for j in range(degree + 1)], dtype=float)
    return binomials, k, degree - k


def bernstein_matrix(degree: int, tau: np.ndarray | float) -> np.ndarray:
    """B[i, k] = C(m, k) τ_i^k (1-τ_i)^(m-k) for τ in [0, 1]; shape (len(τ), degree+1)."""
    tau = np.atleast_1d(np.asarray(tau, dtype=float))
    c, k, rest = _binomials(degree)
    return c * tau[:, None] ** k * (1.0 - tau[:, None]) ** rest


def derivative_points(points: np.ndarray, t_f_s: float) -> np.ndarray:
    """Control points of dp/dt: m (P_{k+1} - P_k) / t_f (one degree lower)."""
    degree = points.shape[0] - 1
    if degree == 0:
        return np.zeros_like(points)
    return degree * np.diff(points, axis=0) / t_f_s


@dataclass(frozen=True)
class Bezier:
    """A Bezier curve p: [0, t_f] → R^d. Evaluations outside [0, t_f] are clamped to the ends."""

    points: np.ndarray  # (degree+1, d)
    t_f_s: float
    _d1: np.ndarray = field(init=False, repr=False, compare=False)
    _d2: np.ndarray = field(init=False, repr=False, compare=False)
    # For `at`: per curve (p, ṗ, p̈), its rows C(d, k)·Q_k as plain floats (3-D curves only).
    _rows: tuple = field(init=False, repr=False, compare=False)
    _degree: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.array(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[0] < 1:
            raise ValueError("Bezier control points must be a (degree+1, d) array")
        if not self.t_f_s > 0:
            raise ValueError("Bezier duration t_f must be positive")
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)
        d1 = derivative_points(pts, self.t_f_s)
        object.__setattr__(self, "_d1", d1)
        d2 = derivative_points(d1, self.t_f_s)
        object.__setattr__(self, "_d2", d2)
        rows = tuple(
            tuple(tuple(math.comb(len(q) - 1, k) * x for x in q[k].tolist()) for k in range(len(q)))
            for q in (pts, d1, d2)
        )
        object.__setattr__(self, "_rows", rows if pts.shape[1] == 3 else ())
        object.__setattr__(self, "_degree", pts.shape[0] - 1)

    @property
    def degree(self) -> int:
        return self._degree

    def _eval(self, pts: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
        if isinstance(t_s, float | int):  # the per-tick hot path: one time, no array overhead
            tau = min(max(float(t_s) / self.t_f_s, 0.0), 1.0)
            c, k, rest = _binomials(pts.shape[0] - 1)
            return (c * tau**k * (1.0 - tau) ** rest) @ pts
        t = np.asarray(t_s, dtype=float)
        tau_a = np.clip(t / self.t_f_s, 0.0, 1.0)
        out = bernstein_matrix(pts.shape[0] - 1, tau_a.ravel()) @ pts
        return out.reshape(*t.shape, pts.shape[1])

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        return self._eval(self.points, t_s)

    def velocity(self, t_s: np.ndarray | float) -> np.ndarray:
        return self._eval(self._d1, t_s)

    def acceleration(self, t_s: np.ndarray | float) -> np.ndarray:
        return self._eval(self._d2, t_s)

    def at(self, t_s: float) -> tuple[Vec3, Vec3, Vec3]:
        """(p, ṗ, p̈) at one time `t_s` (clamped to [0, t_f]) as plain floats, 3-D curves only:
        Σ_k C(d, k) τ^k (1 − τ)^(d−k) Q_k for each of the three (degree d = m, m − 1, m − 2)."""
        if not self._rows:
            raise ValueError("Bezier.at evaluates 3-D curves only")
        tau = min(max(t_s / self.t_f_s, 0.0), 1.0)
        rest = 1.0 - tau
        u = dn = 1.0
        up, down = [u], [dn]  # τ^k and (1 − τ)^k, k = 0..m
        for _ in range(self._degree):
            u *= tau
            dn *= rest
            up.append(u)
            down.append(dn)
        out = []
        for rows in self._rows:
            d = len(rows) - 1
            x = y = z = 0.0
            for k, (qx, qy, qz) in enumerate(rows):
                w = up[k] * down[d - k]
                x += w * qx
                y += w * qy
                z += w * qz
            out.append((x, y, z))
        return out[0], out[1], out[2]
