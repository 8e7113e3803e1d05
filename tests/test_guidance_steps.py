"""Guidance before and after coordinating: hover, the go-to carrot, the descent leg."""

from __future__ import annotations

import numpy as np
import pytest

from agent.runtime.guidance import Leg, descent_leg, go_to, hover, leg_done

START = np.array([0.0, 0.0, -5.0])
TARGET = np.array([30.0, 40.0, -5.0])  # 50 m north-east, same height
LEG = Leg(START, TARGET, 5.0)  # 10 s at 5 m/s


def test_hover_holds_the_point_at_rest():
    sp = hover(TARGET)
    assert np.array_equal(sp.pos_ned_m, TARGET)
    assert not sp.vel_ned_m_s.any() and not sp.acc_ned_m_s2.any()


def test_the_carrot_runs_along_the_leg_at_its_speed_then_stops_on_the_target():
    sp, moving = go_to(LEG, 4.0)
    assert moving
    np.testing.assert_allclose(sp.pos_ned_m, [12.0, 16.0, -5.0])
    np.testing.assert_allclose(sp.vel_ned_m_s, [3.0, 4.0, 0.0])
    assert not sp.acc_ned_m_s2.any()
    sp, moving = go_to(LEG, 12.0)
    assert not moving and np.array_equal(sp.pos_ned_m, TARGET) and not sp.vel_ned_m_s.any()
    assert LEG.duration_s == pytest.approx(10.0)


def test_the_carrot_starts_at_the_start_and_a_zero_leg_holds():
    sp, _ = go_to(LEG, -1.0)
    np.testing.assert_allclose(sp.pos_ned_m, START)
    sp, moving = go_to(Leg(START, START.copy(), 3.0), 1.0)
    assert not moving and np.array_equal(sp.pos_ned_m, START) and not sp.vel_ned_m_s.any()


def test_a_leg_is_done_only_when_the_carrot_stopped_and_the_vehicle_is_there_and_slow():
    slow = np.array([0.1, 0.1, 0.0])
    assert not leg_done(LEG, 9.0, TARGET, slow, 1.0)  # carrot still moving
    assert leg_done(LEG, 10.5, TARGET + [0.5, 0.0, 0.0], slow, 1.0)
    assert not leg_done(LEG, 10.5, TARGET + [1.5, 0.0, 0.0], slow, 1.0)  # too far
    assert not leg_done(LEG, 10.5, TARGET, np.array([0.4, 0.0, 0.0]), 1.0)  # still moving


def test_descent_goes_straight_down_to_the_handover_height_above_home():
    home = np.array([1.0, 2.0, 0.5])  # home's local NED: 0.5 m below the local origin
    leg = descent_leg(np.array([10.0, 20.0, -12.0]), home, 3.0, 2.0)
    assert leg is not None
    np.testing.assert_allclose(leg.target_ned_m, [10.0, 20.0, -2.5])
    assert leg.duration_s == pytest.approx(9.5 / 2.0)
    sp, _ = go_to(leg, 1.0)
    np.testing.assert_allclose(sp.vel_ned_m_s, [0.0, 0.0, 2.0])  # down at the descent speed


def test_no_descent_leg_when_already_below_the_handover_height():
    assert descent_leg(np.array([0.0, 0.0, -2.0]), np.zeros(3), 3.0, 2.0) is None
