"""Quadrotor rigid body and a PX4-like control cascade, as pure functions of state and params.

Frames: local NED (north, east, down) in metres about the vehicle's spawn point, body FRD
(forward, right, down). Attitude is the unit quaternion (w, x, y, z) rotating body → NED.
The ground is the plane down = 0 (the spawn point is on the ground).

Airframe: PX4's SIH quadrotor by default (sim.airframe: thrust linear in the motor command,
linear drag SIH_KDV, angular damping SIH_KDW, motor lag SIH_T_TAU), other airframes by name.
Cascade (sim.cascade, PX4 mc_pos_control's PositionControl with PX4's default gains/limits):
position (P) → velocity (PID, feed-forward velocity, limits MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_*)
→ acceleration (+ feed-forward) → thrust vector with tilt limit MPC_TILTMAX_AIR and thrust
limits → attitude (quaternion P) → body rates → four rotor thrusts (X mixer) → rotor speeds
through a first-order motor lag. Setpoint's attitude form (att_q, thrust_frac,
body_rate_rad_s) enters at the attitude loop.

    params = QuadParams()
    state = initial_state(yaw_rad=0.0)
    state = step(params, state, Setpoint(pos_ned_m=(0.0, 0.0, -5.0)), 0.004)

`QuadModel(params).step(state, setpoint, dt)` is the same function bound to its params.
No clocks, sockets or randomness here: wind, pushes and rotor failures come in as `Env`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TypeVar

from sim.cascade import (
    ControlOutput,
    Derived,
    _mix,
    _rotor_wrench,
    control,
    control_step,
    rotor_speed_for_thrust,
)
from sim.quat import (
    GRAVITY_M_S2,
    Quat,
    Vec3,
    euler_from_quat,
    quat_from_yaw,
    rotate_body_to_ned,
    yaw_from_quat,
)

__all__ = [
    "CALM", "ControlOutput", "Env", "GRAVITY_M_S2", "QuadModel", "QuadParams", "QuadState",
    "Quat", "Setpoint", "Vec3", "control", "euler_from_quat", "initial_state", "quat_from_yaw",
    "rotate_body_to_ned", "rotor_speed_for_thrust", "step", "yaw_from_quat", "_mix",
    "_rotor_wrench",
]  # fmt: skip

_NAN = math.nan
_NAN3: Vec3 = (_NAN, _NAN, _NAN)
_NAN4: Quat = (_NAN, _NAN, _NAN, _NAN)
_new, _set = object.__new__, object.__setattr__
_HEALTHY = (1.0, 1.0, 1.0, 1.0)  # Env's default rotor_health: the step skips its products


@dataclass(frozen=True)
class QuadParams:
    """Airframe and controller. Defaults: PX4's SIH quadrotor X with PX4's default tuning
    (sim.airframe "px4-sih-quad"); `sim.params.quad_params` builds one from PX4 parameters.

    Rotor i makes thrust rotor_thrust_max_n · u_i ** thrust_exponent for the motor command
    u_i = rotor speed / rotor_speed_max_rad_s (SIH: linear in the command), yaw torque
    (rotor_torque_max_nm / rotor_thrust_max_n) per newton; the command follows its setpoint
    through a first-order lag motor_tau_s (SIH_T_TAU). Drag: linear + quadratic in the
    air-relative velocity (SIH_KDV; SIH has no quadratic term), angular damping SIH_KDW.
    """

    mass_kg: float = 1.0  # SIH_MASS
    inertia_kg_m2: Vec3 = (0.025, 0.025, 0.03)  # SIH_IXX, SIH_IYY, SIH_IZZ
    moment_arm_m: tuple[float, float] = (0.2, 0.2)  # SIH_L_ROLL, SIH_L_PITCH
    rotor_thrust_max_n: float = 5.0  # SIH_T_MAX
    rotor_torque_max_nm: float = 0.1  # SIH_Q_MAX
    thrust_exponent: float = 1.0
    rotor_speed_max_rad_s: float = 1047.2  # 10000 rpm, what SIH reports as ESC rpm at u = 1
    rotor_idle_fraction: float = 0.05  # armed idle command
    motor_tau_s: float = 0.05  # SIH_T_TAU
    drag_linear_n_s_m: float = 1.0  # SIH_KDV
    drag_quadratic_n_s2_m2: float = 0.0
    angular_damping: float = 0.025  # SIH_KDW
    # PX4 multicopter position/velocity control (mc_pos_control PositionControl)
    mpc_xy_p: float = 0.95
    mpc_z_p: float = 1.0
    mpc_xy_vel_p_acc: float = 1.8
    mpc_xy_vel_i_acc: float = 0.4
    mpc_xy_vel_d_acc: float = 0.2
    mpc_z_vel_p_acc: float = 4.0
    mpc_z_vel_i_acc: float = 2.0
    mpc_z_vel_d_acc: float = 0.0
    mpc_xy_vel_max_m_s: float = 12.0
    mpc_z_vel_max_up_m_s: float = 3.0
    mpc_z_vel_max_dn_m_s: float = 1.5
    mpc_tiltmax_air_deg: float = 45.0
    mpc_thr_hover: float = 0.5
    mpc_use_hte: bool = True  # hover thrust estimator: the controller knows the true hover
    mpc_thr_min: float = 0.12
    mpc_thr_max: float = 1.0
    mpc_thr_xy_marg: float = 0.3
    # PX4 attitude and rate control
    mc_roll_p: float = 4.0
    mc_pitch_p: float = 4.0
    mc_yaw_p: float = 2.8
    mc_rate_gain_1_s: Vec3 = (25.0, 25.0, 12.0)
    mc_rate_max_rad_s: Vec3 = (math.radians(220.0), math.radians(220.0), math.radians(200.0))

    @cached_property
    def derived(self) -> Derived:
        """The figures the step computes from these params, computed once (sim.cascade)."""
        return Derived(self)

    @property
    def thrust_max_n(self) -> float:
        """All four rotors at full command."""
        return 4.0 * self.rotor_thrust_max_n

    @property
    def hover_thrust(self) -> float:
        """Collective thrust (0..1) the controller assumes for hover."""
        if self.mpc_use_hte:
            return min(1.0, self.mass_kg * GRAVITY_M_S2 / self.thrust_max_n)
        return self.mpc_thr_hover


@dataclass(frozen=True, init=False)
class Setpoint:
    """A local-NED setpoint; NaN (or None) components are "not given", like PX4's type_mask.

    Position form (SET_POSITION_TARGET_*): position and velocity on the same axis: velocity
    is feed-forward. Acceleration is always feed-forward on top of the velocity loop, or the
    whole command on axes with neither. No yaw and no yaw rate: hold the last yaw setpoint.

    Attitude form (SET_ATTITUDE_TARGET): `att_q` (w, x, y, z), body FRD → NED, with
    `thrust_frac` the collective thrust 0..1 (1 = all rotors at full command) bypasses the
    position and velocity loops: the attitude loop tracks `att_q`, `body_rate_rad_s` (roll,
    pitch, yaw rate, FRD) is added as feed-forward. With `att_q` NaN and `body_rate_rad_s`
    given, the rate loop tracks those rates directly (with `thrust_frac`). A finite
    `thrust_frac` is what selects the attitude form; position/velocity fields are then ignored.
    """

    pos_ned_m: Vec3 = _NAN3
    vel_ned_m_s: Vec3 = _NAN3
    acc_ned_m_s2: Vec3 = _NAN3
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    att_q: Quat = _NAN4
    thrust_frac: float = math.nan
    body_rate_rad_s: Vec3 = _NAN3

    def __init__(self, pos_ned_m: Vec3 = _NAN3, vel_ned_m_s: Vec3 = _NAN3,
                 acc_ned_m_s2: Vec3 = _NAN3, yaw_rad: float = _NAN,
                 yaw_rate_rad_s: float = _NAN, att_q: Quat = _NAN4, thrust_frac: float = _NAN,
                 body_rate_rad_s: Vec3 = _NAN3) -> None:  # fmt: skip
        """The dataclass's __init__, filling the fields in one assignment instead of eight
        object.__setattr__ calls (the flight modes make a Setpoint every physics step)."""
        _set(self, "__dict__", {
            "pos_ned_m": pos_ned_m, "vel_ned_m_s": vel_ned_m_s, "acc_ned_m_s2": acc_ned_m_s2,
            "yaw_rad": yaw_rad, "yaw_rate_rad_s": yaw_rate_rad_s, "att_q": att_q,
            "thrust_frac": thrust_frac, "body_rate_rad_s": body_rate_rad_s,
        })  # fmt: skip

    @property
    def is_attitude(self) -> bool:
        tf = self.thrust_frac
        return tf - tf == 0.0  # finite (every step asks)


@dataclass(frozen=True)
class Env:
    """What acts on the vehicle from outside the controller during one step."""

    wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    force_ned_n: Vec3 = (0.0, 0.0, 0.0)
    rotor_health: tuple[float, float, float, float] = _HEALTHY  # 0 = failed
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
    thrust_sp_frac: float = 0.0  # the controller's last collective thrust setpoint, 0..1
    vel_sp_ned_m_s: Vec3 = (0.0, 0.0, 0.0)  # its last velocity setpoint (NaN: not used)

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


def _state(t_s, pos, vel, acc, q, omega, rotor, vint, yaw_sp, on_ground, thr_sp, vsp):
    """QuadState(...) as the step makes it 250 times a second per vehicle: the frozen
    dataclass's __init__ spends most of its time in twelve object.__setattr__ calls; this
    fills the same fields in one (QuadState has no __post_init__)."""
    s = _new(QuadState)
    _set(s, "__dict__", {
        "t_s": t_s, "pos_ned_m": pos, "vel_ned_m_s": vel, "acc_ned_m_s2": acc, "q": q,
        "omega_frd_rad_s": omega, "rotor_rad_s": rotor, "vel_int_m_s2": vint,
        "yaw_sp_rad": yaw_sp, "on_ground": on_ground, "thrust_sp_frac": thr_sp,
        "vel_sp_ned_m_s": vsp,
    })  # fmt: skip
    return s


_Frozen = TypeVar("_Frozen", "QuadState", "Setpoint")


def replaced(obj: _Frozen, **changes: object) -> _Frozen:
    """dataclasses.replace(obj, **changes) for a QuadState or a Setpoint (frozen, every field
    in __init__, no __post_init__: the same fields) in one dict copy; the takeoff ramp makes
    two a step."""
    new = _new(type(obj))
    _set(new, "__dict__", {**obj.__dict__, **changes})
    return new


# --- the rigid body -----------------------------------------------------------------------


def step(p: QuadParams, s: QuadState, sp: Setpoint, dt: float, env: Env = CALM) -> QuadState:
    """Advance the controlled vehicle by `dt` seconds (semi-implicit Euler, fixed step).
    Written on plain floats rotor by rotor: it runs 250 times a second per vehicle."""
    k = p.derived
    by_dt = k.by_dt
    _, alpha, damp_x, damp_y, damp_z = by_dt if by_dt[0] == dt else k.for_dt(dt)
    wmax = k.w_max
    thr_sp, vsp = 0.0, s.vel_sp_ned_m_s
    health = env.rotor_health
    w1, w2, w3, w4 = s.rotor_rad_s
    motors_on = env.motors_on
    if motors_on:
        cmd, vint, yaw_sp, _, thr_sp, vsp = control_step(p, k, s, sp, dt)
        c1, c2, c3, c4 = cmd
        tm, idle = k.rotor_max_n, k.w_idle
        u1, u2, u3, u4 = c1 / tm, c2 / tm, c3 / tm, c4 / tm  # the motor commands 0..1
        if not k.rotor_max_ok:  # else the mixer's commands are +0.0 or in (0, tm]: u in [0, 1]
            u1 = u1 if u1 < 1.0 else 1.0
            u2 = u2 if u2 < 1.0 else 1.0
            u3 = u3 if u3 < 1.0 else 1.0
            u4 = u4 if u4 < 1.0 else 1.0
            u1, u2 = (u1 if u1 > 0.0 else 0.0), (u2 if u2 > 0.0 else 0.0)
            u3, u4 = (u3 if u3 > 0.0 else 0.0), (u4 if u4 > 0.0 else 0.0)
        if not k.linear:
            e = 1.0 / k.exponent
            u1, u2, u3, u4 = u1**e, u2**e, u3**e, u4**e
        c1, c2, c3, c4 = u1 * wmax, u2 * wmax, u3 * wmax, u4 * wmax
        c1, c2 = (c1 if c1 > idle else idle), (c2 if c2 > idle else idle)
        c3, c4 = (c3 if c3 > idle else idle), (c4 if c4 > idle else idle)
    else:
        c1 = c2 = c3 = c4 = 0.0
        vint, yaw_sp = (0.0, 0.0, 0.0), s.yaw_rad  # the yaw now (also the ground's below)
    # Motor lag; a failed rotor stops at once. All four healthy (the default Env's tuple):
    # the factors are 1.0, and x * 1.0 is x, so the products are left out.
    w1, w2 = w1 + alpha * (c1 - w1), w2 + alpha * (c2 - w2)
    w3, w4 = w3 + alpha * (c3 - w3), w4 + alpha * (c4 - w4)
    tm = k.rotor_max_n
    if health is _HEALTHY:
        if k.linear:
            t1, t2, t3, t4 = tm * (w1 / wmax), tm * (w2 / wmax), tm * (w3 / wmax), tm * (w4 / wmax)
        else:
            e = k.exponent
            t1, t2, t3, t4 = tm * (w1 / wmax) ** e, tm * (w2 / wmax) ** e, \
                tm * (w3 / wmax) ** e, tm * (w4 / wmax) ** e
    else:
        h1, h2, h3, h4 = health
        w1, w2 = w1 * (1.0 if h1 > 0.0 else 0.0), w2 * (1.0 if h2 > 0.0 else 0.0)
        w3, w4 = w3 * (1.0 if h3 > 0.0 else 0.0), w4 * (1.0 if h4 > 0.0 else 0.0)
        if k.linear:
            t1, t2, t3, t4 = tm * (w1 / wmax) * h1, tm * (w2 / wmax) * h2, \
                tm * (w3 / wmax) * h3, tm * (w4 / wmax) * h4
        else:
            e = k.exponent
            t1, t2, t3, t4 = tm * (w1 / wmax) ** e * h1, tm * (w2 / wmax) ** e * h2, \
                tm * (w3 / wmax) ** e * h3, tm * (w4 / wmax) ** e * h4
    rotor = (w1, w2, w3, w4)
    thrust = t1 + t2 + t3 + t4

    # Translation: the thrust along body -z, rotated to NED (rotate_body_to_ned's third
    # column; its body x and y components are zero).
    m = k.mass
    qw, qx, qy, qz = s.q
    f = -thrust
    fd = (1.0 - 2.0 * (qx * qx + qy * qy)) * f
    vx, vy, vz = s.vel_ned_m_s
    wn, we, wd = env.wind_ned_m_s
    en, ee, ed = env.force_ned_n
    rz = vz - wd
    kd = k.drag_lin
    if k.drag_quad != 0.0:  # SIH has none: no airspeed needed
        rx, ry = vx - wn, vy - we
        kd = kd + k.drag_quad * math.sqrt(rx * rx + ry * ry + rz * rz)

    px, py, pz = s.pos_ned_m
    if s.on_ground and (fd - kd * rz + ed) / m + GRAVITY_M_S2 >= 0.0:
        # Resting on the ground: the ground carries the weight, friction holds it still.
        return _state(
            s.t_s + dt, (px, py, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
            quat_from_yaw(s.yaw_rad if motors_on else yaw_sp), (0.0, 0.0, 0.0), rotor,
            (0.0, 0.0, vint[2]), yaw_sp, True, thr_sp, vsp,
        )  # fmt: skip
    # The rest only in the air (products and sums: nothing above can raise in their stead).
    tx = -k.arm_roll * (t1 - t2 - t3 + t4)
    ty = k.arm_pitch * (t1 - t2 + t3 - t4)
    tz = k.yaw_per_n * (t1 + t2 - t3 - t4)
    fn = 2.0 * (qx * qz + qw * qy) * f
    fe = 2.0 * (qy * qz - qw * qx) * f
    # Rotation.
    jx, jy, jz = k.jx, k.jy, k.jz
    ox, oy, oz = s.omega_frd_rad_s
    c = k.damping
    dox = (tx - k.jzy * oy * oz - c * ox) / jx
    doy = (ty - k.jxz * ox * oz - c * oy) / jy
    doz = (tz - k.jyx * ox * oy - c * oz) / jz
    # Drag and angular damping implicitly (stable for any SIH_KDV / SIH_KDW), the rest explicitly.
    kk = dt * kd / m
    kk1 = 1.0 + kk
    nvx = (vx + dt * (fn + en) / m + kk * wn) / kk1
    nvy = (vy + dt * (fe + ee) / m + kk * we) / kk1
    nvz = (vz + dt * ((fd + ed) / m + GRAVITY_M_S2) + kk * wd) / kk1
    ax, ay, az = (nvx - vx) / dt, (nvy - vy) / dt, (nvz - vz) / dt
    vx, vy, vz = nvx, nvy, nvz
    px, py, pz = px + vx * dt, py + vy * dt, pz + vz * dt
    ox = (ox + dt * (dox + c * ox / jx)) / damp_x
    oy = (oy + dt * (doy + c * oy / jy)) / damp_y
    oz = (oz + dt * (doz + c * oz / jz)) / damp_z
    h = 0.5 * dt
    nw = qw + h * (-qx * ox - qy * oy - qz * oz)
    nx = qx + h * (qw * ox + qy * oz - qz * oy)
    ny = qy + h * (qw * oy - qx * oz + qz * ox)
    nz = qz + h * (qw * oz + qx * oy - qy * ox)
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    q = (nw / n, nx / n, ny / n, nz / n)
    if pz >= 0.0:  # touchdown
        return _state(
            s.t_s + dt, (px, py, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
            quat_from_yaw(yaw_from_quat(q)), (0.0, 0.0, 0.0), rotor, vint,
            yaw_sp, True, thr_sp, vsp,
        )  # fmt: skip
    return _state(
        s.t_s + dt, (px, py, pz), (vx, vy, vz), (ax, ay, az), q, (ox, oy, oz), rotor,
        vint, yaw_sp, False, thr_sp, vsp,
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
        return self.params.mass_kg * GRAVITY_M_S2 / self.params.thrust_max_n


def rests(s: QuadState, new: QuadState) -> bool:
    """`new`, one motors-off `step` from `s`, is `s` bit for bit but for the time. With the
    motors off `step` reads neither the setpoint nor the state's time, so from `new` it gives
    `new` again (sim.vehicle then leaves those steps out): keep it so. repr tells -0.0 from
    0.0; a NaN compares equal only as the same object."""
    b = new.__dict__  # the rotors first: spinning down, the common case, is told at once
    return new.rotor_rad_s == s.rotor_rad_s and all(k == "t_s" or x is b[k] or (
        x == b[k] and repr(x) == repr(b[k])) for k, x in s.__dict__.items())  # fmt: skip
