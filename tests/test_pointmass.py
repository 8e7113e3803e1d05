"""The translational quadrotor model tracks setpoints the way PX4 does, within its limits."""

import numpy as np

from agent.core.coordination import Setpoint
from sim.pointmass import PointMass, PointMassParams


def run(model, state, setpoint_at, seconds, dt=0.02):
    out = []
    for k in range(int(seconds / dt)):
        state = model.step(state, setpoint_at(k * dt), dt)
        out.append(state)
    return out


def test_converges_onto_a_moving_setpoint_with_feed_forward():
    model = PointMass()
    vel = np.array([0.0, 8.0, 0.0])
    state = model.initial_state(np.array([3.0, -4.0, 20.0]), np.zeros(3))
    states = run(model, state, lambda t: Setpoint(vel * t, vel, np.zeros(3)), 15.0)
    err = [np.linalg.norm(s.pos_enu_m - vel * 0.02 * (k + 1)) for k, s in enumerate(states)]
    # Air drag leaves a lag that only the slow velocity integrator removes, as in PX4 (its
    # trajectory_line_6 cruise at 6 m/s is still 0.36 m behind at best after 17 s).
    assert err[-1] < 0.4
    assert max(err[-50:]) < 0.05 * err[0]


def test_respects_speed_and_climb_limits():
    p = PointMassParams()
    model = PointMass(p)
    state = model.initial_state(np.zeros(3), np.zeros(3))
    far = Setpoint(np.array([500.0, 500.0, 200.0]), np.zeros(3), np.zeros(3))
    states = run(model, state, lambda t: far, 20.0)
    speeds_xy = [np.hypot(*s.vel_enu_m_s[:2]) for s in states]
    climbs = [s.vel_enu_m_s[2] for s in states]
    assert max(speeds_xy) <= p.vel_max_xy_m_s * 1.05
    assert max(climbs) <= p.vel_max_up_m_s * 1.05
    # PX4's SIH quad tops out where drag balances 45° of tilt (~9.8 m/s), not at
    # MPC_XY_VEL_MAX (reference velocity_horizontal: 12 m/s commanded reaches 9.8).
    assert abs(max(speeds_xy) - p.top_speed_xy_m_s) <= 0.05 * p.top_speed_xy_m_s
    assert p.top_speed_xy_m_s < 10.0


def test_holds_a_fixed_point_after_braking():
    model = PointMass()
    state = model.initial_state(np.zeros(3), np.array([0.0, 10.0, 0.0]))
    hold = Setpoint(np.zeros(3), np.zeros(3), np.zeros(3))
    states = run(model, state, lambda t: hold, 20.0)
    assert np.linalg.norm(states[-1].pos_enu_m) < 0.05
    assert np.linalg.norm(states[-1].vel_enu_m_s) < 0.05


def test_a_fleet_steps_at_once_exactly_as_each_vehicle_alone():
    """(N, 3) states and setpoints, some saturating, give each vehicle's own trajectory."""
    from types import SimpleNamespace

    rng = np.random.default_rng(4)
    model = PointMass()
    n = 7
    pos0, vel0 = rng.normal(0, 5, (n, 3)), rng.normal(0, 4, (n, 3))
    fleet = model.initial_state(pos0, vel0)
    alone = [model.initial_state(pos0[i], vel0[i]) for i in range(n)]
    for k in range(200):
        sp = SimpleNamespace(
            pos_enu_m=rng.normal(0, 30, (n, 3)),
            vel_enu_m_s=rng.normal(0, 8, (n, 3)),
            acc_enu_m_s2=rng.normal(0, 6, (n, 3)) * (k % 3 == 0),
        )
        fleet = model.step(fleet, sp, 0.02)
        for i in range(n):
            one = SimpleNamespace(
                pos_enu_m=sp.pos_enu_m[i],
                vel_enu_m_s=sp.vel_enu_m_s[i],
                acc_enu_m_s2=sp.acc_enu_m_s2[i],
            )
            alone[i] = model.step(alone[i], one, 0.02)
    for i in range(n):
        for name in ("pos_enu_m", "vel_enu_m_s", "acc_enu_m_s2", "vel_int_m_s"):
            assert np.array_equal(getattr(fleet, name)[i], getattr(alone[i], name)), name


def test_a_zero_horizontal_limit_holds_every_vehicle_in_place_without_nan():
    """With no horizontal speed (or no tilt) allowed, a vehicle asked to move stays where it
    is, and so does one beside it that was asked for nothing: the limit is applied to the
    fleet at once, and the one within it must not become 0 / 0."""
    for params in (PointMassParams(vel_max_xy_m_s=0.0), PointMassParams(tilt_max_deg=0.0)):
        model = PointMass(params)
        start = np.array([[0.0, 0.0, 10.0], [20.0, 0.0, 10.0]])
        state = model.initial_state(start, np.zeros((2, 3)))
        goal = np.array([[0.0, 0.0, 10.0], [20.0, 15.0, 10.0]])  # the second one asked to move
        for _ in range(100):
            state = model.step(state, Setpoint(goal, np.zeros((2, 3)), np.zeros((2, 3))), 0.02)
        assert np.isfinite(state.pos_enu_m).all()
        assert np.allclose(state.pos_enu_m[0], start[0])
        assert abs(state.pos_enu_m[1, 1] - start[1, 1]) < 1e-9
