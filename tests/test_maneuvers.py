"""The run-up and the brake: exact uniform-acceleration segments that join the path's ends."""

import math

import numpy as np
import pytest

from agent.core.bezier import Bezier
from agent.core.envelope import plan_peaks
from agent.core.maneuvers import brake, brake_setpoint, run_up, run_up_setpoint, sample
from agent.core.pace import PaceSchedule


def test_run_up_reaches_staging_at_initial_velocity():
    staging = np.array([10.0, 20.0, 25.0])
    v0 = np.array([0.0, 6.0, 0.5])
    ru = run_up(staging, v0, accel_m_s2=3.0, period_s=0.02)
    assert ru.duration_s == pytest.approx(round(ru.duration_s / 0.02) * 0.02)
    assert ru.duration_s >= np.linalg.norm(v0) / 3.0
    pos, vel, _ = run_up_setpoint(ru, ru.duration_s)
    assert np.allclose(pos, staging) and np.allclose(vel, v0)
    pos0, vel0, _ = run_up_setpoint(ru, 0.0)
    assert np.allclose(vel0, 0.0) and np.allclose(pos0, ru.start_enu_m)


def test_no_run_up_from_the_hover():
    ru = run_up(np.ones(3), np.array([0.0, 5.0, 0.0]), accel_m_s2=0.0, period_s=0.02)
    assert ru.duration_s == 0.0 and np.allclose(ru.start_enu_m, 1.0)


@pytest.mark.parametrize("v", [(0.0, 8.0, 0.0), (3.0, 4.0, -2.0), (0.0, 0.0, 2.5)])
def test_brake_stops_on_the_tangent_within_limits(v):
    end = np.array([5.0, 150.0, 20.0])
    v = np.array(v)
    br = brake(end, v, max_decel_h_m_s2=3.0, max_decel_v_m_s2=1.0)
    acc = br.acc_enu_m_s2
    assert math.hypot(acc[0], acc[1]) <= 3.0 + 1e-9 and abs(acc[2]) <= 1.0 + 1e-9
    stop, vel, acc_end = brake_setpoint(br, br.duration_s + 5.0)
    assert np.allclose(vel, 0.0) and np.allclose(acc_end, 0.0)
    ahead = stop - end
    assert np.allclose(np.cross(ahead, v), 0.0, atol=1e-9) and float(ahead @ v) > 0
    speed = np.linalg.norm(v)
    assert br.distance_m == pytest.approx(speed * br.duration_s / 2)
    path = sample(br, 50)
    assert np.allclose(path[0], end) and np.allclose(path[-1], stop)


def test_peaks_scale_with_the_highest_pace():
    traj = Bezier(np.array([[0.0, 0.0, 10.0], [0.0, 50.0, 10.0], [0.0, 100.0, 20.0]]), 20.0)
    slow = plan_peaks(traj, PaceSchedule(1.0))
    fast = plan_peaks(traj, PaceSchedule(1.0, [(10.0, 1.4)]))
    assert fast.speed_h_m_s == pytest.approx(1.4 * slow.speed_h_m_s)
    assert fast.accel_v_m_s2 == pytest.approx(1.4**2 * slow.accel_v_m_s2)
    assert slow.speed_up_m_s == pytest.approx(1.0) and slow.speed_down_m_s == 0.0
    assert slow.speed_h_m_s == pytest.approx(5.0)
