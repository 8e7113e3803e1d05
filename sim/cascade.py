"""PX4's multicopter control cascade as pure functions (sim.model.step calls `control_step`).

position P → velocity PID (PX4 PositionControl: velocity limits with the position part kept
first, tilt limit MPC_TILTMAX_AIR, thrust limits MPC_THR_MIN/MAX with MPC_THR_XY_MARG, vertical
and tracking anti-windup) → thrust vector → attitude (quaternion P, MC_*_P) → body rates →
four rotor thrusts (X mixer). The attitude form of a Setpoint enters at the attitude loop.

Cost: this runs 250 times a second per vehicle, so it is written on plain floats, axis by
axis, with the figures that do not change between steps taken once per QuadParams
(`Derived`, QuadParams.derived). Every expression is the one PX4's formula gives, evaluated
in the same order, so the flight is the same to the last bit. `x - x == 0.0` is "x is finite"
(inf - inf and NaN - NaN are NaN); `a if a < b else b` is min(b, a) as Python evaluates it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from sim.quat import (
    GRAVITY_M_S2,
    Quat,
    Vec3,
    _quat_from_rot,
    quat_from_yaw,
    yaw_from_quat,
)

if TYPE_CHECKING:
    from sim.model import QuadParams, QuadState, Setpoint

_G = GRAVITY_M_S2
_G2 = GRAVITY_M_S2**2
_NAN = math.nan


@dataclass(frozen=True)
class ControlOutput:
    rotor_thrust_cmd_n: tuple[float, float, float, float]
    vel_int_m_s2: Vec3
    yaw_sp_rad: float
    acc_sp_ned_m_s2: Vec3 = field(default=(0.0, 0.0, 0.0))
    thrust_sp_frac: float = 0.0
    vel_sp_ned_m_s: Vec3 = field(default=(0.0, 0.0, 0.0))


class Derived:
    """The figures of one QuadParams that the cascade and the rigid body use every step,
    computed once (QuadParams.derived). Only sums, products and divisions every step makes
    are taken here, so a QuadParams no vehicle can fly with (a zero moment arm, a zero
    velocity gain) fails where and when it failed before: in the step that needs it."""

    __slots__ = (
        "xy_p", "z_p", "xy_vp", "z_vp", "xy_vi", "z_vi", "xy_vd", "z_vd", "xy_vmax",
        "vz_up_neg", "vz_dn", "tilt_rad", "tilt_sin", "tilt_cos", "hover", "hover_g",
        "tmin", "tmin_neg", "tmax", "tmax_neg", "tmax2", "xy_marg", "roll2", "pitch2", "yaw2",
        "r0", "r1", "r2", "jkx", "jky", "jkz", "jzy", "jxz", "jyx", "thrust_max_n", "arm_roll",
        "arm_pitch", "yaw_per_n", "rotor_max_n", "rotor_max_ok", "linear", "exponent", "w_max",
        "w_idle", "mass", "drag_lin", "drag_quad", "jx", "jy", "jz", "damping", "tau", "by_dt",
        "yaw_memo",
    )  # fmt: skip

    def __init__(self, p: QuadParams) -> None:
        self.xy_p, self.z_p = p.mpc_xy_p, p.mpc_z_p
        self.xy_vp, self.z_vp = p.mpc_xy_vel_p_acc, p.mpc_z_vel_p_acc
        self.xy_vi, self.z_vi = p.mpc_xy_vel_i_acc, p.mpc_z_vel_i_acc
        self.xy_vd, self.z_vd = p.mpc_xy_vel_d_acc, p.mpc_z_vel_d_acc
        self.xy_vmax = p.mpc_xy_vel_max_m_s
        self.vz_up_neg, self.vz_dn = -p.mpc_z_vel_max_up_m_s, p.mpc_z_vel_max_dn_m_s
        self.tilt_rad = math.radians(p.mpc_tiltmax_air_deg)
        self.tilt_sin, self.tilt_cos = math.sin(self.tilt_rad), math.cos(self.tilt_rad)
        # A rotor with no thrust fails here; so did every step (the yaw torque per newton).
        self.yaw_per_n = p.rotor_torque_max_nm / p.rotor_thrust_max_n
        self.hover = p.hover_thrust
        self.hover_g = self.hover / GRAVITY_M_S2
        self.tmin, self.tmax = max(p.mpc_thr_min, 1e-3), p.mpc_thr_max
        self.tmin_neg, self.tmax_neg = -self.tmin, -self.tmax
        self.tmax2 = self.tmax * self.tmax
        self.xy_marg = p.mpc_thr_xy_marg
        self.roll2, self.pitch2, self.yaw2 = 2.0 * p.mc_roll_p, 2.0 * p.mc_pitch_p, 2.0 * p.mc_yaw_p
        self.r0, self.r1, self.r2 = p.mc_rate_max_rad_s
        jx, jy, jz = self.jx, self.jy, self.jz = p.inertia_kg_m2
        kr = p.mc_rate_gain_1_s
        self.jkx, self.jky, self.jkz = jx * kr[0], jy * kr[1], jz * kr[2]
        self.jzy, self.jxz, self.jyx = jz - jy, jx - jz, jy - jx
        self.thrust_max_n = p.thrust_max_n
        self.arm_roll, self.arm_pitch = p.moment_arm_m
        self.rotor_max_n = p.rotor_thrust_max_n
        self.rotor_max_ok = 0.0 < p.rotor_thrust_max_n < math.inf  # no clamp of u needed
        self.exponent = p.thrust_exponent
        self.linear = p.thrust_exponent == 1.0  # u ** 1.0 is u: no pow
        self.w_max = p.rotor_speed_max_rad_s
        self.w_idle = p.rotor_idle_fraction * p.rotor_speed_max_rad_s
        self.mass = p.mass_kg
        self.drag_lin, self.drag_quad = p.drag_linear_n_s_m, p.drag_quadratic_n_s2_m2
        self.damping, self.tau = p.angular_damping, p.motor_tau_s
        self.by_dt: tuple[float, ...] = (_NAN,)  # (dt, motor lag alpha, 3 damping divisors)
        # (yaw setpoint, it wrapped to [-pi, pi], its cosine, its sine): control_step's last
        self.yaw_memo: tuple[float, float, float, float] = (_NAN, _NAN, _NAN, _NAN)

    def for_dt(self, dt: float) -> tuple[float, ...]:
        """(dt, 1 - e^(-dt / SIH_T_TAU), 1 + dt · SIH_KDW / J for x, y, z) for this step."""
        d = self.by_dt
        if d[0] != dt:
            c = self.damping
            d = self.by_dt = (dt, 1.0 - math.exp(-dt / self.tau), 1.0 + dt * c / self.jx,
                              1.0 + dt * c / self.jy, 1.0 + dt * c / self.jz)  # fmt: skip
        return d


def _constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float):
    """PX4 ControlMath::constrainXY: v0 + v1 limited to `vmax`, v0 (the position loop's
    part) kept first, then as much of v1 (the feed-forward) as fits."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return (v0x * vmax / n0, v0y * vmax / n0) if n0 > 0.0 else (0.0, 0.0)
    # |v0 + s v1| = vmax, s in [0, 1]
    a = v1x**2 + v1y**2
    b = 2.0 * (v0x * v1x + v0y * v1y)
    c = n0 * n0 - vmax * vmax
    s = (-b + math.sqrt(max(0.0, b * b - 4.0 * a * c))) / (2.0 * a) if a > 0.0 else 0.0
    return v0x + s * v1x, v0y + s * v1y


def _pos_vel(p: QuadParams, k: Derived, s: QuadState, sp: Setpoint, dt: float):
    px, py, pz = s.pos_ned_m
    spx, spy, spz = sp.pos_ned_m
    ffx, ffy, ffz = sp.vel_ned_m_s
    # Position P → velocity setpoint (the feed-forward velocity on top); NaN: not given.
    vpx = vpy = vpz = 0.0
    wx = wy = wz = _NAN
    if spx - spx == 0.0:
        vpx = k.xy_p * (spx - px)
        wx = vpx + (ffx if ffx - ffx == 0.0 else 0.0)
    elif ffx - ffx == 0.0:
        wx = ffx
    if spy - spy == 0.0:
        vpy = k.xy_p * (spy - py)
        wy = vpy + (ffy if ffy - ffy == 0.0 else 0.0)
    elif ffy - ffy == 0.0:
        wy = ffy
    if spz - spz == 0.0:
        vpz = k.z_p * (spz - pz)
        wz = vpz + (ffz if ffz - ffz == 0.0 else 0.0)
    elif ffz - ffz == 0.0:
        wz = ffz
    sax, say, saz = sp.acc_ned_m_s2
    hax, hay, haz = sax - sax == 0.0, say - say == 0.0, saz - saz == 0.0
    # Nothing at all on an axis: hold velocity zero.
    fx, fy, fz = wx - wx == 0.0, wy - wy == 0.0, wz - wz == 0.0
    if not fx and not hax:
        wx, fx = 0.0, True
    if not fy and not hay:
        wy, fy = 0.0, True
    if not fz and not haz:
        wz, fz = 0.0, True
    if fx and fy:
        sx, sy = vpx + (wx - vpx), vpy + (wy - vpy)
        if math.hypot(sx, sy) <= k.xy_vmax:
            wx, wy = sx, sy
        else:
            wx, wy = _constrain_xy(vpx, vpy, wx - vpx, wy - vpy, k.xy_vmax)
            fx, fy = wx - wx == 0.0, wy - wy == 0.0
    if fz:
        wz = wz if wz < k.vz_dn else k.vz_dn
        wz = wz if wz > k.vz_up_neg else k.vz_up_neg

    # Velocity PID (the derivative on the measured acceleration).
    vx, vy, vz = s.vel_ned_m_s
    ix, iy, iz = s.vel_int_m_s2
    mx, my, mz = s.acc_ned_m_s2
    ex = ey = ez = 0.0
    ax = sax if hax else 0.0
    ay = say if hay else 0.0
    az = saz if haz else 0.0
    if fx:
        ex = wx - vx
        ax = ax + k.xy_vp * ex + ix - k.xy_vd * mx
    if fy:
        ey = wy - vy
        ay = ay + k.xy_vp * ey + iy - k.xy_vd * my
    if fz:
        ez = wz - vz
        az = az + k.z_vp * ez + iz - k.z_vd * mz

    # Acceleration → thrust: body z from the horizontal acceleration and g, tilt-limited.
    h = k.hover
    bx, by = -ax, -ay
    a2 = bx**2 + by**2  # ax**2 + ay**2 to the bit (x**2 of a float is |x|**2), used again
    n = math.sqrt(a2 + _G2)
    ux, uy, uz = bx / n, by / n, _G / n
    dot = uz if uz < 1.0 else 1.0
    dot = dot if dot > -1.0 else -1.0
    if not math.acos(dot) <= k.tilt_rad:  # PX4 ControlMath::limitTilt against world z
        rn = math.hypot(ux, uy)
        if rn < 1e-9:
            ux, uy, uz = 0.0, 0.0, 1.0
        else:
            ux, uy, uz = k.tilt_sin * ux / rn, k.tilt_sin * uy / rn, k.tilt_cos
    collective = (az * k.hover_g - h) / uz
    tx, ty, tz = ux * collective, uy * collective, uz * collective

    # Vertical anti-windup, then vertical saturation with a margin kept for horizontal.
    if (tz >= k.tmin_neg and ez >= 0.0) or (tz <= k.tmax_neg and ez <= 0.0):
        ez = 0.0
    tz = tz if tz < k.tmin_neg else k.tmin_neg
    tz = tz if tz > k.tmax_neg else k.tmax_neg
    txy = math.hypot(tx, ty)
    allocated = k.xy_marg if k.xy_marg < txy else txy
    room = k.tmax2 - allocated * allocated
    floor = -math.sqrt(room if room > 0.0 else 0.0)
    tz = floor if floor > tz else tz
    room = k.tmax2 - tz * tz
    txy_max = math.sqrt(room if room > 0.0 else 0.0)
    if txy > txy_max:
        tx, ty = tx * txy_max / txy, ty * txy_max / txy
    # Horizontal tracking anti-windup against what the saturated thrust produces.
    prx, pry = tx * _G / h, ty * _G / h
    if a2 > prx**2 + pry**2:
        arw = 2.0 / p.mpc_xy_vel_p_acc
        ex -= arw * (ax - prx)
        ey -= arw * (ay - pry)
    nx = ix + (ex * k.xy_vi * dt if fx else 0.0)
    ny = iy + (ey * k.xy_vi * dt if fy else 0.0)
    nz = iz + (ez * k.z_vi * dt if fz else 0.0)
    nz = nz if nz < _G else _G
    nz = nz if nz > -_G else -_G
    if s.on_ground:  # resting on the ground: friction holds it, nothing to integrate
        nx = ny = 0.0
    return (tx, ty, tz, (nx, ny, nz), (ax, ay, az),
            (wx if fx else _NAN, wy if fy else _NAN, wz if fz else _NAN))  # fmt: skip


def _attitude_from_thrust(tx: float, ty: float, tz: float, fn: float, yaw_sp: float,
                          cx: float, cy: float) -> Quat:  # fmt: skip
    """Body z against the thrust vector (of length `fn`), heading `yaw_sp` (PX4
    bodyzToAttitude; `cx`, `cy` its cosine and sine)."""
    if fn < 1e-9:
        return quat_from_yaw(yaw_sp)
    zx, zy, zz = -tx / fn, -ty / fn, -tz / fn
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
    yn = math.sqrt(yx * yx + yy * yy + yz * yz)
    if yn < 1e-9:  # body z along the heading, horizontal: no attitude has that yaw
        return quat_from_yaw(yaw_sp)
    yx, yy, yz = yx / yn, yy / yn, yz / yn
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    tr = xx + yy + zz
    if tr > 0.0:  # _quat_from_rot's first case (any flyable attitude), without the call
        q = math.sqrt(tr + 1.0) * 2.0
        return (0.25 * q, (yz - zy) / q, (zx - xz) / q, (xy - yx) / q)
    return _quat_from_rot(xx, yx, zx, xy, yy, zy, xz, yz, zz)


def control(p: QuadParams, s: QuadState, sp: Setpoint, dt: float) -> ControlOutput:
    """PX4-like cascade from a setpoint to four rotor thrust commands (N)."""
    cmd, vint, yaw_sp, acc, collective, vsp = control_step(p, p.derived, s, sp, dt)
    return ControlOutput(cmd, vint, yaw_sp, acc, collective, vsp)


def control_step(p: QuadParams, k: Derived, s: QuadState, sp: Setpoint, dt: float):
    """`control` as a plain tuple (rotor thrust commands, integrator, yaw setpoint,
    acceleration setpoint, collective thrust, velocity setpoint), for sim.model.step."""
    yaw_rate_ff = 0.0
    qd: Quat | None
    tf = sp.thrust_frac
    if tf - tf == 0.0:  # a finite thrust: the attitude form
        collective = max(0.0, min(1.0, sp.thrust_frac))
        a0, a1, a2, a3 = sp.att_q
        if a0 - a0 == 0.0 and a1 - a1 == 0.0 and a2 - a2 == 0.0 and a3 - a3 == 0.0:
            qn = math.sqrt(sum((a0 * a0, a1 * a1, a2 * a2, a3 * a3))) or 1.0
            qd = (a0 / qn, a1 / qn, a2 / qn, a3 / qn)
            yaw_sp = yaw_from_quat(qd)
        else:
            qd, yaw_sp = None, s.yaw_rad
        b0, b1, b2 = sp.body_rate_rad_s
        f0, f1, f2 = b0 - b0 == 0.0, b1 - b1 == 0.0, b2 - b2 == 0.0
        rf0 = max(-k.r0, min(k.r0, b0)) if f0 else 0.0
        rf1 = max(-k.r1, min(k.r1, b1)) if f1 else 0.0
        rf2 = max(-k.r2, min(k.r2, b2)) if f2 else 0.0
        if qd is None and not (f0 or f1 or f2):
            qd = quat_from_yaw(s.yaw_rad)  # thrust only: hold level
        vint, acc, vsp = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (_NAN, _NAN, _NAN)
    else:
        rf0 = rf1 = rf2 = 0.0
        tx, ty, tz, vint, acc, vsp = _pos_vel(p, k, s, sp, dt)
        collective = math.sqrt(tx**2 + ty**2 + tz**2)
        ysp, yr = sp.yaw_rad, sp.yaw_rate_rad_s
        if ysp - ysp == 0.0:
            yaw_sp = ysp
        elif yr - yr == 0.0:
            yaw_rate_ff = max(-k.r2, min(k.r2, yr))
            yaw_sp = s.yaw_sp_rad + yaw_rate_ff * dt
        else:
            yaw_sp = s.yaw_sp_rad
        # wrapped to [-pi, pi], with its cosine and sine: the last yaw's, when it is the same
        # (a float equal to another and not zero has its bits; a zero only when it is that one)
        memo = k.yaw_memo
        if yaw_sp is memo[0] or (yaw_sp == memo[0] and yaw_sp != 0.0):
            _, yaw_sp, cy, sy = memo
        else:
            key = yaw_sp
            yaw_sp = math.atan2(math.sin(yaw_sp), math.cos(yaw_sp))
            cy, sy = math.cos(yaw_sp), math.sin(yaw_sp)
            k.yaw_memo = (key, yaw_sp, cy, sy)
        qd = _attitude_from_thrust(tx, ty, tz, collective, yaw_sp, cy, sy)

    if qd is not None:  # attitude error e = conj(q) ⊗ q_des → body-rate setpoint
        w, x, y, z = s.q
        dw, dx, dy, dz = qd
        ew = w * dw + x * dx + y * dy + z * dz
        ex = w * dx - x * dw - y * dz + z * dy
        ey = w * dy + x * dz - y * dw - z * dx
        ez = w * dz - x * dy + y * dx - z * dw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        r0, r1, r2 = k.r0, k.r1, k.r2
        w0 = k.roll2 * ex + rf0
        w0 = w0 if w0 < r0 else r0
        w0 = w0 if w0 > -r0 else -r0
        w1 = k.pitch2 * ey + rf1
        w1 = w1 if w1 < r1 else r1
        w1 = w1 if w1 > -r1 else -r1
        w2 = k.yaw2 * ez + yaw_rate_ff + rf2
        w2 = w2 if w2 < r2 else r2
        w2 = w2 if w2 > -r2 else -r2
    else:
        w0, w1, w2 = rf0, rf1, rf2

    # Rate loop: angular acceleration command → torque, with gyroscopic compensation.
    ox, oy, oz = s.omega_frd_rad_s
    mx = k.jkx * (w0 - ox) + k.jzy * oy * oz
    my = k.jky * (w1 - oy) + k.jxz * ox * oz
    mz = k.jkz * (w2 - oz) + k.jyx * ox * oy
    cmd = _mix_k(k, collective * k.thrust_max_n, mx, my, mz)
    return cmd, vint, yaw_sp, acc, collective, vsp


def _mix(p: QuadParams, thrust: float, tx: float, ty: float, tz: float):
    """X quad, PX4 rotor order: 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right
    CW. Yaw authority is given up first when a rotor would saturate."""
    return _mix_k(p.derived, thrust, tx, ty, tz)


def _yaw_share(kk: float, b1: float, b2: float, y: float, tmax: float) -> float:
    """`kk`, lowered as far as two rotors with shares b1, b2 that each get `y` of yaw need to
    stay within [0, tmax]."""
    if y > 0.0:
        if b1 + y > tmax:
            kk = min(kk, max(0.0, (tmax - b1) / y))
        if b2 + y > tmax:
            kk = min(kk, max(0.0, (tmax - b2) / y))
    elif y < 0.0:
        if b1 + y < 0.0:
            kk = min(kk, max(0.0, -b1 / y))
        if b2 + y < 0.0:
            kk = min(kk, max(0.0, -b2 / y))
    return kk


def _mix_k(k: Derived, thrust: float, tx: float, ty: float, tz: float):
    a, b, c = -tx / k.arm_roll, ty / k.arm_pitch, tz / k.yaw_per_n
    tmax = k.rotor_max_n
    b1, b2 = (thrust + a + b) / 4.0, (thrust - a - b) / 4.0
    b3, b4 = (thrust - a + b) / 4.0, (thrust + a - b) / 4.0
    y, ny = c / 4.0, -c / 4.0  # rotors 1, 2 turn one way, 3, 4 the other
    t1, t2, t3, t4 = b1 + y, b2 + y, b3 + ny, b4 + ny
    if 0.0 < t1 < tmax and 0.0 < t2 < tmax and 0.0 < t3 < tmax and 0.0 < t4 < tmax:
        return t1, t2, t3, t4  # all of the yaw fits, nothing to clamp (b + 1.0 * y is b + y)
    # the largest share of the yaw torque that keeps every rotor within [0, tmax]
    kk = _yaw_share(_yaw_share(1.0, b1, b2, y, tmax), b3, b4, ny, tmax)
    t1, t2, t3, t4 = b1 + kk * y, b2 + kk * y, b3 + kk * ny, b4 + kk * ny
    t1 = t1 if t1 < tmax else tmax
    t2 = t2 if t2 < tmax else tmax
    t3 = t3 if t3 < tmax else tmax
    t4 = t4 if t4 < tmax else tmax
    return (t1 if t1 > 0.0 else 0.0, t2 if t2 > 0.0 else 0.0, t3 if t3 > 0.0 else 0.0,
            t4 if t4 > 0.0 else 0.0)  # fmt: skip


def _rotor_wrench(p: QuadParams, rotor_thrust: tuple[float, ...]) -> tuple[float, ...]:
    t1, t2, t3, t4 = rotor_thrust
    dr, dp = p.moment_arm_m
    return (
        t1 + t2 + t3 + t4,
        -dr * (t1 - t2 - t3 + t4),
        dp * (t1 - t2 + t3 - t4),
        p.rotor_torque_max_nm / p.rotor_thrust_max_n * (t1 + t2 - t3 - t4),
    )


def rotor_speed_for_thrust(p: QuadParams, thrust_n: float) -> float:
    """The rotor speed (rad/s) at which one rotor makes `thrust_n`."""
    u = max(0.0, min(1.0, thrust_n / p.rotor_thrust_max_n)) ** (1.0 / p.thrust_exponent)
    return u * p.rotor_speed_max_rad_s
