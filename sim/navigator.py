"""What PX4's navigator and flight tasks ask of the position controller in each mode
(TAKEOFF climb, LAND descent profile, RTL, the no-RC Descend failsafe, HOLD; MISSION, ORBIT
and goto through sim.auto), and PX4's TakeoffHandling (idle on the ground, the
MPC_TKO_RAMP_T thrust ramp, then flight).
Functions of a sim.vehicle.Vehicle; they read its mode state and return a Setpoint."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from sim import auto
from sim.model import Setpoint, replaced
from sim.px4modes import (
    M_HOLD,
    M_MISSION,
    M_OFFBOARD,
    M_ORBIT,
    M_POSCTL,
    M_RTL,
    M_TAKEOFF,
    SEVERITY_INFO,
    Mode,
    land_descent_speed,
    takeoff_ramp_up_m_s,
)

if TYPE_CHECKING:
    from sim.vehicle import Vehicle

# Figures measured on PX4 (../shared/px4-reference/takeoff.json) that PX4's parameters do not
# name: the navigator hands TAKEOFF over to HOLD at 82 % of the takeoff altitude, the takeoff
# ramp begins about 1 s after the command (PX4's auto trajectory start-up: it climbs 3.2 s
# after the command), and the trajectory approaches the takeoff altitude braking at about
# 0.3 m/s² (PX4 climbs at most 1.0 m/s to 2.5 m).
TAKEOFF_DONE_FRACTION = 0.82
TAKEOFF_RAMP_DELAY_S = 1.0
TAKEOFF_TRAJ_ACC_M_S2 = 0.3
_TAKEOFF_WANTED_M = 0.2  # a setpoint this far above the ground asks for a takeoff


def takeoff_handling(v: Vehicle, t_s: float, sp: Setpoint) -> Setpoint:
    """PX4 TakeoffHandling: idle motors while landed, a thrust ramp when the setpoint asks
    to climb (after COM_SPOOLUP_TIME since arming), then flight."""
    tf = sp.thrust_frac
    if not v.armed or tf - tf == 0.0:  # sp.is_attitude, without the property's call
        return sp
    tko = v._tko
    if tko == "flight":  # flying: nothing below changes the setpoint
        return sp
    s = v.state
    if tko == "idle":
        if t_s - v._takeoff_t < TAKEOFF_RAMP_DELAY_S:
            wants = False
        else:
            wants = (sp.pos_ned_m[2] < s.pos_ned_m[2] - _TAKEOFF_WANTED_M
                     or sp.vel_ned_m_s[2] < -0.1)  # fmt: skip
        if wants and t_s - v._armed_t >= v.params["COM_SPOOLUP_TIME"]:
            v._tko, v._ramp_t0 = "ramp", t_s
        elif v.land_detector.landed:
            return Setpoint(att_q=s.q, thrust_frac=0.0)  # motors at idle on the ground
    if v._tko == "ramp":
        since = t_s - v._ramp_t0
        if since >= v.params["MPC_TKO_RAMP_T"]:
            v._tko = "flight"
        else:
            if s.on_ground:  # PX4 keeps the integrators reset until it flies
                v.state = replaced(s, vel_int_m_s2=(0.0, 0.0, 0.0))
            up = takeoff_ramp_up_m_s(v.params, since)
            vz = sp.vel_ned_m_s[2] if math.isfinite(sp.vel_ned_m_s[2]) else 0.0
            if math.isfinite(sp.pos_ned_m[2]):
                vz += v.model_params.mpc_z_p * (sp.pos_ned_m[2] - s.pos_ned_m[2])
            vz = max(vz, -up)
            return replaced(sp, pos_ned_m=(*sp.pos_ned_m[:2], math.nan),
                            vel_ned_m_s=(*sp.vel_ned_m_s[:2], vz))  # fmt: skip
    return sp

def land_speed(v: Vehicle) -> float:
    """The auto-land descent speed now, its changes limited to MPC_ACC_DOWN_MAX."""
    target = land_descent_speed(v.params, -v.state.pos_ned_m[2])
    step_max = v.params["MPC_ACC_DOWN_MAX"] * v._dt
    v._land_vz += max(-step_max, min(step_max, target - v._land_vz))
    return v._land_vz

def auto_setpoint(v: Vehicle) -> Setpoint | None:
    """MISSION, ORBIT and goto (DO_REPOSITION: HOLD far from the hold point) by sim.auto;
    a finished mission hands over to RTL or to HOLD at its last item. None: another mode."""
    s, a = v.state, v.auto
    if v.mode == M_ORBIT and a.orbit is not None:
        return auto.orbit_setpoint(s.pos_ned_m, a.orbit, v.t_s)
    if v.mode == M_HOLD and v.armed and not v._liftoff_hold and not v.land_detector.landed:
        return auto.goto_setpoint(s.pos_ned_m, v._hold_pos, v._hold_yaw, v.params)
    if v.mode == M_MISSION and v.armed:
        landed = v.land_detector.landed  # PX4's land detector ends a NAV_LAND item
        sp, then = auto.mission_setpoint(a, s.pos_ned_m, landed, v.t_s, v.params)
        if then == "rtl":
            v.return_to_launch(v.t_s)
        elif then == "hold" and not landed:
            v._set_mode(Mode.HOLD)
            v.hold_at(sp.pos_ned_m)  # PX4 loiters at the last item, not short of it
            v._say(SEVERITY_INFO, "Mission finished, loitering")
        return sp
    return None


def mode_setpoint(v: Vehicle) -> Setpoint:
    if v.mode is M_OFFBOARD and v._sp is not None:  # first: auto_setpoint has no OFFBOARD case
        return v._sp
    s, p, nan = v.state, v.params, math.nan
    if (sp := auto_setpoint(v)) is not None:
        return sp
    if v.mode == M_POSCTL and v.failsafe:  # no RC: PX4's Descend task, level
        return Setpoint(vel_ned_m_s=(nan, nan, p["MPC_LAND_SPEED"]),
                        acc_ned_m_s2=(0.0, 0.0, nan), yaw_rad=v._hold_yaw)  # fmt: skip
    if v.mode == M_TAKEOFF or v._liftoff_hold:
        remaining = max(0.0, v._takeoff_alt_m + s.pos_ned_m[2])
        up = min(p["MPC_TKO_SPEED"], math.sqrt(2.0 * TAKEOFF_TRAJ_ACC_M_S2 * remaining))
        if v._liftoff_hold and remaining < 0.05 * v._takeoff_alt_m:
            v._liftoff_hold = False  # up there: an ordinary hold from now on
        return Setpoint((*v._takeoff_xy, nan), (nan, nan, -up), yaw_rad=v._hold_yaw)
    if v._descending():
        hx, hy = v._hold_pos[:2]
        return Setpoint((hx, hy, nan), (nan, nan, land_speed(v)), yaw_rad=v._hold_yaw)
    if v.mode == M_RTL:
        ret_d = v._rtl_d
        if v._rtl_phase == "climb":
            return Setpoint((s.pos_ned_m[0], s.pos_ned_m[1], ret_d), yaw_rad=v._hold_yaw)
        # home at MPC_XY_CRUISE, speeding up and braking at MPC_ACC_HOR (auto modes)
        dist = math.hypot(*s.pos_ned_m[:2])
        acc = max(0.1, p["MPC_ACC_HOR"])
        v._rtl_speed = min(p["MPC_XY_CRUISE"], v._rtl_speed + acc * v._dt,
                           math.sqrt(2.0 * acc * dist), v.model_params.mpc_xy_p * dist + 0.3)
        speed = v._rtl_speed
        ux, uy = (-s.pos_ned_m[0] / dist, -s.pos_ned_m[1] / dist) if dist > 1e-6 else (0, 0)
        return Setpoint((nan, nan, ret_d), (speed * ux, speed * uy, nan),
                        yaw_rad=v._hold_yaw)  # fmt: skip
    sp = v._hold_sp  # the same hold point as the last step: the same Setpoint
    if sp is None or sp.pos_ned_m is not v._hold_pos or sp.yaw_rad is not v._hold_yaw:
        sp = v._hold_sp = Setpoint(v._hold_pos, yaw_rad=v._hold_yaw)
    return sp
