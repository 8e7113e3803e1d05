"""The agent's guidance around the core (what `cpf agent` and `cpf simulate` both fly): braking
after arrival continues along the path's tangent and stops within the mission's envelope
instead of jumping back to hold p_d(t_f); the e_PF integral pulls the position setpoint against
a steady lag, within its band and clamp; the run-up reaches the staging point at t = 0."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from agent.core.coordination import VehicleCoordinator
from agent.runtime.config import FlightTuning
from agent.runtime.guidance import (
    arrival_brake,
    braking_tick,
    pf_integral,
    run_up_tick,
    vehicle_run_up,
)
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


def _lagging_tick(e_pf_enu_m, arrived=False):
    mission = load_mission(PAIR)
    coord = VehicleCoordinator(mission, 1)
    coord.start(0.0)
    tick = coord.step(0.0, coord.params.trajectory.position(0.0))
    e = np.asarray(e_pf_enu_m, dtype=float)
    return dataclasses.replace(tick, e_pf_enu_m=e, e_pf_m=float(np.linalg.norm(e)), arrived=arrived)


def test_pf_integral_pulls_the_setpoint_ahead_of_a_steady_lag_up_to_its_clamp():
    tuning = FlightTuning()  # the agent's defaults: 0.3 /s, clamp 2 m, band 3 m
    lag = _lagging_tick([0.0, -1.0, 0.0])  # 1 m behind, northbound
    c = np.zeros(3)
    c = pf_integral(c, lag, 0.0, tuning)  # the first tick integrates nothing
    assert np.allclose(c, 0.0)
    for _ in range(50):  # one second at 50 Hz
        c = pf_integral(c, lag, 0.02, tuning)
    assert np.allclose(c, [0.0, 0.3, 0.0])
    for _ in range(1000):
        c = pf_integral(c, lag, 0.02, tuning)
    assert np.allclose(c, [0.0, tuning.pf_integral_max_m, 0.0])


def test_pf_integral_holds_outside_its_band_after_arrival_and_when_off():
    tuning = FlightTuning()
    c = np.array([0.0, 0.5, 0.0])
    far = _lagging_tick([0.0, -(tuning.pf_integral_band_m + 1.0), 0.0])  # an initial offset
    assert np.array_equal(pf_integral(c, far, 0.02, tuning), c)
    assert np.array_equal(pf_integral(c, _lagging_tick([0, -1, 0], True), 0.02, tuning), c)
    off = dataclasses.replace(tuning, pf_integral_per_s=0.0)
    assert np.array_equal(pf_integral(c, _lagging_tick([0.0, -1.0, 0.0]), 0.02, off), c)


def test_run_up_hovers_then_reaches_the_staging_point_at_t0_at_the_initial_velocity():
    mission = load_mission(PAIR)
    params = VehicleCoordinator(mission, 1).params
    staging = params.trajectory.position(0.0)
    seg = vehicle_run_up(params, staging, FlightTuning().run_up_accel_m_s2, 0.02)
    v0 = params.trajectory.velocity(0.0) * params.gamma_dot0
    assert seg.duration_s > 0
    before = run_up_tick(seg, -seg.duration_s - 1.0)
    assert np.allclose(before.pos_enu_m, seg.start_enu_m) and np.allclose(before.vel_enu_m_s, 0)
    at0 = run_up_tick(seg, 0.0)
    assert np.allclose(at0.pos_enu_m, staging) and np.allclose(at0.vel_enu_m_s, v0)
