"""PX4's commander for the simulated vehicle: what happens after each physics step (the
offboard-loss failsafe, TAKEOFF's hand-over to HOLD, RTL's phases, the auto-disarms).
Functions of a sim.vehicle.Vehicle, as sim.navigator's are; they read and set its mode state."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from sim.navigator import TAKEOFF_DONE_FRACTION
from sim.px4modes import M_HOLD, M_OFFBOARD, M_RTL, M_TAKEOFF, SEVERITY_CRITICAL, Mode

if TYPE_CHECKING:
    from sim.vehicle import Vehicle


def mode_logic(v: Vehicle, t_s: float) -> None:
    """After each physics step: the offboard-loss failsafe and its delayed action, TAKEOFF
    handing over to HOLD, RTL's climb, return and land, and the auto-disarms."""
    p = v.params
    if v.mode is M_OFFBOARD and v.armed and not v.offboard_available(t_s):
        offboard_lost(v, t_s)
    if v._failsafe_t is not None and v.mode is M_HOLD:
        if t_s - v._failsafe_t >= p["COM_FAIL_ACT_T"]:
            v._failsafe_t = None
            action = int(p["COM_OBL_RC_ACT"])
            v._set_mode(Mode.RTL if action == 3 else Mode.LAND, user=False)
    if v.mode is M_TAKEOFF and v.armed:
        if -v.state.pos_ned_m[2] >= TAKEOFF_DONE_FRACTION * v._takeoff_alt_m:
            v._set_mode(Mode.HOLD)
            v._hold_pos = (*v._takeoff_xy, -v._takeoff_alt_m)
    if v.mode is M_RTL and v.armed:
        s = v.state
        if v._rtl_phase == "climb" and s.pos_ned_m[2] <= v._rtl_d + 0.5:
            v._rtl_phase, v._hold_pos = "return", (*s.pos_ned_m[:2], v._rtl_d)
        elif v._rtl_phase == "return" and math.hypot(*s.pos_ned_m[:2]) < 0.5:
            v._rtl_phase, v._hold_pos = "land", s.pos_ned_m
            v._land_vz = 0.0
    if v.armed and v.land_detector.landed:
        if v._flew:
            if 0.0 < p["COM_DISARM_LAND"] <= t_s - v._landed_t:
                v._disarmed("Disarmed by landing")
        elif 0.0 < p["COM_DISARM_PRFLT"] <= t_s - v._armed_t:
            if v.mode != Mode.TAKEOFF and v._tko == "idle":
                v._disarmed("Disarmed by auto preflight disarming")


def offboard_lost(v: Vehicle, t_s: float) -> None:
    """PX4's COM_OBL_RC_ACT once offboard set-points stop (after COM_OF_LOSS_T)."""
    action = int(v.params["COM_OBL_RC_ACT"])
    v._say(SEVERITY_CRITICAL, "Failsafe activated")
    if action in (6, 7):
        v.failsafe = True
        v.kill()
        return
    mode = Mode.POSCTL if action in (0, 1, 2) else Mode.HOLD
    v._set_mode(mode, user=False)
    v.failsafe = True
    v._failsafe_t = t_s if action in (3, 4) else None
