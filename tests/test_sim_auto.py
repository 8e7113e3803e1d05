"""sim/auto.py: PX4's auto-mode guidance as pure functions, and one vehicle flying it."""

from __future__ import annotations

import math

import pytest

from sim import auto
from sim.px4modes import rtl_return_alt_m
from sim.vehicle import Mode, Vehicle

PX4 = {"NAV_ACC_RAD": 2.0, "RTL_RETURN_ALT": 30.0, "RTL_MIN_DIST": 10.0, "RTL_CONE_ANG": 45.0}


@pytest.mark.parametrize(
    ("dist_m", "alt_m", "want_m"),
    [
        (0.5, 8.0, 8.0),  # over home: no climb (2 × distance is below the current altitude)
        (1.5, 1.0, 3.0),  # within NAV_ACC_RAD: 2 × distance
        (6.0, 2.0, 6.0),  # inside RTL_MIN_DIST: the 45° cone, 6 m out → 6 m up
        (3.0, 1.0, 4.0),  # the cone, but at least 2 × NAV_ACC_RAD
        (25.0, 8.0, 30.0),  # farther: RTL_RETURN_ALT
        (25.0, 42.0, 42.0),  # never descends before home
    ],
)
def test_rtl_return_altitude_follows_px4s_cone_rule(dist_m, alt_m, want_m):
    pos_ned_m = (dist_m * 0.6, dist_m * 0.8, -alt_m)  # any bearing: only the distance counts
    assert rtl_return_alt_m(PX4, pos_ned_m) == pytest.approx(want_m)


def test_orbit_setpoint_runs_round_the_circle_at_the_asked_speed():
    orbit = auto.Orbit((10.0, -5.0), 4.0, 2.0, -6.0, t0_s=0.0, bearing0_rad=0.0)
    for t in (0.0, 1.0, 3.7):
        sp = auto.orbit_setpoint((0.0, 0.0, -6.0), orbit, t)
        n, e, d = sp.pos_ned_m
        assert math.hypot(n - 10.0, e + 5.0) == pytest.approx(4.0)
        assert math.hypot(*sp.vel_ned_m_s[:2]) == pytest.approx(2.0)
        assert math.hypot(*sp.acc_ned_m_s2[:2]) == pytest.approx(2.0**2 / 4.0)
        assert d == -6.0
    # clockwise seen from above (radius > 0): from north of the centre it heads east
    assert auto.orbit_setpoint((0, 0, 0), orbit, 0.0).vel_ned_m_s[1] > 0
    ccw = auto.Orbit((10.0, -5.0), -4.0, 2.0, -6.0)
    assert auto.orbit_setpoint((0, 0, 0), ccw, 0.0).vel_ned_m_s[1] < 0


def test_goto_flies_at_cruise_speed_and_hands_back_to_hold_near_the_point():
    far = auto.goto_setpoint((0.0, 0.0, -5.0), (30.0, 40.0, -5.0), 0.0, {})
    assert math.hypot(*far.vel_ned_m_s[:2]) == pytest.approx(5.0)  # MPC_XY_CRUISE
    assert far.vel_ned_m_s[0] / far.vel_ned_m_s[1] == pytest.approx(30.0 / 40.0)
    assert auto.goto_setpoint((0.0, 0.0, -5.0), (1.0, 1.0, -5.0), 0.0, {}) is None


def _fly(v: Vehicle, seconds: float, t: float, dt: float = 1 / 250) -> float:
    for _ in range(int(round(seconds / dt))):
        v.tick(t, dt)
        t += dt
    return t


def test_a_vehicle_flies_a_mission_from_the_ground_and_holds_at_its_end():
    v = Vehicle(1)
    items = (
        auto.Item(0, auto.NAV_WAYPOINT, (0.0, 0.0, -4.0)),
        auto.Item(1, auto.DO_CHANGE_SPEED, param2=2.0),
        auto.Item(2, auto.NAV_WAYPOINT, (12.0, 0.0, -4.0), param1=1.0),  # hold 1 s there
        auto.Item(3, 206),  # a camera item: passed at once
        auto.Item(4, auto.NAV_WAYPOINT, (12.0, 8.0, -4.0)),
    )
    assert v.request_mode(Mode.MISSION, 0.0) != 0  # no mission yet: refused
    v.auto.set_items(items)
    assert v.arm(0.0) == 0 and v.request_mode(Mode.MISSION, 0.0) == 0
    t, fastest = 0.0, 0.0
    reached: list[int] = []
    while t < 60.0 and v.mode == Mode.MISSION:
        t = _fly(v, 0.1, t)
        fastest = max(fastest, math.hypot(*v.state.vel_ned_m_s[:2]))
        reached += list(v.auto.reached)
        v.auto.reached.clear()
    assert reached == [0, 1, 2, 3, 4]
    assert v.mode == Mode.HOLD and v.auto.finished
    _fly(v, 5.0, t)
    assert fastest < 2.3  # the DO_CHANGE_SPEED speed, not MPC_XY_CRUISE
    assert v.state.pos_ned_m == pytest.approx((12.0, 8.0, -4.0), abs=0.3)  # at the item


def test_a_mission_ending_in_a_land_item_lands_there_and_disarms():
    """PX4's land detector, not the first touch of the ground, ends the NAV_LAND item; then
    the vehicle disarms after COM_DISARM_LAND, as after any landing."""
    v = Vehicle(1)
    nan = math.nan
    v.auto.set_items((
        auto.Item(0, auto.NAV_TAKEOFF, (nan, nan, -6.0)),
        auto.Item(1, auto.NAV_WAYPOINT, (8.0, -6.0, -6.0), param1=1.0),
        auto.Item(2, auto.NAV_LAND, (8.0, -6.0, 0.0)),
    ))  # fmt: skip
    assert v.arm(0.0) == 0 and v.request_mode(Mode.MISSION, 0.0) == 0
    t, top = 0.0, 0.0
    while t < 60.0 and v.armed:
        t = _fly(v, 0.1, t)
        top = max(top, -v.state.pos_ned_m[2])
    assert not v.armed and v.landed and v.auto.finished
    assert top == pytest.approx(6.0, abs=0.8)
    assert v.state.pos_ned_m[:2] == pytest.approx((8.0, -6.0), abs=0.6)
