"""PX4's multicopter control cascade as pure functions (sim.model.step calls `control`).

position P → velocity PID (PX4 PositionControl: velocity limits with the position part kept
first, tilt limit MPC_TILTMAX_AIR, thrust limits MPC_THR_MIN/MAX with MPC_THR_XY_MARG, vertical
and tracking anti-windup) → thrust vector → attitude (quaternion P, MC_*_P) → body rates →
four rotor thrusts (X mixer). The attitude form of a Setpoint enters at the attitude loop.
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
from sim.quat import finite as _fin

if TYPE_CHECKING:
    from sim.model import QuadParams, QuadState, Setpoint


@dataclass(frozen=True)
class ControlOutput:
    rotor_thrust_cmd_n: tuple[float, float, float, float]
    vel_int_m_s2: Vec3
    yaw_sp_rad: float
    acc_sp_ned_m_s2: Vec3 = field(default=(0.0, 0.0, 0.0))
    thrust_sp_frac: float = 0.0
    vel_sp_ned_m_s: Vec3 = field(default=(0.0, 0.0, 0.0))


def _constrain_xy(v0: tuple[float, float], v1: tuple[float, float], vmax: float):
    """PX4 ControlMath::constrainXY: v0 + v1 limited to `vmax`, v0 (the position loop's
    part) kept first, then as much of v1 (the feed-forward) as fits."""
    sx, sy = v0[0] + v1[0], v0[1] + v1[1]
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(*v0)
    if n0 >= vmax:
        return (v0[0] * vmax / n0, v0[1] * vmax / n0) if n0 > 0.0 else (0.0, 0.0)
    # |v0 + s v1| = vmax, s in [0, 1]
    a = v1[0] ** 2 + v1[1] ** 2
    b = 2.0 * (v0[0] * v1[0] + v0[1] * v1[1])
    c = n0 * n0 - vmax * vmax
    s = (-b + math.sqrt(max(0.0, b * b - 4.0 * a * c))) / (2.0 * a) if a > 0.0 else 0.0
    return v0[0] + s * v1[0], v0[1] + s * v1[1]


def _limit_tilt(bz: Vec3, tilt_max_rad: float) -> Vec3:
    """PX4 ControlMath::limitTilt against the world z axis."""
    dot = max(-1.0, min(1.0, bz[2]))
    if math.acos(dot) <= tilt_max_rad:
        return bz
    rx, ry = bz[0], bz[1]
    rn = math.hypot(rx, ry)
    if rn < 1e-9:
        return (0.0, 0.0, 1.0)
    s, c = math.sin(tilt_max_rad), math.cos(tilt_max_rad)
    return (s * rx / rn, s * ry / rn, c)


def _position_velocity_control(p: QuadParams, s: QuadState, sp: Setpoint, dt: float):
    """PX4 PositionControl (position P → velocity PID → thrust vector with PX4's tilt,
    thrust and anti-windup limits). Returns (thrust vector, NED, 0..1 units; integrator;
    acceleration setpoint; velocity setpoint)."""
    pos, vel = s.pos_ned_m, s.vel_ned_m_s
    kp = (p.mpc_xy_p, p.mpc_xy_p, p.mpc_z_p)
    vsp, vpos = [math.nan] * 3, [0.0] * 3
    for i in range(3):
        ps, vf = sp.pos_ned_m[i], sp.vel_ned_m_s[i]
        if _fin(ps):
            vpos[i] = kp[i] * (ps - pos[i])
            vsp[i] = vpos[i] + (vf if _fin(vf) else 0.0)
        elif _fin(vf):
            vsp[i] = vf
    has_acc = [_fin(a) for a in sp.acc_ned_m_s2]
    for i in range(3):  # nothing at all on an axis: hold velocity zero
        if not _fin(vsp[i]) and not has_acc[i]:
            vsp[i] = 0.0
    if _fin(vsp[0]) and _fin(vsp[1]):
        vsp[0], vsp[1] = _constrain_xy(
            (vpos[0], vpos[1]), (vsp[0] - vpos[0], vsp[1] - vpos[1]), p.mpc_xy_vel_max_m_s
        )
    if _fin(vsp[2]):
        vsp[2] = max(-p.mpc_z_vel_max_up_m_s, min(p.mpc_z_vel_max_dn_m_s, vsp[2]))

    kv = (p.mpc_xy_vel_p_acc, p.mpc_xy_vel_p_acc, p.mpc_z_vel_p_acc)
    ki = (p.mpc_xy_vel_i_acc, p.mpc_xy_vel_i_acc, p.mpc_z_vel_i_acc)
    kd = (p.mpc_xy_vel_d_acc, p.mpc_xy_vel_d_acc, p.mpc_z_vel_d_acc)
    vint = s.vel_int_m_s2
    err = [0.0, 0.0, 0.0]
    acc = [0.0, 0.0, 0.0]
    for i in range(3):
        aff = sp.acc_ned_m_s2[i] if has_acc[i] else 0.0
        if _fin(vsp[i]):
            err[i] = vsp[i] - vel[i]
            acc[i] = aff + kv[i] * err[i] + vint[i] - kd[i] * s.acc_ned_m_s2[i]
        else:
            acc[i] = aff

    # Acceleration → thrust: body z from the horizontal acceleration and g, tilt-limited.
    h = p.hover_thrust
    bz = (-acc[0], -acc[1], GRAVITY_M_S2)
    n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
    bz = _limit_tilt((bz[0] / n, bz[1] / n, bz[2] / n), math.radians(p.mpc_tiltmax_air_deg))
    collective = (acc[2] * (h / GRAVITY_M_S2) - h) / bz[2]
    thr = [bz[0] * collective, bz[1] * collective, bz[2] * collective]

    # Vertical anti-windup, then vertical saturation with a margin kept for horizontal.
    tmin, tmax = max(p.mpc_thr_min, 1e-3), p.mpc_thr_max
    if (thr[2] >= -tmin and err[2] >= 0.0) or (thr[2] <= -tmax and err[2] <= 0.0):
        err[2] = 0.0
    thr[2] = max(-tmax, min(-tmin, thr[2]))
    txy = math.hypot(thr[0], thr[1])
    allocated = min(txy, p.mpc_thr_xy_marg)
    thr[2] = max(thr[2], -math.sqrt(max(0.0, tmax * tmax - allocated * allocated)))
    txy_max = math.sqrt(max(0.0, tmax * tmax - thr[2] * thr[2]))
    if txy > txy_max:
        thr[0], thr[1] = thr[0] * txy_max / txy, thr[1] * txy_max / txy
    # Horizontal tracking anti-windup against what the saturated thrust produces.
    prod = (thr[0] * GRAVITY_M_S2 / h, thr[1] * GRAVITY_M_S2 / h)
    if acc[0] ** 2 + acc[1] ** 2 > prod[0] ** 2 + prod[1] ** 2:
        arw = 2.0 / p.mpc_xy_vel_p_acc
        err[0] -= arw * (acc[0] - prod[0])
        err[1] -= arw * (acc[1] - prod[1])
    new_int = [vint[i] + (err[i] * ki[i] * dt if _fin(vsp[i]) else 0.0) for i in range(3)]
    new_int[2] = max(-GRAVITY_M_S2, min(GRAVITY_M_S2, new_int[2]))
    if s.on_ground:  # resting on the ground: friction holds it, nothing to integrate
        new_int[0] = new_int[1] = 0.0
    return (tuple(thr), tuple(new_int), tuple(acc),
            tuple(v if _fin(v) else math.nan for v in vsp))  # fmt: skip


def _attitude_from_thrust(thr: Vec3, yaw_sp: float) -> Quat:
    """Body z against the thrust vector, heading `yaw_sp` (PX4 bodyzToAttitude)."""
    fn = math.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
    if fn < 1e-9:
        return quat_from_yaw(yaw_sp)
    zx, zy, zz = -thr[0] / fn, -thr[1] / fn, -thr[2] / fn
    cx, cy = math.cos(yaw_sp), math.sin(yaw_sp)
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
    yn = math.sqrt(yx * yx + yy * yy + yz * yz)
    if yn < 1e-9:  # body z along the heading, horizontal: no attitude has that yaw
        return quat_from_yaw(yaw_sp)
    yx, yy, yz = yx / yn, yy / yn, yz / yn
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    return _quat_from_rot(xx, yx, zx, xy, yy, zy, xz, yz, zz)


def control(p: QuadParams, s: QuadState, sp: Setpoint, dt: float) -> ControlOutput:
    """PX4-like cascade from a setpoint to four rotor thrust commands (N)."""
    rmax = p.mc_rate_max_rad_s
    yaw_sp, yaw_rate_ff = s.yaw_sp_rad, 0.0
    rate_ff = (0.0, 0.0, 0.0)
    vint, acc, vsp = s.vel_int_m_s2, (0.0, 0.0, 0.0), (math.nan, math.nan, math.nan)
    qd: Quat | None = None
    if sp.is_attitude:
        collective = max(0.0, min(1.0, sp.thrust_frac))
        if all(_fin(c) for c in sp.att_q):
            qn = math.sqrt(sum(c * c for c in sp.att_q)) or 1.0
            qd = (sp.att_q[0] / qn, sp.att_q[1] / qn, sp.att_q[2] / qn, sp.att_q[3] / qn)
            yaw_sp = yaw_from_quat(qd)
        else:
            yaw_sp = s.yaw_rad
        rf = [max(-m, min(m, r)) if _fin(r) else 0.0
              for r, m in zip(sp.body_rate_rad_s, rmax, strict=True)]  # fmt: skip
        rate_ff = (rf[0], rf[1], rf[2])
        if qd is None and not any(_fin(r) for r in sp.body_rate_rad_s):
            qd = quat_from_yaw(s.yaw_rad)  # thrust only: hold level
        vint = (0.0, 0.0, 0.0)
    else:
        thr, vint, acc, vsp = _position_velocity_control(p, s, sp, dt)
        collective = math.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
        if _fin(sp.yaw_rad):
            yaw_sp = sp.yaw_rad
        elif _fin(sp.yaw_rate_rad_s):
            yaw_rate_ff = max(-rmax[2], min(rmax[2], sp.yaw_rate_rad_s))
            yaw_sp = yaw_sp + yaw_rate_ff * dt
        yaw_sp = math.atan2(math.sin(yaw_sp), math.cos(yaw_sp))
        qd = _attitude_from_thrust(thr, yaw_sp)

    if qd is not None:  # attitude error e = conj(q) ⊗ q_des → body-rate setpoint
        w, x, y, z = s.q
        dw, dx, dy, dz = qd
        ew = w * dw + x * dx + y * dy + z * dz
        ex = w * dx - x * dw - y * dz + z * dy
        ey = w * dy + x * dz - y * dw - z * dx
        ez = w * dz - x * dy + y * dx - z * dw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        wsp = (
            max(-rmax[0], min(rmax[0], 2.0 * p.mc_roll_p * ex + rate_ff[0])),
            max(-rmax[1], min(rmax[1], 2.0 * p.mc_pitch_p * ey + rate_ff[1])),
            max(-rmax[2], min(rmax[2], 2.0 * p.mc_yaw_p * ez + yaw_rate_ff + rate_ff[2])),
        )
    else:
        wsp = rate_ff

    # Rate loop: angular acceleration command → torque, with gyroscopic compensation.
    jx, jy, jz = p.inertia_kg_m2
    ox, oy, oz = s.omega_frd_rad_s
    kr = p.mc_rate_gain_1_s
    tx = jx * kr[0] * (wsp[0] - ox) + (jz - jy) * oy * oz
    ty = jy * kr[1] * (wsp[1] - oy) + (jx - jz) * ox * oz
    tz = jz * kr[2] * (wsp[2] - oz) + (jy - jx) * ox * oy
    thrust_n = collective * p.thrust_max_n
    return ControlOutput(_mix(p, thrust_n, tx, ty, tz), vint, yaw_sp, acc, collective, vsp)


def _mix(p: QuadParams, thrust: float, tx: float, ty: float, tz: float):
    """X quad, PX4 rotor order: 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right
    CW. Yaw authority is given up first when a rotor would saturate."""
    dr, dp = p.moment_arm_m
    a, b, c = -tx / dr, ty / dp, tz / (p.rotor_torque_max_nm / p.rotor_thrust_max_n)
    tmax = p.rotor_thrust_max_n
    base = ((thrust + a + b) / 4.0, (thrust - a - b) / 4.0, (thrust - a + b) / 4.0,
            (thrust + a - b) / 4.0)  # fmt: skip
    yaw = (c / 4.0, c / 4.0, -c / 4.0, -c / 4.0)
    k = 1.0  # largest share of the yaw torque that keeps every rotor within [0, tmax]
    for bi, yi in zip(base, yaw, strict=True):
        if yi > 0.0 and bi + yi > tmax:
            k = min(k, max(0.0, (tmax - bi) / yi))
        elif yi < 0.0 and bi + yi < 0.0:
            k = min(k, max(0.0, -bi / yi))
    return tuple(max(0.0, min(tmax, bi + k * yi)) for bi, yi in zip(base, yaw, strict=True))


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
