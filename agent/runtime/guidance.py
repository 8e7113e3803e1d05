"""Guidance around the coordination core, as pure functions of the tick and the segment.

The agent (`agent.runtime.agent`) and the headless fleet (`agent.headless`, `cpf simulate`)
both fly these, so what is simulated headless is what the agent commands:

- `vehicle_run_up`: the flying start before t = 0, from rest onto the staging point
  p_d(0) + offset at ṗ_d(0)·γ̇_d(0) (`agent.core.maneuvers.flying_start`, as `cpf check` checks it,
  at `FlightTuning.run_up_accel_m_s2`); `run_up_setpoint` gives its setpoint at mission time.
- `pf_integral`: one control period of the integral correction of e_PF added to the position
  setpoint (PX4's velocity-loop integrator leaves an along-track lag at speed for seconds, and
  ᾱ turns every metre of it into a slower γ); off after arrival, outside the band, or with a
  zero rate; clamped in norm.
- `arrival_brake`: the braking segment after γ reaches t_f, from p_d(t_f) at the arrival
  velocity ṗ_d(t_f)·γ̇ along the path's tangent, within the mission's envelope
  (`agent.core.maneuvers.brake`, the same segment `cpf check` checks for separation).
- `braking_tick`: the core's arrival tick (which holds p_d(t_f)) with the braking setpoint
  instead and e_PF measured from it; the e_PF integral correction fades out over the braking
  (PX4's along-track lag it compensates vanishes as the vehicle stops).

Before and after coordinating, in the vehicle's own local NED frame (`SetpointNed`):

- `hover`: hold a point (READY, at the staging or run-up point).
- `go_to`: the carrot of a straight `Leg` (constant speed, or a trapezoidal profile from rest
  to rest), `elapsed_s` after it began, and `leg_done`: arrived within a tolerance and nearly
  stopped (STAGING, the descent); `within_autopilot`: a leg no faster on any axis than the
  autopilot's MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN.
- `descent_leg`: straight down to `handover_m` above home, the descent before the
  autopilot's LAND (None if the vehicle is already below that height).

A phase's guidance answers each offboard tick with a `Guided`: the setpoint, e_PF for the
safety monitor, and whether (and with which lifecycle event) the phase is over.

Units: metres and seconds; mission ENU unless a name says NED.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cached_property
from typing import Any, NamedTuple, Protocol

import numpy as np

from agent.core import vec3
from agent.core.coordination import CoordinatorParams, Setpoint, Tick
from agent.core.maneuvers import Segment, brake, brake_setpoint, flying_start, run_up_setpoint
from protocol.lifecycle import Event


class PfIntegralTuning(Protocol):
    """The e_PF integral's tuning (`agent.runtime.config.FlightTuning` has it)."""

    @property
    def pf_integral_per_s(self) -> float: ...
    @property
    def pf_integral_max_m(self) -> float: ...
    @property
    def pf_integral_band_m(self) -> float: ...


def vehicle_run_up(
    params: CoordinatorParams, staging_enu_m: np.ndarray, accel_m_s2: float, period_s: float
) -> Segment:
    """The flying start onto `staging_enu_m` at ṗ_d(0)·γ̇_d(0); duration 0: from the hover."""
    return flying_start(params.trajectory, staging_enu_m, params.gamma_dot0, accel_m_s2, period_s)


def run_up_tick(seg: Segment, t_s: float) -> Setpoint:
    """The setpoint at mission time `t_s` ≤ 0 of a run-up that ends at t = 0: hovering at its
    start before it begins (t < −T), then accelerating onto the staging point."""
    return Setpoint(*run_up_setpoint(seg, max(t_s + seg.duration_s, 0.0)))


def pf_integral(
    correction_enu_m: np.ndarray, tick: Tick, dt_s: float, tuning: PfIntegralTuning
) -> np.ndarray:
    """The correction after one period `dt_s` of integrating −e_PF (the same array if off)."""
    if tick.arrived or tuning.pf_integral_per_s <= 0:
        return correction_enu_m
    if tick.e_pf_m < tuning.pf_integral_band_m:  # on plain floats: one vehicle's tick
        step = vec3.scaled(vec3.xyz(tick.e_pf_enu_m), tuning.pf_integral_per_s * dt_s)
        corrected = vec3.sub(vec3.xyz(correction_enu_m), step)
        norm = vec3.norm(corrected)
        if norm > tuning.pf_integral_max_m:
            corrected = vec3.scaled(corrected, tuning.pf_integral_max_m / norm)
        correction_enu_m = np.array(corrected)
    return correction_enu_m


def arrival_brake(trajectory, pace: float, envelope) -> Segment:
    """Braking from p_d(t_f) at ṗ_d(t_f)·`pace` with the envelope's decelerations."""
    t_f = trajectory.t_f_s
    return brake(
        trajectory.position(t_f),
        trajectory.velocity(t_f) * pace,
        envelope.max_accel_h_m_s2,
        envelope.max_accel_v_m_s2,
    )


def braking_tick(
    tick: Tick, seg: Segment, tau_s: float, pos_enu_m: np.ndarray, correction_enu_m: np.ndarray
) -> tuple[Tick, np.ndarray]:
    """(the tick flying the braking τ seconds after arrival, the faded e_PF correction)."""
    pos, vel, acc = brake_setpoint(seg, tau_s)
    e_pf = np.asarray(pos_enu_m, dtype=float) - pos
    tick = dataclasses.replace(
        tick, setpoint=Setpoint(pos, vel, acc), e_pf_enu_m=e_pf, e_pf_m=float(np.linalg.norm(e_pf))
    )
    fade = max(0.0, 1.0 - tau_s / seg.duration_s) if seg.duration_s > 0 else 0.0
    return tick, correction_enu_m * fade


# --- before and after coordinating: local NED -------------------------------------------

SETTLED_SPEED_M_S = 0.3  # below this a leg's end counts as reached (with the tolerance)


class SetpointNed(NamedTuple):
    """A position-velocity-acceleration setpoint in the vehicle's local NED frame."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray


class Guided(NamedTuple):
    """What one offboard tick's guidance decided."""

    setpoint: SetpointNed | None
    e_pf_m: float | None = None  # for the safety monitor, while coordinating
    event: Event | None = None  # ends the phase (with `done`)
    why: dict[str, Any] = {}  # fields of the transition the event makes
    done: bool = False  # ends the loop


def hover(pos_ned_m: np.ndarray) -> SetpointNed:
    """Hold `pos_ned_m`: zero velocity and acceleration."""
    zero = np.zeros(3)
    return SetpointNed(np.asarray(pos_ned_m, dtype=float), zero, zero)


@dataclasses.dataclass(frozen=True)
class Leg:
    """A straight leg flown by a carrot (local NED): at constant speed from the start, or,
    with `accel_m_s2` > 0, a trapezoidal speed profile from rest to rest (accelerating and
    braking at `accel_m_s2`, cruising at `speed_m_s`), whose position, velocity and
    acceleration agree, so the autopilot follows it without the lag a jumping carrot leaves.
    Its derived values are computed once (the carrot asks for them several times a tick;
    their norms were ~60 % of a staging tick's guidance); `_replace` gives a new leg."""

    start_ned_m: np.ndarray
    target_ned_m: np.ndarray
    speed_m_s: float
    accel_m_s2: float = 0.0

    def _replace(self, **changes: Any) -> Leg:
        return dataclasses.replace(self, **changes)

    @cached_property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.target_ned_m - self.start_ned_m))

    @cached_property
    def unit(self) -> np.ndarray:
        dist = self.distance_m
        leg = self.target_ned_m - self.start_ned_m
        return leg / dist if dist > 1e-6 else np.zeros(3)

    @cached_property
    def peak_speed_m_s(self) -> float:
        """The speed the carrot reaches (below `speed_m_s` on a short profiled leg)."""
        if self.accel_m_s2 <= 0:
            return self.speed_m_s
        return min(self.speed_m_s, math.sqrt(self.accel_m_s2 * self.distance_m))

    @cached_property
    def duration_s(self) -> float:
        if self.accel_m_s2 <= 0:
            return self.distance_m / self.speed_m_s
        v = self.peak_speed_m_s
        return self.distance_m / v + v / self.accel_m_s2 if v > 0 else 0.0

    def progress(self, elapsed_s: float) -> tuple[float, float, float]:
        """(distance along, speed, acceleration along) of the carrot `elapsed_s` in."""
        t, dist, a = max(elapsed_s, 0.0), self.distance_m, self.accel_m_s2
        if a <= 0:
            along = min(dist, self.speed_m_s * t)
            return along, (self.speed_m_s if along < dist else 0.0), 0.0
        v = self.peak_speed_m_s
        t_a, total = v / a, self.duration_s
        if t >= total:
            return dist, 0.0, 0.0
        if t < t_a:
            return 0.5 * a * t * t, a * t, a
        left = total - t
        if left < t_a:
            return dist - 0.5 * a * left * left, a * left, -a
        return 0.5 * v * t_a + v * (t - t_a), v, 0.0


def go_to(leg: Leg, elapsed_s: float) -> tuple[SetpointNed, bool]:
    """(the carrot `elapsed_s` after the leg began, whether it is still moving): the carrot
    runs from the start along the leg's profile and stops on the target."""
    along, speed, accel = leg.progress(elapsed_s)
    unit = leg.unit
    moving = along < leg.distance_m
    return SetpointNed(leg.start_ned_m + unit * along, unit * speed, unit * accel), moving


def leg_done(
    leg: Leg, elapsed_s: float, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, tol_m: float
) -> bool:
    """The carrot has stopped on the target, and the vehicle is within `tol_m` of it and
    slower than `SETTLED_SPEED_M_S`."""
    if leg.progress(elapsed_s)[0] < leg.distance_m:
        return False
    here = float(np.linalg.norm(np.asarray(pos_ned_m) - leg.target_ned_m))
    return here < tol_m and float(np.linalg.norm(vel_ned_m_s)) < SETTLED_SPEED_M_S


def within_autopilot(leg: Leg, limits: dict[str, float], accel_m_s2: float) -> Leg:
    """`leg` with its speed lowered so that no axis asks more than the autopilot's own
    velocity limits (`limits`: MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN as read
    in pre-flight; a missing one limits nothing) and flown with the trapezoidal profile at
    `accel_m_s2` (0: the constant-speed carrot). PX4 clamps its velocity setpoint to these
    limits, so a carrot faster than them only runs away from the vehicle."""
    unit = leg.unit
    speed = leg.speed_m_s
    h = float(np.hypot(unit[0], unit[1]))
    vertical = "MPC_Z_VEL_MAX_DN" if unit[2] > 0 else "MPC_Z_VEL_MAX_UP"
    for share, name in ((h, "MPC_XY_VEL_MAX"), (abs(float(unit[2])), vertical)):
        if share > 1e-9 and name in limits and limits[name] > 0:
            speed = min(speed, limits[name] / share)
    return leg._replace(speed_m_s=speed, accel_m_s2=accel_m_s2)


def descent_leg(
    pos_ned_m: np.ndarray, home_local_ned_m: np.ndarray, handover_m: float, speed_m_s: float
) -> Leg | None:
    """Straight down to `handover_m` above home; None if already at or below it."""
    start = np.asarray(pos_ned_m, dtype=float)
    target = start.copy()
    target[2] = float(home_local_ned_m[2]) - handover_m
    return Leg(start, target, speed_m_s) if target[2] > start[2] else None
