"""The pure quadrotor model and cascade: no sockets, no clock."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.model import (
    CALM,
    Env,
    QuadModel,
    QuadParams,
    QuadState,
    Setpoint,
    initial_state,
    step,
)

DT = 1.0 / 250.0
P = QuadParams()


def fly(state: QuadState, sp: Setpoint, seconds: float, env: Env = CALM, params: QuadParams = P):
    """Fly `seconds`; also return the largest tilt (deg) and horizontal speed seen."""
    tilt, speed = 0.0, 0.0
    for _ in range(int(round(seconds / DT))):
        state = step(params, state, sp, DT, env)
        r, p, _ = state.euler_rad()
        tilt = max(tilt, math.degrees(math.acos(math.cos(r) * math.cos(p))))
        speed = max(speed, math.hypot(*state.vel_ned_m_s[:2]))
    return state, tilt, speed


def airborne(alt_m: float = 5.0) -> QuadState:
    s, _, _ = fly(initial_state(), Setpoint(pos_ned_m=(0.0, 0.0, -alt_m), yaw_rad=0.0), 8.0)
    return s


def test_resting_disarmed_vehicle_stays_on_the_ground():
    s, _, _ = fly(initial_state(0.3), Setpoint(), 2.0, Env(motors_on=False))
    assert s.on_ground and s.pos_ned_m == (0.0, 0.0, 0.0)
    assert s.yaw_rad == pytest.approx(0.3)


def test_takes_off_and_holds_a_position():
    s = airborne(5.0)
    assert not s.on_ground
    assert math.dist(s.pos_ned_m, (0.0, 0.0, -5.0)) < 0.05
    assert math.hypot(*s.vel_ned_m_s) < 0.05


def test_class_and_functional_forms_agree_exactly():
    model = QuadModel(P)
    a = b = initial_state()
    sp = Setpoint(pos_ned_m=(1.0, -2.0, -3.0), yaw_rad=0.5)
    for _ in range(500):
        a = model.step(a, sp, DT)
        b = step(P, b, sp, DT)
    assert a == b


def test_position_step_respects_tilt_and_velocity_limits():
    params = QuadParams(mpc_xy_vel_max_m_s=4.0)
    s, tilt, speed = fly(airborne(), Setpoint(pos_ned_m=(60.0, 0.0, -5.0)), 25.0, params=params)
    # PX4's SIH quad settles slowly after a step (its drag against the slow velocity
    # integrator): the reference position_step still holds 0.35 m rms / 0.49 m max off.
    assert math.dist(s.pos_ned_m, (60.0, 0.0, -5.0)) < 0.5
    assert speed < 4.0 * 1.1
    assert tilt <= P.mpc_tiltmax_air_deg + 2.0


def test_velocity_and_yaw_setpoints_are_tracked():
    # Against SIH's drag the velocity integrator closes the last part slowly (PX4: 5 m/s
    # commanded is 4.4 m/s after 8 s), so give it 20 s.
    s, _, _ = fly(airborne(), Setpoint(vel_ned_m_s=(2.0, -1.0, -0.5), yaw_rad=-2.0), 20.0)
    assert math.dist(s.vel_ned_m_s, (2.0, -1.0, -0.5)) < 0.1
    assert s.yaw_rad == pytest.approx(-2.0, abs=0.02)


def test_velocity_feed_forward_removes_ramp_lag():
    def ramp_error(with_ff: bool) -> float:
        s = airborne()
        for k in range(int(6.0 / DT)):
            t = k * DT
            sp = Setpoint(pos_ned_m=(2.0 * t, 0.0, -5.0),
                          vel_ned_m_s=(2.0 if with_ff else math.nan, math.nan, math.nan))
            s = step(P, s, sp, DT)
        return abs(s.pos_ned_m[0] - 2.0 * 6.0)

    # Drag leaves a lag feed-forward velocity does not remove (PX4 lags ~0.2 s of travel on
    # the reference trajectories), but feed-forward removes most of it.
    assert ramp_error(True) < 0.3 < 0.5 * ramp_error(False)


def test_acceleration_only_setpoint_accelerates_at_that_rate():
    s0 = airborne()
    s, _, _ = fly(s0, Setpoint(acc_ned_m_s2=(1.0, 0.0, 0.0)), 2.0)
    # SIH's linear drag (SIH_KDV / SIH_MASS = 1/s) works against it: v = a (1 - e^-t).
    assert s.vel_ned_m_s[0] == pytest.approx(1.0 * (1.0 - math.exp(-2.0)), rel=0.2)


def test_push_is_rejected_and_wind_is_held_against():
    s, _, _ = fly(airborne(), Setpoint(pos_ned_m=(0.0, 0.0, -5.0)), 0.5,
                  Env(force_ned_n=(15.0, 0.0, 0.0)))  # fmt: skip
    assert s.pos_ned_m[0] > 0.2  # it was pushed
    s, _, _ = fly(s, Setpoint(pos_ned_m=(0.0, 0.0, -5.0)), 15.0, Env(wind_ned_m_s=(0.0, 5.0, 0)))
    assert math.dist(s.pos_ned_m, (0.0, 0.0, -5.0)) < 0.15  # the integrator holds it


def test_motors_off_in_the_air_falls_to_the_ground():
    s, _, _ = fly(airborne(3.0), Setpoint(), 3.0, Env(motors_on=False))
    assert s.on_ground and s.pos_ned_m[2] == 0.0


def test_one_failed_rotor_loses_the_vehicle():
    s, tilt, _ = fly(airborne(10.0), Setpoint(pos_ned_m=(0.0, 0.0, -10.0)), 4.0,
                     Env(rotor_health=(0.0, 1.0, 1.0, 1.0)))  # fmt: skip
    assert s.on_ground or tilt > 60.0


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(*[st.floats(-50, 50)] * 3),
    st.tuples(*[st.floats(-20, 20) | st.just(math.nan)] * 3),
    st.tuples(*[st.floats(-30, 30) | st.just(math.nan)] * 3),
    st.floats(-10, 10) | st.just(math.nan),
)
def test_any_setpoint_keeps_the_state_finite_and_unit(pos, vel, acc, yaw):
    s = initial_state()
    sp = Setpoint(pos, vel, acc, yaw)
    for _ in range(400):
        s = step(P, s, sp, DT)
    assert all(math.isfinite(c) for c in (*s.pos_ned_m, *s.vel_ned_m_s, *s.q))
    assert math.hypot(*s.q) == pytest.approx(1.0)
    assert s.pos_ned_m[2] <= 0.0


def test_attitude_setpoints_fly_the_attitude_and_thrust_given():
    s0 = airborne(10.0)
    hover = QuadModel(P).hover_thrust_fraction()
    level = (1.0, 0.0, 0.0, 0.0)
    s, _, _ = fly(s0, Setpoint(att_q=level, thrust_frac=hover), 2.0)
    assert abs(s.pos_ned_m[2] - s0.pos_ned_m[2]) < 0.5 and math.hypot(*s.vel_ned_m_s[:2]) < 0.2
    half = math.radians(-10.0) / 2.0  # pitch 10° nose down (FRD: negative pitch)
    s, tilt, _ = fly(s0, Setpoint(att_q=(math.cos(half), 0.0, math.sin(half), 0.0),
                                  thrust_frac=hover / math.cos(2 * half)), 3.0)  # fmt: skip
    assert s.vel_ned_m_s[0] > 1.0 and abs(s.vel_ned_m_s[1]) < 0.2
    assert tilt == pytest.approx(10.0, abs=1.5)
    s, _, _ = fly(s0, Setpoint(thrust_frac=hover, body_rate_rad_s=(0.0, 0.0, 0.5)), 2.0)
    assert s.yaw_rad == pytest.approx(1.0, abs=0.15)  # 0.5 rad/s for 2 s
