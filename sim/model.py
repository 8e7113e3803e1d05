"""Quadrotor rigid body and a PX4-like control cascade, as pure functions of state and params.

Frames: local NED (north, east, down) in metres about the vehicle's spawn point, body FRD
(forward, right, down). Attitude is the unit quaternion (w, x, y, z) rotating body → NED.
The ground is the plane down = 0 (the spawn point is on the ground).

Cascade (PX4 multicopter shape, PX4 default gains and limits):
position (P) → velocity (PI, feed-forward velocity, limits MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_*)
→ acceleration (+ feed-forward) → thrust vector with tilt limit MPC_TILTMAX_AIR → attitude
(quaternion P) → body rates (P on angular acceleration) → four rotor thrusts (X mixer) →
rotor speeds through a first-order motor lag.

    params = QuadParams()
    state = initial_state(yaw_rad=0.0)
    state = step(params, state, Setpoint(pos_ned_m=(0.0, 0.0, -5.0)), 0.004)

`QuadModel(params).step(state, setpoint, dt)` is the same function bound to its params.
No clocks, sockets or randomness here: wind, pushes and rotor failures come in as `Env`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

GRAVITY_M_S2 = 9.80665
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_NAN3: Vec3 = (math.nan, math.nan, math.nan)
_INT_MAX = 2.0  # velocity-integrator bound per axis, m/s² (anti-windup)


@dataclass(frozen=True)
class QuadParams:
    """Airframe (3DR Iris-like figures) and controller gains (PX4 defaults where PX4 has one)."""

    mass_kg: float = 1.5
    inertia_kg_m2: Vec3 = (0.029125, 0.029125, 0.055225)
    arm_m: float = 0.25
    thrust_coeff_n_s2: float = 5.84e-6  # rotor thrust = c · ω², ω in rad/s
    torque_coeff_m: float = 0.06  # rotor drag torque = c · thrust
    rotor_speed_max_rad_s: float = 1100.0
    rotor_idle_fraction: float = 0.1  # armed idle speed as a fraction of the maximum
    motor_tau_s: float = 0.02
    drag_linear_n_s_m: float = 0.1
    drag_quadratic_n_s2_m2: float = 0.01
    angular_damping: float = 0.002
    # PX4 multicopter position/velocity control
    mpc_xy_p: float = 0.95
    mpc_z_p: float = 1.0
    mpc_xy_vel_p_acc: float = 1.8
    mpc_xy_vel_i_acc: float = 0.4
    mpc_z_vel_p_acc: float = 4.0
    mpc_z_vel_i_acc: float = 2.0
    mpc_xy_vel_max_m_s: float = 12.0
    mpc_z_vel_max_up_m_s: float = 3.0
    mpc_z_vel_max_dn_m_s: float = 1.5
    mpc_tiltmax_air_deg: float = 45.0
    mpc_acc_max_m_s2: float = 10.0  # bound on |feed-forward + feedback| acceleration per axis
    # PX4 attitude and rate control
    mc_roll_p: float = 6.5
    mc_pitch_p: float = 6.5
    mc_yaw_p: float = 2.8
    mc_rate_gain_1_s: Vec3 = (25.0, 25.0, 12.0)
    mc_rate_max_rad_s: Vec3 = (math.radians(220.0), math.radians(220.0), math.radians(200.0))

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.thrust_coeff_n_s2 * self.rotor_speed_max_rad_s**2


@dataclass(frozen=True)
class Setpoint:
    """A local-NED setpoint; NaN (or None) components are "not given", like PX4's type_mask.

    Position and velocity on the same axis: velocity is feed-forward. Acceleration is always
    feed-forward on top of the velocity loop, or the whole command on axes with neither.
    No yaw and no yaw rate: hold the last yaw setpoint.
    """

    pos_ned_m: Vec3 = _NAN3
    vel_ned_m_s: Vec3 = _NAN3
    acc_ned_m_s2: Vec3 = _NAN3
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan


@dataclass(frozen=True)
class Env:
    """What acts on the vehicle from outside the controller during one step."""

    wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    force_ned_n: Vec3 = (0.0, 0.0, 0.0)
    rotor_health: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)  # 0 = failed
    motors_on: bool = True  # False: disarmed or killed, rotors spin down


CALM = Env()


@dataclass(frozen=True)
class QuadState:
    t_s: float = 0.0
    pos_ned_m: Vec3 = (0.0, 0.0, 0.0)
    vel_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    acc_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)
    q: Quat = (1.0, 0.0, 0.0, 0.0)
    omega_frd_rad_s: Vec3 = (0.0, 0.0, 0.0)
    rotor_rad_s: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    vel_int_m_s2: Vec3 = (0.0, 0.0, 0.0)  # velocity-loop integrator (acceleration units)
    yaw_sp_rad: float = 0.0
    on_ground: bool = True

    @property
    def yaw_rad(self) -> float:
        return yaw_from_quat(self.q)

    def euler_rad(self) -> Vec3:
        return euler_from_quat(self.q)


def initial_state(yaw_rad: float = 0.0, pos_ned_m: Vec3 = (0.0, 0.0, 0.0)) -> QuadState:
    """At rest on the ground (or at `pos_ned_m`), level, heading `yaw_rad`."""
    return QuadState(
        pos_ned_m=pos_ned_m,
        q=quat_from_yaw(yaw_rad),
        yaw_sp_rad=yaw_rad,
        on_ground=pos_ned_m[2] >= 0.0,
    )


# --- quaternion helpers -------------------------------------------------------------------


def quat_from_yaw(yaw_rad: float) -> Quat:
    return (math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0))


def yaw_from_quat(q: Quat) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def euler_from_quat(q: Quat) -> Vec3:
    """(roll, pitch, yaw) in radians, ZYX convention as MAVLink ATTITUDE uses."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    return roll, pitch, yaw_from_quat(q)


def _quat_from_rot(r00, r01, r02, r10, r11, r12, r20, r21, r22) -> Quat:
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        return (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    if r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        return ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    if r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        return ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
    return ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)


def rotate_body_to_ned(q: Quat, v: Vec3) -> Vec3:
    w, x, y, z = q
    vx, vy, vz = v
    xx, yy, zz = x * x, y * y, z * z
    return (
        (1.0 - 2.0 * (yy + zz)) * vx + 2.0 * (x * y - w * z) * vy + 2.0 * (x * z + w * y) * vz,
        2.0 * (x * y + w * z) * vx + (1.0 - 2.0 * (xx + zz)) * vy + 2.0 * (y * z - w * x) * vz,
        2.0 * (x * z - w * y) * vx + 2.0 * (y * z + w * x) * vy + (1.0 - 2.0 * (xx + yy)) * vz,
    )


def _fin(v: float) -> bool:
    return v == v and v not in (math.inf, -math.inf)


# --- the cascade --------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlOutput:
    rotor_thrust_cmd_n: tuple[float, float, float, float]
    vel_int_m_s2: Vec3
    yaw_sp_rad: float
    acc_sp_ned_m_s2: Vec3 = field(default=(0.0, 0.0, 0.0))


def control(p: QuadParams, s: QuadState, sp: Setpoint, dt: float) -> ControlOutput:
    """PX4-like cascade from a setpoint to four rotor thrust commands (N)."""
    pos, vel = s.pos_ned_m, s.vel_ned_m_s
    kp = (p.mpc_xy_p, p.mpc_xy_p, p.mpc_z_p)
    kv = (p.mpc_xy_vel_p_acc, p.mpc_xy_vel_p_acc, p.mpc_z_vel_p_acc)
    ki = (p.mpc_xy_vel_i_acc, p.mpc_xy_vel_i_acc, p.mpc_z_vel_i_acc)

    vsp = [math.nan, math.nan, math.nan]
    for i in range(3):
        ps, vf = sp.pos_ned_m[i], sp.vel_ned_m_s[i]
        if _fin(ps):
            vsp[i] = kp[i] * (ps - pos[i]) + (vf if _fin(vf) else 0.0)
        elif _fin(vf):
            vsp[i] = vf
    has_acc = [_fin(a) for a in sp.acc_ned_m_s2]
    for i in range(3):  # nothing at all on an axis: hold velocity zero
        if not _fin(vsp[i]) and not has_acc[i]:
            vsp[i] = 0.0
    # PX4 velocity limits apply to the whole velocity setpoint (feedback + feed-forward).
    if _fin(vsp[0]) and _fin(vsp[1]):
        h = math.hypot(vsp[0], vsp[1])
        if h > p.mpc_xy_vel_max_m_s:
            vsp[0] *= p.mpc_xy_vel_max_m_s / h
            vsp[1] *= p.mpc_xy_vel_max_m_s / h
    if _fin(vsp[2]):
        vsp[2] = max(-p.mpc_z_vel_max_up_m_s, min(p.mpc_z_vel_max_dn_m_s, vsp[2]))

    acc = [0.0, 0.0, 0.0]
    vint = list(s.vel_int_m_s2)
    amax = p.mpc_acc_max_m_s2
    for i in range(3):
        aff = sp.acc_ned_m_s2[i] if has_acc[i] else 0.0
        if _fin(vsp[i]):
            err = vsp[i] - vel[i]
            vint[i] = max(-_INT_MAX, min(_INT_MAX, vint[i] + ki[i] * err * dt))
            acc[i] = kv[i] * err + vint[i] + aff
        else:
            acc[i] = aff
        acc[i] = max(-amax, min(amax, acc[i]))
    if s.on_ground:
        vint[0] = vint[1] = 0.0

    # Thrust vector (N, NED): gravity compensated, at least a little upward, tilt-limited.
    m = p.mass_kg
    health_sum = 4.0
    t_max = p.rotor_thrust_max_n * health_sum
    fx, fy, fz = m * acc[0], m * acc[1], m * (acc[2] - GRAVITY_M_S2)
    fz = max(-0.95 * t_max, min(-0.1 * m * GRAVITY_M_S2, fz))
    fxy = math.hypot(fx, fy)
    fxy_max = -fz * math.tan(math.radians(p.mpc_tiltmax_air_deg))
    fxy_max = min(fxy_max, math.sqrt(max(0.0, t_max * t_max - fz * fz)))
    if fxy > fxy_max:
        fx, fy = fx * fxy_max / fxy, fy * fxy_max / fxy
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)

    # Yaw setpoint: absolute, integrated rate, or held.
    yaw_sp = s.yaw_sp_rad
    yaw_rate_ff = 0.0
    if _fin(sp.yaw_rad):
        yaw_sp = sp.yaw_rad
    elif _fin(sp.yaw_rate_rad_s):
        yaw_rate_ff = max(-p.mc_rate_max_rad_s[2], min(p.mc_rate_max_rad_s[2], sp.yaw_rate_rad_s))
        yaw_sp = yaw_sp + yaw_rate_ff * dt
    yaw_sp = math.atan2(math.sin(yaw_sp), math.cos(yaw_sp))

    # Desired attitude: body z against the thrust vector, heading yaw_sp.
    zx, zy, zz = -fx / fn, -fy / fn, -fz / fn
    cx, cy = math.cos(yaw_sp), math.sin(yaw_sp)
    yx, yy, yz = zy * 0.0 - zz * cy, zz * cx - zx * 0.0, zx * cy - zy * cx
    yn = math.sqrt(yx * yx + yy * yy + yz * yz)
    yx, yy, yz = yx / yn, yy / yn, yz / yn
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    qd = _quat_from_rot(xx, yx, zx, xy, yy, zy, xz, yz, zz)

    # Attitude error e = conj(q) ⊗ q_des → body-rate setpoint.
    w, x, y, z = s.q
    dw, dx, dy, dz = qd
    ew = w * dw + x * dx + y * dy + z * dz
    ex = w * dx - x * dw - y * dz + z * dy
    ey = w * dy + x * dz - y * dw - z * dx
    ez = w * dz - x * dy + y * dx - z * dw
    if ew < 0.0:
        ex, ey, ez = -ex, -ey, -ez
    rmax = p.mc_rate_max_rad_s
    wsp = (
        max(-rmax[0], min(rmax[0], 2.0 * p.mc_roll_p * ex)),
        max(-rmax[1], min(rmax[1], 2.0 * p.mc_pitch_p * ey)),
        max(-rmax[2], min(rmax[2], 2.0 * p.mc_yaw_p * ez + yaw_rate_ff)),
    )

    # Rate loop: angular acceleration command → torque, with gyroscopic compensation.
    jx, jy, jz = p.inertia_kg_m2
    ox, oy, oz = s.omega_frd_rad_s
    kr = p.mc_rate_gain_1_s
    tx = jx * kr[0] * (wsp[0] - ox) + (jz - jy) * oy * oz
    ty = jy * kr[1] * (wsp[1] - oy) + (jx - jz) * ox * oz
    tz = jz * kr[2] * (wsp[2] - oz) + (jy - jx) * ox * oy

    # Collective thrust: the thrust vector projected on the current body z axis.
    bz = rotate_body_to_ned(s.q, (0.0, 0.0, 1.0))
    thrust = max(0.0, -(fx * bz[0] + fy * bz[1] + fz * bz[2]))
    return ControlOutput(
        _mix(p, thrust, tx, ty, tz), (vint[0], vint[1], vint[2]), yaw_sp, (acc[0], acc[1], acc[2])
    )


def _mix(p: QuadParams, thrust: float, tx: float, ty: float, tz: float):
    """X quad, PX4 rotor order: 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right
    CW. Yaw authority is given up first when a rotor would saturate."""
    d = p.arm_m / math.sqrt(2.0)
    a, b, c = -tx / d, ty / d, tz / p.torque_coeff_m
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
    d = p.arm_m / math.sqrt(2.0)
    return (
        t1 + t2 + t3 + t4,
        -d * (t1 - t2 - t3 + t4),
        d * (t1 - t2 + t3 - t4),
        p.torque_coeff_m * (t1 + t2 - t3 - t4),
    )


# --- the rigid body -----------------------------------------------------------------------


def step(p: QuadParams, s: QuadState, sp: Setpoint, dt: float, env: Env = CALM) -> QuadState:
    """Advance the controlled vehicle by `dt` seconds (semi-implicit Euler, fixed step)."""
    if env.motors_on:
        ctl = control(p, s, sp, dt)
        w_idle = p.rotor_idle_fraction * p.rotor_speed_max_rad_s
        w_cmd = [
            max(w_idle, min(p.rotor_speed_max_rad_s, math.sqrt(t / p.thrust_coeff_n_s2)))
            for t in ctl.rotor_thrust_cmd_n
        ]
        vint, yaw_sp = ctl.vel_int_m_s2, ctl.yaw_sp_rad
    else:
        w_cmd = [0.0, 0.0, 0.0, 0.0]
        vint, yaw_sp = (0.0, 0.0, 0.0), s.yaw_rad
    alpha = 1.0 - math.exp(-dt / p.motor_tau_s)
    rotor = tuple(
        (wi + alpha * (wc - wi)) * (1.0 if h > 0.0 else 0.0)
        for wi, wc, h in zip(s.rotor_rad_s, w_cmd, env.rotor_health, strict=True)
    )
    rotor_thrust = tuple(
        p.thrust_coeff_n_s2 * wi * wi * h for wi, h in zip(rotor, env.rotor_health, strict=True)
    )
    thrust, tx, ty, tz = _rotor_wrench(p, rotor_thrust)

    # Translation.
    m = p.mass_kg
    fb = rotate_body_to_ned(s.q, (0.0, 0.0, -thrust))
    vx, vy, vz = s.vel_ned_m_s
    rx, ry, rz = vx - env.wind_ned_m_s[0], vy - env.wind_ned_m_s[1], vz - env.wind_ned_m_s[2]
    sp_rel = math.sqrt(rx * rx + ry * ry + rz * rz)
    kd = p.drag_linear_n_s_m + p.drag_quadratic_n_s2_m2 * sp_rel
    ax = (fb[0] - kd * rx + env.force_ned_n[0]) / m
    ay = (fb[1] - kd * ry + env.force_ned_n[1]) / m
    az = (fb[2] - kd * rz + env.force_ned_n[2]) / m + GRAVITY_M_S2

    # Rotation.
    jx, jy, jz = p.inertia_kg_m2
    ox, oy, oz = s.omega_frd_rad_s
    c = p.angular_damping
    dox = (tx - (jz - jy) * oy * oz - c * ox) / jx
    doy = (ty - (jx - jz) * ox * oz - c * oy) / jy
    doz = (tz - (jy - jx) * ox * oy - c * oz) / jz

    on_ground = s.on_ground
    px, py, pz = s.pos_ned_m
    if on_ground and az >= 0.0:
        # Resting on the ground: the ground carries the weight, friction holds it still.
        return QuadState(
            s.t_s + dt, (px, py, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
            quat_from_yaw(s.yaw_rad), (0.0, 0.0, 0.0), rotor, (0.0, 0.0, min(vint[2], 0.0)),
            yaw_sp, True,
        )  # fmt: skip
    vx, vy, vz = vx + ax * dt, vy + ay * dt, vz + az * dt
    px, py, pz = px + vx * dt, py + vy * dt, pz + vz * dt
    ox, oy, oz = ox + dox * dt, oy + doy * dt, oz + doz * dt
    w, x, y, z = s.q
    h = 0.5 * dt
    qw = w + h * (-x * ox - y * oy - z * oz)
    qx = x + h * (w * ox + y * oz - z * oy)
    qy = y + h * (w * oy - x * oz + z * ox)
    qz = z + h * (w * oz + x * oy - y * ox)
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    q = (qw / n, qx / n, qy / n, qz / n)
    on_ground = False
    if pz >= 0.0:  # touchdown
        pz, on_ground = 0.0, True
        vx, vy, vz = 0.0, 0.0, 0.0
        q, (ox, oy, oz) = quat_from_yaw(yaw_from_quat(q)), (0.0, 0.0, 0.0)
    return QuadState(
        s.t_s + dt, (px, py, pz), (vx, vy, vz), (ax, ay, az), q, (ox, oy, oz), rotor,
        vint, yaw_sp, on_ground,
    )  # fmt: skip


class QuadModel:
    """`step` bound to one set of params; agrees exactly with the functional form."""

    def __init__(self, params: QuadParams | None = None) -> None:
        self.params = params or QuadParams()

    def initial_state(self, yaw_rad: float = 0.0) -> QuadState:
        return initial_state(yaw_rad)

    def step(self, state: QuadState, setpoint: Setpoint, dt: float, env: Env = CALM) -> QuadState:
        return step(self.params, state, setpoint, dt, env)

    def hover_thrust_fraction(self) -> float:
        return self.params.mass_kg * GRAVITY_M_S2 / (4.0 * self.params.rotor_thrust_max_n)
