"""Guidance around the coordination core, as pure functions of the tick and the segment.

- `arrival_brake`: the braking segment after γ reaches t_f, from p_d(t_f) at the arrival
  velocity ṗ_d(t_f)·γ̇ along the path's tangent, within the mission's envelope
  (`agent.core.maneuvers.brake`, the same segment `cpf check` checks for separation).
- `braking_tick`: the core's arrival tick (which holds p_d(t_f)) with the braking setpoint
  instead and e_PF measured from it; the e_PF integral correction fades out over the braking
  (PX4's along-track lag it compensates vanishes as the vehicle stops).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.core.coordination import Setpoint, Tick
from agent.core.maneuvers import Segment, brake, brake_setpoint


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
