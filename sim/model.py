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

from sim.cascade import ControlOutput, _mix, _rotor_wrench, control, rotor_speed_for_thrust
from sim.quat import (
    GRAVITY_M_S2,
    Quat,
    Vec3,
    euler_from_quat,
    quat_from_yaw,
    rotate_body_to_ned,
    yaw_from_quat,
)
from sim.quat import finite as _fin

__all__ = [
    "CALM", "ControlOutput", "Env", "GRAVITY_M_S2", "QuadModel", "QuadParams", "QuadState",
    "Quat", "Setpoint", "Vec3", "control", "euler_from_quat", "initial_state", "quat_from_yaw",
    "rotate_body_to_ned", "rotor_speed_for_thrust", "step", "yaw_from_quat", "_mix",
    "_rotor_wrench",
]  # fmt: skip

_NAN3: Vec3 = (math.nan, math.nan, math.nan)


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


@dataclass(frozen=True)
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
    att_q: Quat = (math.nan, math.nan, math.nan, math.nan)
    thrust_frac: float = math.nan
    body_rate_rad_s: Vec3 = _NAN3

    @property
    def is_attitude(self) -> bool:
        return _fin(self.thrust_frac)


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


# --- the rigid body -----------------------------------------------------------------------


def step(p: QuadParams, s: QuadState, sp: Setpoint, dt: float, env: Env = CALM) -> QuadState:
    """Advance the controlled vehicle by `dt` seconds (semi-implicit Euler, fixed step)."""
    wmax = p.rotor_speed_max_rad_s
    thr_sp, vsp = 0.0, s.vel_sp_ned_m_s
    if env.motors_on:
        ctl = control(p, s, sp, dt)
        w_idle = p.rotor_idle_fraction * wmax
        w_cmd = [max(w_idle, rotor_speed_for_thrust(p, t)) for t in ctl.rotor_thrust_cmd_n]
        vint, yaw_sp = ctl.vel_int_m_s2, ctl.yaw_sp_rad
        thr_sp, vsp = ctl.thrust_sp_frac, ctl.vel_sp_ned_m_s
    else:
        w_cmd = [0.0, 0.0, 0.0, 0.0]
        vint, yaw_sp = (0.0, 0.0, 0.0), s.yaw_rad
    alpha = 1.0 - math.exp(-dt / p.motor_tau_s)
    wr = [(wi + alpha * (wc - wi)) * (1.0 if h > 0.0 else 0.0)
         for wi, wc, h in zip(s.rotor_rad_s, w_cmd, env.rotor_health, strict=True)]  # fmt: skip
    rotor = (wr[0], wr[1], wr[2], wr[3])
    k = p.thrust_exponent
    rotor_thrust = tuple(
        p.rotor_thrust_max_n * (wi / wmax) ** k * h
        for wi, h in zip(rotor, env.rotor_health, strict=True)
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
            quat_from_yaw(s.yaw_rad), (0.0, 0.0, 0.0), rotor, (0.0, 0.0, vint[2]),
            yaw_sp, True, thr_sp, vsp,
        )  # fmt: skip
    # Drag and angular damping implicitly (stable for any SIH_KDV / SIH_KDW), the rest explicitly.
    k = dt * kd / m
    wn, we, wd = env.wind_ned_m_s
    nvx = (vx + dt * (fb[0] + env.force_ned_n[0]) / m + k * wn) / (1.0 + k)
    nvy = (vy + dt * (fb[1] + env.force_ned_n[1]) / m + k * we) / (1.0 + k)
    nvz = (vz + dt * ((fb[2] + env.force_ned_n[2]) / m + GRAVITY_M_S2) + k * wd) / (1.0 + k)
    ax, ay, az = (nvx - vx) / dt, (nvy - vy) / dt, (nvz - vz) / dt
    vx, vy, vz = nvx, nvy, nvz
    px, py, pz = px + vx * dt, py + vy * dt, pz + vz * dt
    ox = (ox + dt * (dox + c * ox / jx)) / (1.0 + dt * c / jx)
    oy = (oy + dt * (doy + c * oy / jy)) / (1.0 + dt * c / jy)
    oz = (oz + dt * (doz + c * oz / jz)) / (1.0 + dt * c / jz)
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
        ax, ay, az = 0.0, 0.0, 0.0
        q, (ox, oy, oz) = quat_from_yaw(yaw_from_quat(q)), (0.0, 0.0, 0.0)
    return QuadState(
        s.t_s + dt, (px, py, pz), (vx, vy, vz), (ax, ay, az), q, (ox, oy, oz), rotor,
        vint, yaw_sp, on_ground, thr_sp, vsp,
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
