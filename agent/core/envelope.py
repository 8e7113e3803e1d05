"""What a plan asks of the airframe: peak speeds and accelerations at the highest pace.

A vehicle flying p_d(γ) at pace γ̇ moves at ṗ_d(γ)·γ̇ and accelerates at
p̈_d(γ)·γ̇² + ṗ_d(γ)·γ̈. The coordination law speeds a vehicle up to its schedule's highest
desired pace max γ̇_d (and beyond it to catch up), so a plan is only flyable if the path flown at
that pace stays inside the autopilot's limits. The pace changes at most at the schedule's ramp
rate (γ̈ ≤ ramp_per_s2; a step is taken as no ramp: the law's own gain b shapes it).

    peaks = plan_peaks(trajectory, pace_schedule)    # trajectory: agent.core.bezier.Bezier
    peaks.speed_h_m_s, peaks.speed_up_m_s, peaks.speed_down_m_s, peaks.accel_h_m_s2, ...
    exceeded(peaks, envelope, tolerance=1.0) -> list[str]   # protocol.envelope.Envelope
        e.g. "descent 1.83 m/s at pace 1.4 exceeds envelope.max_speed_down_m_s = 1.2 (PX4 …)"
    describe(peaks) -> str                                  one line of the five figures

Horizontal = the east/north components, vertical = up; speeds in m/s, accelerations in m/s².
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from agent.core.bezier import Bezier
from agent.core.pace import PaceSchedule
from protocol.envelope import PX4_PARAM, Envelope


class Peaks(NamedTuple):
    pace: float  # the highest desired pace γ̇_d the figures are for
    speed_h_m_s: float
    speed_up_m_s: float  # climb (≥ 0)
    speed_down_m_s: float  # descent (≥ 0)
    accel_h_m_s2: float
    accel_v_m_s2: float
    t_speed_h_s: float  # path time γ where each peak occurs
    t_speed_up_s: float
    t_speed_down_s: float


def highest_pace(pace: PaceSchedule) -> float:
    return max([pace.initial, *(rate for _, rate in pace.steps)])


def plan_peaks(traj: Bezier, pace: PaceSchedule, samples: int = 2001) -> Peaks:
    """Peak horizontal/vertical speed and acceleration of `traj` flown at the highest pace."""
    g = np.linspace(0.0, traj.t_f_s, samples)
    rate = highest_pace(pace)
    ramp = pace.ramp_per_s2 or 0.0
    path_vel = traj.velocity(g)
    vel = path_vel * rate
    acc = traj.acceleration(g) * rate**2 + path_vel * ramp
    sh = np.hypot(vel[:, 0], vel[:, 1])
    ah = np.hypot(acc[:, 0], acc[:, 1])
    kh, ku, kd = int(np.argmax(sh)), int(np.argmax(vel[:, 2])), int(np.argmin(vel[:, 2]))
    return Peaks(
        pace=rate,
        speed_h_m_s=float(sh[kh]),
        speed_up_m_s=max(0.0, float(vel[ku, 2])),
        speed_down_m_s=max(0.0, float(-vel[kd, 2])),
        accel_h_m_s2=float(np.max(ah)),
        accel_v_m_s2=float(np.max(np.abs(acc[:, 2]))),
        t_speed_h_s=float(g[kh]),
        t_speed_up_s=float(g[ku]),
        t_speed_down_s=float(g[kd]),
    )


# (Peaks field, what a user calls it, unit, Envelope field)
FIGURES: tuple[tuple[str, str, str, str], ...] = (
    ("speed_h_m_s", "horizontal speed", "m/s", "max_speed_h_m_s"),
    ("speed_up_m_s", "climb", "m/s", "max_speed_up_m_s"),
    ("speed_down_m_s", "descent", "m/s", "max_speed_down_m_s"),
    ("accel_h_m_s2", "horizontal acceleration", "m/s²", "max_accel_h_m_s2"),
    ("accel_v_m_s2", "vertical acceleration", "m/s²", "max_accel_v_m_s2"),
)


def exceeded(peaks: Peaks, envelope: Envelope, tolerance: float = 1.0) -> list[str]:
    """One phrase per figure of `peaks` above its `envelope` limit × tolerance."""
    out = []
    for field, what, unit, limit_key in FIGURES:
        value, limit = getattr(peaks, field), getattr(envelope, limit_key)
        if value > limit * tolerance:
            out.append(
                f"{what} {value:.2f} {unit} at pace {peaks.pace:g} exceeds "
                f"envelope.{limit_key} = {limit:g} ({PX4_PARAM[limit_key]})"
            )
    return out


def describe(peaks: Peaks) -> str:
    return (
        f"horizontal {peaks.speed_h_m_s:.2f} m/s, climb {peaks.speed_up_m_s:.2f} m/s, "
        f"descent {peaks.speed_down_m_s:.2f} m/s, acceleration {peaks.accel_h_m_s2:.2f} m/s² "
        f"horizontal / {peaks.accel_v_m_s2:.2f} m/s² vertical"
    )
