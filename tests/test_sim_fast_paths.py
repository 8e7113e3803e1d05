"""The physics step's shortcuts give the general path's result to the last bit (seeded).

Each shortcut (the mixer when all of the yaw fits, the attitude's first quaternion case, the
vehicle's OFFBOARD setpoint, the land detector's in-air skip) is checked against the general
computation it stands for, on random and boundary inputs, comparing float bits (.hex()).
"""

from __future__ import annotations

import math
import random

from sim.cascade import _attitude_from_thrust, _mix_k, _yaw_share
from sim.model import QuadParams, Setpoint
from sim.navigator import auto_setpoint, mode_setpoint, takeoff_handling
from sim.quat import _quat_from_rot, quat_from_yaw
from sim.vehicle import Mode, Vehicle

DT = 1.0 / 250.0


def _bits(values) -> list[str]:
    return [float(v).hex() for v in values]


def _mix_general(k, thrust, tx, ty, tz):
    """The X mixer as written before its shortcut: yaw share, then both clamps."""
    a, b, c = -tx / k.arm_roll, ty / k.arm_pitch, tz / k.yaw_per_n
    tmax = k.rotor_max_n
    b1, b2 = (thrust + a + b) / 4.0, (thrust - a - b) / 4.0
    b3, b4 = (thrust - a + b) / 4.0, (thrust + a - b) / 4.0
    y, ny = c / 4.0, -c / 4.0
    kk = _yaw_share(_yaw_share(1.0, b1, b2, y, tmax), b3, b4, ny, tmax)
    out = (b1 + kk * y, b2 + kk * y, b3 + kk * ny, b4 + kk * ny)
    out = tuple(t if t < tmax else tmax for t in out)
    return tuple(t if t > 0.0 else 0.0 for t in out)


def test_the_mixer_shortcut_gives_the_general_mixers_commands():
    k = QuadParams().derived
    rng = random.Random(11)
    cases = [(0.0, 0.0, 0.0, 0.0), (20.0, 0.0, 0.0, 0.0), (9.8, 0.0, 0.0, -0.0),
             (9.8, 1e-3, -2e-3, 0.05), (40.0, 3.0, 3.0, 1.0), (9.8, math.nan, 0.0, 0.0)]
    for _ in range(20000):
        scale = rng.choice((1e-3, 0.1, 1.0, 5.0))
        cases.append((rng.uniform(0.0, 22.0), rng.gauss(0.0, scale), rng.gauss(0.0, scale),
                      rng.gauss(0.0, scale / 10.0)))  # fmt: skip
    for thrust, tx, ty, tz in cases:
        assert _bits(_mix_k(k, thrust, tx, ty, tz)) == _bits(
            _mix_general(k, thrust, tx, ty, tz)
        ), (thrust, tx, ty, tz)


def test_the_attitudes_first_quaternion_case_is_quat_from_rot():
    rng = random.Random(12)
    for _ in range(20000):
        tx, ty = rng.gauss(0.0, 0.3), rng.gauss(0.0, 0.3)
        tz = -abs(rng.gauss(0.5, 0.3))
        fn = math.sqrt(tx**2 + ty**2 + tz**2)
        yaw = rng.uniform(-math.pi, math.pi)
        cx, cy = math.cos(yaw), math.sin(yaw)
        q = _attitude_from_thrust(tx, ty, tz, fn, yaw, cx, cy)
        # the rotation bodyzToAttitude builds, handed to _quat_from_rot whole
        zx, zy, zz = -tx / fn, -ty / fn, -tz / fn
        yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
        yn = math.sqrt(yx * yx + yy * yy + yz * yz)
        if fn < 1e-9 or yn < 1e-9:
            assert _bits(q) == _bits(quat_from_yaw(yaw))
            continue
        yx, yy, yz = yx / yn, yy / yn, yz / yn
        xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
        assert _bits(q) == _bits(_quat_from_rot(xx, yx, zx, xy, yy, zy, xz, yz, zz))


def test_offboard_flight_takes_the_navigators_setpoint_and_the_detector_skip_changes_nothing():
    v = Vehicle()
    t = 0.0
    v.set_param("MIS_TAKEOFF_ALT", 4.0)
    v.arm(t)
    v.takeoff(t)
    for _ in range(int(14.0 / DT)):
        v.tick(t, DT)
        t += DT
    sp = Setpoint((3.0, 1.0, -5.0), (0.5, 0.0, 0.0), (0.0, 0.0, 0.0), 0.3)
    v.offboard_setpoint(t, sp)
    assert v.request_mode(Mode.OFFBOARD, t) == 0
    for i in range(500):
        if i % 10 == 0:
            v.offboard_setpoint(t, sp)
        v.tick(t, DT)
        t += DT
        # what tick flies without asking the navigator is what the navigator gives
        assert v._tko == "flight"
        assert takeoff_handling(v, t, mode_setpoint(v)) is sp
        assert auto_setpoint(v) is None  # so mode_setpoint may answer OFFBOARD before it
        ld = v.land_detector
        assert ld.aloft
        before = dict(vars(ld))
        ld.update(t, v.state, v.model_params, v.params, v.armed, sp.vel_ned_m_s[2])
        assert vars(ld) == before
