"""One simulated PX4 vehicle: flight modes, arming, offboard and failsafes around the pure model.

No sockets and no clock: every call takes the simulation time `t_s`, so the same object runs
behind the MAVLink endpoint (`sim.link`), inside `cpf simulate`, and in unit tests.
Behaviour follows PX4 where a MAVSDK user would notice it:

- modes use PX4's custom_mode encoding (main << 16 | sub << 24);
- ARM_DISARM / DO_SET_MODE / NAV_TAKEOFF / NAV_LAND / NAV_RETURN_TO_LAUNCH answer like PX4's
  commander: a refused transition is MAV_RESULT_TEMPORARILY_REJECTED with a STATUSTEXT;
- OFFBOARD is entered while the newest setpoint is younger than COM_OF_LOSS_T, as in PX4's
  offboardCheck (`offboard_stream_ok`: one fresh setpoint suffices); when setpoints stop for
  COM_OF_LOSS_T the vehicle holds, announces it,
  and after COM_FAIL_ACT_T applies COM_OBL_RC_ACT (0,1,2,5 hold · 3 RTL · 4 land ·
  6 terminate · 7 disarm);
- takeoff climbs to MIS_TAKEOFF_ALT at MPC_TKO_SPEED then holds; land descends at
  MPC_LAND_SPEED and disarms COM_DISARM_LAND seconds after touchdown; an armed vehicle that
  never takes off disarms after COM_DISARM_PRFLT.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections import deque
from dataclasses import dataclass

from sim import auto
from sim.model import CALM, Env, QuadParams, QuadState, Setpoint, initial_state, step

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6

LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = range(5)
FORCE_MAGIC = 21196  # PX4's "force" value for ARM_DISARM param2


class Mode(enum.Enum):
    """PX4 modes as (main mode, sub mode)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    ORBIT = (3, 1)  # PX4's NAVIGATION_STATE_ORBIT: main POSCTL, sub ORBIT (DO_ORBIT only)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        for mode in cls:
            if mode.value == (main, sub) or (mode.value == (main, 0) and main != 4):
                return mode
        return None


# Parameters: name → (default, is_integer). Integers travel PX4-style, byte-wise in the float.
PARAM_DEFAULTS: dict[str, tuple[float, bool]] = {
    "MIS_TAKEOFF_ALT": (2.5, False),
    "COM_OF_LOSS_T": (1.0, False),
    "COM_OBL_RC_ACT": (0, True),
    "COM_FAIL_ACT_T": (5.0, False),
    "COM_DISARM_LAND": (2.0, False),
    "COM_DISARM_PRFLT": (10.0, False),
    "MPC_XY_VEL_MAX": (12.0, False),
    "MPC_Z_VEL_MAX_UP": (3.0, False),
    "MPC_Z_VEL_MAX_DN": (1.5, False),
    "MPC_TKO_SPEED": (1.5, False),
    "MPC_LAND_SPEED": (0.7, False),
    "MPC_XY_CRUISE": (5.0, False),
    "MPC_TILTMAX_AIR": (45.0, False),
    "MPC_XY_P": (0.95, False),
    "MPC_Z_P": (1.0, False),
    "MPC_XY_VEL_P_ACC": (1.8, False),
    "MPC_XY_VEL_I_ACC": (0.4, False),
    "MPC_Z_VEL_P_ACC": (4.0, False),
    "MPC_Z_VEL_I_ACC": (2.0, False),
    "MC_ROLL_P": (6.5, False),
    "MC_PITCH_P": (6.5, False),
    "MC_YAW_P": (2.8, False),
    "RTL_RETURN_ALT": (30.0, False),
    "NAV_DLL_ACT": (0, True),
    "SYS_AUTOSTART": (10016, True),
    "MAV_SYS_ID": (1, True),
    "SYS_FAILURE_EN": (0, True),  # as PX4: MAV_CMD_INJECT_FAILURE is refused while 0
}
_MODEL_PARAMS = {
    "MPC_XY_VEL_MAX": "mpc_xy_vel_max_m_s",
    "MPC_Z_VEL_MAX_UP": "mpc_z_vel_max_up_m_s",
    "MPC_Z_VEL_MAX_DN": "mpc_z_vel_max_dn_m_s",
    "MPC_TILTMAX_AIR": "mpc_tiltmax_air_deg",
    "MPC_XY_P": "mpc_xy_p",
    "MPC_Z_P": "mpc_z_p",
    "MPC_XY_VEL_P_ACC": "mpc_xy_vel_p_acc",
    "MPC_XY_VEL_I_ACC": "mpc_xy_vel_i_acc",
    "MPC_Z_VEL_P_ACC": "mpc_z_vel_p_acc",
    "MPC_Z_VEL_I_ACC": "mpc_z_vel_i_acc",
    "MC_ROLL_P": "mc_roll_p",
    "MC_PITCH_P": "mc_pitch_p",
    "MC_YAW_P": "mc_yaw_p",
}

# SET_POSITION_TARGET_* type_mask bits (MAVLink POSITION_TARGET_TYPEMASK)
_IGN_POS, _IGN_VEL, _IGN_ACC = 0x007, 0x038, 0x1C0
_IGN_YAW, _IGN_YAW_RATE = 0x400, 0x800
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9
_OFFBOARD_MAX_GAP_S = 0.5  # "more than 2 Hz"
_OFFBOARD_WINDOW_S = 1.0  # "... for the last second"
_OFFBOARD_MIN_IN_WINDOW = 3


@dataclass
class StatusText:
    severity: int
    text: str


def _finite_or_nan(v: float) -> float:
    return v if math.isfinite(v) else math.nan


class Vehicle:
    """A PX4-like vehicle. `tick(t_s, dt)` advances it; commands and setpoints change it."""

    def __init__(
        self,
        sysid: int = 1,
        params: QuadParams | None = None,
        yaw_rad: float = 0.0,
    ) -> None:
        self.sysid = sysid
        self.model_params = params or QuadParams()
        self.state: QuadState = initial_state(yaw_rad)
        self.params: dict[str, float] = {k: v for k, (v, _) in PARAM_DEFAULTS.items()}
        self.params["MAV_SYS_ID"] = sysid
        self._apply_model_params()
        self.armed = False
        self.mode = Mode.HOLD
        self.env: Env = CALM
        self.killed = False
        self.status: deque[StatusText] = deque(maxlen=32)
        self.changed = False  # set on arm/mode change: the endpoint sends a heartbeat now
        self._hold_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._hold_yaw = yaw_rad
        self._takeoff_xy = (0.0, 0.0)
        self._takeoff_alt_m = 2.5
        self._rtl_phase = "climb"
        self._sp: Setpoint | None = None
        self._sp_times: deque[float] = deque(maxlen=_OFFBOARD_MIN_IN_WINDOW)  # the newest
        self._sp_last_t = -math.inf
        self._sp_stream_t = math.inf  # when the current unbroken setpoint stream began
        self._failsafe_t: float | None = None
        self._armed_t = 0.0
        self._landed_t: float | None = None
        self._flew = False
        self.t_s = 0.0
        self.auto = auto.AutoState()  # MISSION / ORBIT / goto guidance (sim/auto.py)

    # --- parameters -------------------------------------------------------------------

    def param_is_int(self, name: str) -> bool:
        return PARAM_DEFAULTS[name][1]

    def set_param(self, name: str, value: float) -> bool:
        """Set a known parameter; False for an unknown name or a non-finite value."""
        if name not in self.params or not math.isfinite(value):
            return False
        self.params[name] = int(value) if self.param_is_int(name) else float(value)
        if name in _MODEL_PARAMS:
            self._apply_model_params()
        return True

    def _apply_model_params(self) -> None:
        self.model_params = dataclasses.replace(
            self.model_params, **{f: float(self.params[n]) for n, f in _MODEL_PARAMS.items()}
        )

    # --- what telemetry reports -------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    @property
    def landed_state(self) -> int:
        if self.state.on_ground:
            return LANDED_ON_GROUND
        if self.mode == Mode.TAKEOFF:
            return LANDED_TAKEOFF
        if self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_phase == "land"):
            return LANDED_LANDING
        return LANDED_IN_AIR

    @property
    def in_air(self) -> bool:
        return not self.state.on_ground

    def _say(self, severity: int, text: str) -> None:
        self.status.append(StatusText(severity, text))

    def _set_mode(self, mode: Mode) -> None:
        s = self.state
        if mode in (Mode.HOLD, Mode.POSCTL):
            self._hold_pos = s.pos_ned_m
            self._hold_yaw = s.yaw_rad
        elif mode == Mode.TAKEOFF:
            self._takeoff_xy = s.pos_ned_m[:2]
            self._hold_yaw = s.yaw_rad
        elif mode == Mode.LAND:
            self._hold_pos = s.pos_ned_m
            self._hold_yaw = s.yaw_rad
        elif mode == Mode.RTL:
            self._rtl_phase = "climb"
            self._hold_yaw = s.yaw_rad
        if mode != self.mode:
            self.changed = True
        if mode != Mode.OFFBOARD:
            self._failsafe_t = None if mode != Mode.HOLD else self._failsafe_t
        self.mode = mode

    # --- commands ---------------------------------------------------------------------

    def arm(self, t_s: float, force: bool = False) -> int:
        if self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.state.on_ground and not force:
            self._say(SEVERITY_CRITICAL, "Arming denied: vehicle not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if any(h <= 0.0 for h in self.env.rotor_health) and not force:
            self._say(SEVERITY_CRITICAL, "Arming denied: motor failure")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.armed, self.killed, self.changed = True, False, True
        self._armed_t, self._flew, self._landed_t = t_s, False, None
        self._say(SEVERITY_INFO, "Armed by external command")
        return MAV_RESULT_ACCEPTED

    def disarm(self, t_s: float, force: bool = False) -> int:
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if self.in_air and not force:
            self._say(SEVERITY_CRITICAL, "Disarming denied: not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.armed, self.changed = False, True
        self._say(SEVERITY_INFO, "Disarmed by external command" if not force else "Killed")
        if self.mode in (Mode.TAKEOFF, Mode.LAND, Mode.RTL, Mode.OFFBOARD):
            self._set_mode(Mode.HOLD)
        return MAV_RESULT_ACCEPTED

    def request_mode(self, mode: Mode | None, t_s: float) -> int:
        """DO_SET_MODE / SET_MODE: PX4 answers TEMPORARILY_REJECTED when it cannot switch."""
        if mode is None:
            return MAV_RESULT_DENIED
        if mode in (Mode.MANUAL, Mode.ALTCTL, Mode.STABILIZED, Mode.ACRO):
            self._say(SEVERITY_CRITICAL, f"Switching to {mode.name} is not possible: no RC")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if mode == Mode.MISSION and not self.auto.has_mission():
            self._say(SEVERITY_CRITICAL, "Switching to MISSION is not possible: no mission")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if mode == Mode.MISSION and self.mode != Mode.MISSION:
            self.auto.start(self.state.pos_ned_m, self.state.yaw_rad, self.state.on_ground,
                            self.params)  # fmt: skip
        if mode == Mode.OFFBOARD and not self.offboard_stream_ok(t_s):
            self._say(SEVERITY_CRITICAL, "Switching to OFFBOARD is not possible: no setpoints")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if mode == Mode.TAKEOFF:
            return self.takeoff(t_s)
        if mode != self.mode:
            self._set_mode(mode)
            self._failsafe_t = None
        return MAV_RESULT_ACCEPTED

    def takeoff(self, t_s: float, alt_m: float = math.nan) -> int:
        if self.in_air and self.mode != Mode.TAKEOFF:
            self._say(SEVERITY_CRITICAL, "Takeoff denied: already flying")
            return MAV_RESULT_TEMPORARILY_REJECTED
        given = math.isfinite(alt_m) and alt_m > 0.0
        self._takeoff_alt_m = float(alt_m) if given else float(self.params["MIS_TAKEOFF_ALT"])
        self._set_mode(Mode.TAKEOFF)
        self._failsafe_t = None
        self._say(SEVERITY_INFO, f"Takeoff to {self._takeoff_alt_m:.1f} m")
        return MAV_RESULT_ACCEPTED

    def land(self, t_s: float) -> int:
        self._set_mode(Mode.LAND)
        self._failsafe_t = None
        self._say(SEVERITY_INFO, "Landing at current position")
        return MAV_RESULT_ACCEPTED

    def return_to_launch(self, t_s: float) -> int:
        self._set_mode(Mode.RTL)
        self._failsafe_t = None
        self._say(SEVERITY_INFO, "Returning to launch")
        return MAV_RESULT_ACCEPTED

    def hold_at(self, pos_ned_m: tuple[float, float, float], yaw_rad: float = math.nan) -> None:
        """In HOLD, hold this local NED position (and yaw, unless NaN) instead: DO_REPOSITION."""
        if self.mode == Mode.HOLD:
            self._hold_pos = pos_ned_m
            if math.isfinite(yaw_rad):
                self._hold_yaw = yaw_rad

    def fail_motor(self, motor: int) -> None:
        """Rotor `motor` (1..4) stops for good; 0: all four, the vehicle is off (a fault)."""
        if motor not in range(5):
            raise ValueError(f"motor must be 0..4, got {motor!r}")
        health = [0.0] * 4 if motor == 0 else list(self.env.rotor_health)
        if motor:
            health[motor - 1] = 0.0
        self.env = dataclasses.replace(self.env, rotor_health=tuple(health))
        self._say(SEVERITY_CRITICAL, "Motor failure detected" if motor else
                  "Vehicle failure: motors off")  # fmt: skip
        if motor == 0:
            self.kill()

    def kill(self) -> None:
        """Motors off now, whatever the state (flight termination or a vehicle failure)."""
        self.armed, self.killed, self.changed = False, True, True

    # --- offboard ---------------------------------------------------------------------

    def offboard_stream_ok(self, t_s: float) -> bool:
        """PX4's offboardCheck.cpp: OFFBOARD is available while the newest offboard setpoint
        is younger than COM_OF_LOSS_T (the estimate it needs is always valid here), so one
        fresh setpoint suffices."""
        return t_s - self._sp_last_t < self.params["COM_OF_LOSS_T"]

    def offboard_local(
        self,
        t_s: float,
        type_mask: int,
        frame: int,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        acc: tuple[float, float, float],
        yaw_rad: float,
        yaw_rate_rad_s: float,
    ) -> bool:
        """A SET_POSITION_TARGET_LOCAL_NED. False (ignored) for an unsupported frame or an
        infinite value in a used field; NaN in a used field means "not given", as in PX4."""
        if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                         FRAME_BODY_OFFSET_NED):  # fmt: skip
            return False
        nan3 = (math.nan, math.nan, math.nan)
        p = nan3 if type_mask & _IGN_POS == _IGN_POS else pos
        v = nan3 if type_mask & _IGN_VEL == _IGN_VEL else vel
        a = nan3 if type_mask & _IGN_ACC == _IGN_ACC else acc
        y = math.nan if type_mask & _IGN_YAW else yaw_rad
        yr = math.nan if type_mask & _IGN_YAW_RATE else yaw_rate_rad_s
        used = (*p, *v, *a, y, yr)
        if any(math.isinf(x) for x in used):
            return False
        p, v, a = (tuple(_finite_or_nan(c) for c in vec) for vec in (p, v, a))
        if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            cy, sy = math.cos(self.state.yaw_rad), math.sin(self.state.yaw_rad)
            v = (cy * v[0] - sy * v[1], sy * v[0] + cy * v[1], v[2])
            a = (cy * a[0] - sy * a[1], sy * a[0] + cy * a[1], a[2])
            if frame == FRAME_BODY_OFFSET_NED:
                p = (cy * p[0] - sy * p[1], sy * p[0] + cy * p[1], p[2])
        if frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED):
            p = tuple(c + o for c, o in zip(self.state.pos_ned_m, p, strict=True))
        self.offboard_setpoint(t_s, Setpoint(p, v, a, _finite_or_nan(y), _finite_or_nan(yr)))
        return True

    def offboard_setpoint(self, t_s: float, sp: Setpoint) -> None:
        if t_s - self._sp_last_t >= _OFFBOARD_MAX_GAP_S:
            self._sp_stream_t = t_s  # a gap: a new stream begins
        self._sp = sp
        self._sp_times.append(t_s)
        self._sp_last_t = t_s

    # --- time -------------------------------------------------------------------------

    def tick(self, t_s: float, dt: float, env: Env | None = None) -> None:
        """Mode logic at time `t_s`, then one physics step of `dt`."""
        if env is not None:
            self.env = env
        self.t_s = t_s
        self._mode_logic(t_s)
        sp = self._setpoint()
        motors = self.armed and not self.killed
        env_now = self.env if motors == self.env.motors_on else dataclasses.replace(
            self.env, motors_on=motors
        )
        was_on_ground = self.state.on_ground
        self.state = step(self.model_params, self.state, sp, dt, env_now)
        if was_on_ground and not self.state.on_ground and self.armed:
            self._flew = True
            self._landed_t = None
        if self.state.on_ground and not was_on_ground and self._flew:
            self._landed_t = t_s
            self._say(SEVERITY_INFO, "Landing detected")

    def _mode_logic(self, t_s: float) -> None:
        if self.mode == Mode.OFFBOARD and t_s - self._sp_last_t > self.params["COM_OF_LOSS_T"]:
            self._set_mode(Mode.HOLD)
            self._failsafe_t = t_s
            self._say(SEVERITY_CRITICAL, "Failsafe activated: offboard control lost, holding")
        if self._failsafe_t is not None and self.mode == Mode.HOLD:
            if t_s - self._failsafe_t >= self.params["COM_FAIL_ACT_T"]:
                self._failsafe_t = None
                action = int(self.params["COM_OBL_RC_ACT"])
                if action == 3:
                    self.return_to_launch(t_s)
                elif action == 4:
                    self.land(t_s)
                elif action in (6, 7):
                    self._say(SEVERITY_CRITICAL, "Failsafe: motors off")
                    self.kill()
        if self.mode == Mode.TAKEOFF and self.armed:
            target = -self._takeoff_alt_m
            if abs(self.state.pos_ned_m[2] - target) < 0.15:
                self._set_mode(Mode.HOLD)
                self._hold_pos = (*self._takeoff_xy, target)
                self._say(SEVERITY_INFO, "Takeoff complete, holding")
        if self.mode == Mode.RTL and self.armed:
            s = self.state
            ret_d = -auto.rtl_return_alt_m(math.hypot(*s.pos_ned_m[:2]), -s.pos_ned_m[2],
                                           self.params)  # fmt: skip
            if self._rtl_phase == "climb" and s.pos_ned_m[2] <= ret_d + 0.5:
                self._rtl_phase, self._hold_pos = "return", (*s.pos_ned_m[:2], ret_d)
            elif self._rtl_phase == "return" and math.hypot(*s.pos_ned_m[:2]) < 0.5:
                self._rtl_phase, self._hold_pos = "land", s.pos_ned_m
        if self.armed and self.state.on_ground:
            if self._flew and self._landed_t is not None:
                if t_s - self._landed_t >= self.params["COM_DISARM_LAND"]:
                    self._auto_disarm("Disarmed after landing")
            elif not self._flew and t_s - self._armed_t >= self.params["COM_DISARM_PRFLT"]:
                if self.mode != Mode.TAKEOFF and self.mode != Mode.OFFBOARD:
                    self._auto_disarm("Disarmed: no takeoff")

    def _auto_disarm(self, text: str) -> None:
        self.armed, self.changed = False, True
        self._say(SEVERITY_INFO, text)
        if self.mode in (Mode.LAND, Mode.RTL, Mode.TAKEOFF):
            self._set_mode(Mode.HOLD)

    # --- auto guidance hook: MISSION, ORBIT, goto (sim/auto.py, the MAVLink side's) ------

    def start_orbit(self, t_s: float, orbit: auto.Orbit) -> int:
        """DO_ORBIT: circle `orbit` in PX4's ORBIT mode; only in the air, as PX4."""
        if not self.armed or self.state.on_ground:
            self._say(SEVERITY_CRITICAL, "Orbit denied: not flying")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.auto.orbit = orbit
        self._set_mode(Mode.ORBIT)
        self._failsafe_t = None
        return MAV_RESULT_ACCEPTED

    def _auto_setpoint(self) -> Setpoint | None:
        s, a = self.state, self.auto
        if self.mode == Mode.ORBIT and a.orbit is not None:
            return auto.orbit_setpoint(s.pos_ned_m, a.orbit, self.t_s)
        if self.mode == Mode.HOLD and self.armed and not s.on_ground:
            return auto.goto_setpoint(s.pos_ned_m, self._hold_pos, self._hold_yaw, self.params)
        if self.mode == Mode.MISSION and self.armed:
            sp, then = auto.mission_setpoint(a, s.pos_ned_m, s.on_ground, self.t_s, self.params)
            if then == "rtl":
                self.return_to_launch(self.t_s)
            elif then == "hold" and not s.on_ground:
                self._set_mode(Mode.HOLD)
                self.hold_at(sp.pos_ned_m)  # PX4 loiters at the last item, not short of it
                self._say(SEVERITY_INFO, "Mission finished, loitering")
            return sp
        return None

    # ----------------------------------------------------------------------------------

    def _setpoint(self) -> Setpoint:
        s = self.state
        nan = math.nan
        if (sp := self._auto_setpoint()) is not None:
            return sp
        if self.mode == Mode.OFFBOARD and self._sp is not None:
            return self._sp
        if self.mode == Mode.TAKEOFF:
            target = -self._takeoff_alt_m
            kp = self.model_params.mpc_z_p
            vz = max(-self.params["MPC_TKO_SPEED"], min(1.0, kp * (target - s.pos_ned_m[2])))
            return Setpoint((*self._takeoff_xy, nan), (nan, nan, vz), yaw_rad=self._hold_yaw)
        if self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_phase == "land"):
            hx, hy = self._hold_pos[:2]
            return Setpoint((hx, hy, nan), (nan, nan, self.params["MPC_LAND_SPEED"]),
                            yaw_rad=self._hold_yaw)  # fmt: skip
        if self.mode == Mode.RTL:
            ret_d = self._hold_pos[2] if self._rtl_phase == "return" else -auto.rtl_return_alt_m(
                math.hypot(*s.pos_ned_m[:2]), -s.pos_ned_m[2], self.params)
            if self._rtl_phase == "climb":
                return Setpoint((s.pos_ned_m[0], s.pos_ned_m[1], ret_d), yaw_rad=self._hold_yaw)
            dist = math.hypot(*s.pos_ned_m[:2])
            speed = min(self.params["MPC_XY_CRUISE"], self.model_params.mpc_xy_p * dist)
            ux, uy = (-s.pos_ned_m[0] / dist, -s.pos_ned_m[1] / dist) if dist > 1e-6 else (0, 0)
            return Setpoint((nan, nan, ret_d), (speed * ux, speed * uy, nan),
                            yaw_rad=self._hold_yaw)  # fmt: skip
        return Setpoint(self._hold_pos, yaw_rad=self._hold_yaw)
