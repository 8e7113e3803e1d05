"""Braking after arrival: the agent's setpoint continues along the path's tangent and stops
within the mission's envelope, instead of jumping back to hold p_d(t_f)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.core.coordination import VehicleCoordinator
from agent.runtime.guidance import arrival_brake, braking_tick
from protocol.mission import load_mission

PAIR = Path(__file__).parent / "missions" / "pair.toml"


def _arrival():
    mission = load_mission(PAIR)
    coord = VehicleCoordinator(mission, 1)
    coord.start(0.0)
    traj = coord.params.trajectory
    tick = coord.step(mission.duration_s + 1.0, traj.position(traj.t_f_s))  # γ clamps at t_f
    assert tick.arrived
    return mission, traj, tick


def test_brake_stops_beyond_the_final_point_within_the_envelope():
    mission, traj, _ = _arrival()
    seg = arrival_brake(traj, 1.2, mission.envelope)
    # pair.toml flies 3 m/s north; at pace 1.2, 3.6 m/s braked at 3 m/s² (default envelope).
    assert np.isclose(seg.duration_s, 3.6 / 3.0)
    assert np.allclose(seg.end_enu_m, traj.position(traj.t_f_s) + [0.0, 3.6**2 / 6.0, 0.0])


def test_braking_tick_flies_the_brake_and_measures_e_pf_from_it():
    mission, traj, tick = _arrival()
    seg = arrival_brake(traj, 1.2, mission.envelope)
    end = traj.position(traj.t_f_s)
    assert np.allclose(tick.setpoint.pos_enu_m, end)  # the core alone would hold p_d(t_f)
    correction = np.array([0.0, 1.0, 0.0])
    half, faded = braking_tick(tick, seg, seg.duration_s / 2, end, correction)
    assert half.setpoint.pos_enu_m[1] > end[1] and 0 < half.setpoint.vel_enu_m_s[1] < 3.6
    assert np.isclose(half.e_pf_m, half.setpoint.pos_enu_m[1] - end[1])
    assert np.allclose(faded, correction / 2)
    stopped, gone = braking_tick(tick, seg, seg.duration_s + 1.0, seg.end_enu_m, correction)
    assert np.allclose(stopped.setpoint.vel_enu_m_s, 0) and stopped.e_pf_m < 1e-9
    assert np.allclose(stopped.setpoint.acc_enu_m_s2, 0) and np.allclose(gone, 0)
