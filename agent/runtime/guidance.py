"""Guidance around the coordination core, as pure functions of the tick and the segment.

The agent (`agent.runtime.agent`) and the headless fleet (`agent.headless`, `cpf simulate`)
both fly these, so what is simulated headless is what the agent commands:

- `vehicle_run_up`: the flying start before t = 0, from rest onto the staging point
  p_d(0) + offset at ṗ_d(0)·γ̇_d(0) (`agent.core.maneuvers.run_up`, as `cpf check` checks it,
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
- `go_to`: the carrot of a straight `Leg` at constant speed, `elapsed_s` after it began,
  and `leg_done`: arrived within a tolerance and nearly stopped (STAGING, the descent).
- `descent_leg`: straight down to `handover_m` above home, the descent before the
  autopilot's LAND (None if the vehicle is already below that height).

A phase's guidance answers each offboard tick with a `Guided`: the setpoint, e_PF for the
safety monitor, and whether (and with which lifecycle event) the phase is over.

Units: metres and seconds; mission ENU unless a name says NED.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import numpy as np

from agent.core.coordination import CoordinatorParams, Setpoint, Tick
from agent.core.maneuvers import Segment, brake, brake_setpoint, run_up, run_up_setpoint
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
    v0 = params.trajectory.velocity(0.0) * params.gamma_dot0
    return run_up(staging_enu_m, v0, accel_m_s2, period_s)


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
    if tick.e_pf_m < tuning.pf_integral_band_m:
        correction_enu_m = correction_enu_m - tuning.pf_integral_per_s * dt_s * tick.e_pf_enu_m
        norm = float(np.linalg.norm(correction_enu_m))
        if norm > tuning.pf_integral_max_m:
            correction_enu_m = correction_enu_m * (tuning.pf_integral_max_m / norm)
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


class Leg(NamedTuple):
    """A straight leg flown by a carrot at constant speed (local NED)."""

    start_ned_m: np.ndarray
    target_ned_m: np.ndarray
    speed_m_s: float

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.target_ned_m - self.start_ned_m))

    @property
    def unit(self) -> np.ndarray:
        dist = self.distance_m
        leg = self.target_ned_m - self.start_ned_m
        return leg / dist if dist > 1e-6 else np.zeros(3)

    @property
    def duration_s(self) -> float:
        return self.distance_m / self.speed_m_s


def go_to(leg: Leg, elapsed_s: float) -> tuple[SetpointNed, bool]:
    """(the carrot `elapsed_s` after the leg began, whether it is still moving): the carrot
    runs from the start at the leg's speed and stops on the target."""
    dist = leg.distance_m
    along = min(dist, leg.speed_m_s * max(elapsed_s, 0.0))
    moving = along < dist
    unit = leg.unit
    vel = unit * leg.speed_m_s if moving else np.zeros(3)
    return SetpointNed(leg.start_ned_m + unit * along, vel, np.zeros(3)), moving


def leg_done(
    leg: Leg, elapsed_s: float, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, tol_m: float
) -> bool:
    """The carrot has stopped on the target, and the vehicle is within `tol_m` of it and
    slower than `SETTLED_SPEED_M_S`."""
    if leg.speed_m_s * max(elapsed_s, 0.0) < leg.distance_m:
        return False
    here = float(np.linalg.norm(np.asarray(pos_ned_m) - leg.target_ned_m))
    return here < tol_m and float(np.linalg.norm(vel_ned_m_s)) < SETTLED_SPEED_M_S


def descent_leg(
    pos_ned_m: np.ndarray, home_local_ned_m: np.ndarray, handover_m: float, speed_m_s: float
) -> Leg | None:
    """Straight down to `handover_m` above home; None if already at or below it."""
    start = np.asarray(pos_ned_m, dtype=float)
    target = start.copy()
    target[2] = float(home_local_ned_m[2]) - handover_m
    return Leg(start, target, speed_m_s) if target[2] > start[2] else None
