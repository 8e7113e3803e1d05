"""The two manoeuvres that bracket a coordinated flight: the flying start and the braking stop.

Both are uniform-acceleration segments in the mission frame (ENU metres), pure functions of
the path end they join, so the agent flies exactly what `cpf check` checks for separation.

Run-up (before t = 0): from rest at `start_enu_m`, accelerate at `acc_enu_m_s2` for
`duration_s` (a whole number of control periods) to reach p_d(0) + offset at t = 0 with the
velocity ṗ_d(0)·γ̇_d(0) the coordination law starts from.

Brake (after arrival): from the final point p_d(t_f) with the arrival velocity
ṗ_d(t_f)·γ̇_d, decelerate uniformly along that velocity's direction to rest, with the
horizontal and vertical components of the deceleration within the given limits. The vehicle
stops `distance_m` = v²/(2a) beyond the final point, on the path's tangent, instead of jumping
back to hold p_d(t_f).

    ru = run_up(staging_enu_m, v0_enu_m_s, accel_m_s2=3.0, period_s=0.02)
    pos, vel, acc = run_up_setpoint(ru, tau_s)        # tau_s in [0, ru.duration_s]
    br = brake(end_enu_m, v_end_enu_m_s, max_decel_h_m_s2=3.0, max_decel_v_m_s2=2.0)
    pos, vel, acc = brake_setpoint(br, tau_s)         # tau_s ≥ 0 after arrival; holds at rest
    pos, vel, acc, done = segment_arrays(start, v0, acc, duration_s, tau_s)   # over arrays
    staging = staging_point(trajectory, offset_enu_m)                       # p_d(0) + offset
    ru = flying_start(trajectory, staging, gamma_dot0, accel_m_s2, period_s)  # at ṗ_d(0)·γ̇_d(0)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class Segment(NamedTuple):
    """p(τ) = start + v0·τ + ½·acc·τ² for τ in [0, duration_s], at rest or cruising after."""

    duration_s: float
    start_enu_m: np.ndarray
    v0_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray

    @property
    def end_enu_m(self) -> np.ndarray:
        t = self.duration_s
        return self.start_enu_m + self.v0_enu_m_s * t + 0.5 * self.acc_enu_m_s2 * t * t

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.end_enu_m - self.start_enu_m))


def _setpoint(seg: Segment, tau_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tau = min(max(float(tau_s), 0.0), seg.duration_s)
    vel = seg.v0_enu_m_s + seg.acc_enu_m_s2 * tau
    pos = seg.start_enu_m + seg.v0_enu_m_s * tau + 0.5 * seg.acc_enu_m_s2 * tau * tau
    done = float(tau_s) >= seg.duration_s
    return pos, vel, np.zeros(3) if done else seg.acc_enu_m_s2.copy()


def segment_arrays(start_enu_m, v0_enu_m_s, acc_enu_m_s2, duration_s, tau_s: np.ndarray):
    """`_setpoint` over arrays, the same operations element by element: (pos, vel, acc, done)
    τ into segments given as arrays that broadcast against τ's (K,) values, e.g. K segments
    ((K, 3) start, v0, acc; (K,) durations) at one τ each, or one segment at K times."""
    tau = np.minimum(np.maximum(tau_s, 0.0), duration_s)[:, None]
    vel = v0_enu_m_s + acc_enu_m_s2 * tau
    pos = start_enu_m + v0_enu_m_s * tau + 0.5 * acc_enu_m_s2 * tau * tau
    done = tau_s >= duration_s
    return pos, vel, np.where(done[:, None], 0.0, acc_enu_m_s2), done


def staging_point(trajectory, offset_enu_m) -> np.ndarray:
    """p_d(0) + offset: where a vehicle is at t = 0 (and hovers, waiting for START)."""
    return trajectory.position(0.0) + np.array(offset_enu_m)


def flying_start(
    trajectory, staging_enu_m: np.ndarray, gamma_dot0: float, accel_m_s2: float, period_s: float
) -> Segment:
    """The run-up onto `staging_enu_m` at ṗ_d(0)·γ̇_d(0), the velocity coordination starts
    with; duration 0: from the hover."""
    return run_up(staging_enu_m, trajectory.velocity(0.0) * gamma_dot0, accel_m_s2, period_s)


def run_up(
    staging_enu_m: np.ndarray, v0_enu_m_s: np.ndarray, accel_m_s2: float, period_s: float
) -> Segment:
    """The flying start onto `staging_enu_m` at `v0_enu_m_s`; duration 0 = start from the hover
    (accel ≤ 0 or no initial speed). The duration is rounded up to whole control periods."""
    staging = np.asarray(staging_enu_m, dtype=float)
    v0 = np.asarray(v0_enu_m_s, dtype=float)
    speed = float(np.linalg.norm(v0))
    zero = np.zeros(3)
    if accel_m_s2 <= 0 or speed < 1e-6:
        return Segment(0.0, staging, zero, zero)
    t_run = math.ceil(speed / accel_m_s2 / period_s - 1e-9) * period_s
    return Segment(t_run, staging - 0.5 * v0 * t_run, zero, v0 / t_run)


def run_up_setpoint(seg: Segment, tau_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, acceleration) τ seconds into the run-up; at τ ≥ T the staging point
    at the initial velocity."""
    pos, vel, acc = _setpoint(seg, tau_s)
    return pos, vel, acc


def brake(
    end_enu_m: np.ndarray,
    v_end_enu_m_s: np.ndarray,
    max_decel_h_m_s2: float,
    max_decel_v_m_s2: float,
) -> Segment:
    """Uniform deceleration from `v_end_enu_m_s` at `end_enu_m` to rest, along the velocity,
    as hard as the horizontal and vertical limits allow (both must be positive)."""
    if not (max_decel_h_m_s2 > 0 and max_decel_v_m_s2 > 0):
        raise ValueError("brake: deceleration limits must be positive")
    end = np.asarray(end_enu_m, dtype=float)
    v = np.asarray(v_end_enu_m_s, dtype=float)
    speed = float(np.linalg.norm(v))
    if speed < 1e-6:
        return Segment(0.0, end, np.zeros(3), np.zeros(3))
    unit = v / speed
    h, u = math.hypot(unit[0], unit[1]), abs(unit[2])
    decel = min(
        max_decel_h_m_s2 / h if h > 1e-9 else math.inf,
        max_decel_v_m_s2 / u if u > 1e-9 else math.inf,
    )
    return Segment(speed / decel, end, v, -unit * decel)


def brake_setpoint(seg: Segment, tau_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, acceleration) τ seconds after arrival; at rest at the stop point
    once τ ≥ T."""
    pos, vel, acc = _setpoint(seg, tau_s)
    if float(tau_s) >= seg.duration_s:
        vel = np.zeros(3)
    return pos, vel, acc


def sample(seg: Segment, count: int) -> np.ndarray:
    """`count` positions evenly spaced in time over the segment, shape (count, 3)."""
    taus = np.linspace(0.0, seg.duration_s, max(2, count))
    return np.array([_setpoint(seg, t)[0] for t in taus])
