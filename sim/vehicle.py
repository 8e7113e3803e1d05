"""One simulated PX4 vehicle: flight modes, arming, offboard and failsafes around the pure model.

No sockets and no clock: every call takes the simulation time `t_s`, so the same object runs
behind the MAVLink endpoint (`sim.link`), inside `cpf simulate`, and in unit tests.
Behaviour follows PX4 (752ecd3, SIH quad; ../shared/px4-reference is the contract):

- modes use PX4's custom_mode encoding (main << 16 | sub << 24); a refused DO_SET_MODE is
  MAV_RESULT_TEMPORARILY_REJECTED with PX4's "Switching to <Mode> is currently not available";
  modes that need RC (Manual, Altitude, Position, Acro, Stabilized) are refused: no RC here;
- OFFBOARD is available when the last offboard setpoint is younger than COM_OF_LOSS_T
  (PX4 offboardCheck.cpp: one fresh setpoint is enough). When setpoints stop for longer the
  failsafe acts on COM_OBL_RC_ACT: 0-2 Position mode, which without RC descends at
  MPC_LAND_SPEED to the ground (PX4 reports POSCTL), lands and disarms; 3 RTL and 4 Land
  after COM_FAIL_ACT_T in Hold; 5 Hold; 6 terminate; 7 disarm;
- takeoff: PX4's takeoff ramp (MPC_TKO_RAMP_T), then a climb to MIS_TAKEOFF_ALT; TAKEOFF
  ends in HOLD at 82 % of it as PX4's navigator does; HOLD during the ramp keeps climbing to
  the takeoff altitude; land descends by altitude band (MPC_LAND_ALT1/2/3);
- PX4's land detector (sim.px4modes.LandDetector) decides landed; the vehicle disarms
  COM_DISARM_LAND after landing, or COM_DISARM_PRFLT after arming without taking off.
- MISSION (with an uploaded mission), ORBIT (DO_ORBIT) and goto (DO_REPOSITION in HOLD)
  fly sim.auto's guidance (`self.auto`, the MAVLink endpoint fills it); RTL's return altitude
  is PX4's cone rule (sim.px4modes.rtl_return_alt_m), chosen once when RTL begins.
Parameters: PX4's names and defaults (sim.params), the airframe's values (sim.airframe).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

from sim import auto, commander, navigator
from sim.airframe import airframe as _airframe
from sim.model import (
    CALM,
    Env,
    QuadParams,
    QuadState,
    Setpoint,
    initial_state,
    replaced,
    rests,
    step,
)
from sim.params import MODEL_PARAMS, default_params, is_int, quad_params
from sim.px4modes import (  # Mode, MAV_RESULT_* and LANDED_* are imported from here too
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    M_LAND,
    M_OFFBOARD,
    M_RTL,
    M_TAKEOFF,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    NEEDS_RC,
    SEVERITY_CRITICAL,
    SEVERITY_INFO,
    LandDetector,
    Mode,
    StatusText,
    local_target_setpoint,
    rtl_return_alt_m,
)


class Vehicle:
    """A PX4-like vehicle. `tick(t_s, dt)` advances it; commands and setpoints change it."""

    def __init__(self, sysid: int = 1, params: QuadParams | None = None, yaw_rad: float = 0.0,
                 airframe: str | None = None) -> None:  # fmt: skip
        self.sysid = sysid
        self.airframe = _airframe(airframe)
        self.params: dict[str, float] = default_params(self.airframe.name, sysid)
        self._model_base = params
        self.model_params = params or quad_params(self.params, self.airframe.model_extras)
        self.state: QuadState = initial_state(yaw_rad)
        self.armed = False
        self.mode = Mode.HOLD
        self.env: Env = CALM
        self._env_motors: tuple[Env | None, Env] = (None, CALM)  # (env, motors_on flipped)
        self._rest: QuadState | None = None  # a state the step gives again, with _rest_key's
        self._rest_key: tuple[QuadParams, float, Env] | None = None  # params, dt, Env
        self.killed = False
        self.status: deque[StatusText] = deque(maxlen=32)
        self.land_detector = LandDetector()
        self.failsafe = False
        self._user_mode = Mode.HOLD  # what the user last chose (PX4 returns to it)
        self._hold_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._hold_yaw = yaw_rad
        self._hold_sp: Setpoint | None = None  # Setpoint(_hold_pos, yaw_rad=_hold_yaw)
        self._takeoff_xy = (0.0, 0.0)
        self._takeoff_alt_m = 2.5
        self._takeoff_t = -math.inf
        self._tko = "idle"  # PX4 TakeoffHandling: idle (landed) · ramp · flight
        self._ramp_t0 = 0.0
        self._land_vz = 0.0
        self._liftoff_hold = False  # HOLD entered during the takeoff ramp: climb as TAKEOFF
        self._rtl_phase = "climb"
        self._rtl_d = 0.0  # the return altitude (NED down)
        self._rtl_speed = 0.0
        self._sp: Setpoint | None = None
        self._sp_last_t = -math.inf
        self._failsafe_t: float | None = None
        self._armed_t = 0.0
        self._landed_t = 0.0
        self._dt = 0.004
        self._flew = False
        self.t_s = 0.0
        self.auto = auto.AutoState()  # MISSION / ORBIT / goto guidance (sim.auto)

    # --- parameters -------------------------------------------------------------------

    def param_is_int(self, name: str) -> bool:
        return is_int(name)

    def set_param(self, name: str, value: float) -> bool:
        """Set a known parameter; False for an unknown name or a non-finite value."""
        if name not in self.params or not math.isfinite(value):
            return False
        self.params[name] = int(value) if self.param_is_int(name) else float(value)
        if name in MODEL_PARAMS:
            self.model_params = quad_params(self.params, self.airframe.model_extras,
                                            self._model_base)  # fmt: skip
        return True

    # --- what telemetry reports -------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    @property
    def landed(self) -> bool:
        return self.land_detector.landed

    @property
    def landed_state(self) -> int:
        if self.land_detector.landed:
            return LANDED_ON_GROUND
        if self.mode == M_TAKEOFF:
            return LANDED_TAKEOFF
        if self._descending():
            return LANDED_LANDING
        return LANDED_IN_AIR

    @property
    def in_air(self) -> bool:
        return not self.land_detector.landed

    def _descending(self) -> bool:
        return self.mode == M_LAND or (self.mode == M_RTL and self._rtl_phase == "land")

    def _say(self, severity: int, text: str) -> None:
        self.status.append(StatusText(severity, text))

    def _set_mode(self, mode: Mode, user: bool = True) -> None:
        s = self.state
        if mode in (Mode.HOLD, Mode.POSCTL, Mode.LAND):
            self._hold_pos, self._hold_yaw = s.pos_ned_m, s.yaw_rad
            if mode == Mode.HOLD and self._tko != "flight" and self.mode == Mode.TAKEOFF:
                self._hold_pos = (*self._takeoff_xy, -self._takeoff_alt_m)  # keep lifting off
                self._liftoff_hold = True
            self._land_vz = max(0.0, s.vel_ned_m_s[2])
        elif mode == Mode.TAKEOFF:
            self._takeoff_xy, self._hold_yaw = s.pos_ned_m[:2], s.yaw_rad
        elif mode == Mode.RTL:
            self._rtl_phase, self._hold_yaw = "climb", s.yaw_rad
            self._rtl_d, self._rtl_speed = -rtl_return_alt_m(self.params, s.pos_ned_m), 0.0
        if user:
            self._user_mode, self.failsafe, self._failsafe_t = mode, False, None
        if mode != Mode.HOLD:
            self._liftoff_hold = False
        self.mode = mode

    # --- commands ---------------------------------------------------------------------

    def arm(self, t_s: float, force: bool = False) -> int:
        if self.armed:
            return MAV_RESULT_ACCEPTED
        if self.in_air and not self.state.on_ground and not force:
            self._say(SEVERITY_CRITICAL, "Arming denied: vehicle not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if any(h <= 0.0 for h in self.env.rotor_health) and not force:
            self._say(SEVERITY_CRITICAL, "Arming denied: motor failure")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.armed, self.killed = True, False
        self._armed_t, self._flew, self._tko = t_s, False, "idle"
        self._say(SEVERITY_INFO, "Armed by external command")
        return MAV_RESULT_ACCEPTED

    def disarm(self, t_s: float, force: bool = False) -> int:
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if self.in_air and not force:
            self._say(SEVERITY_CRITICAL, "Disarming denied: not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self._disarmed("Disarmed by external command" if not force else "Killed")
        return MAV_RESULT_ACCEPTED

    def _disarmed(self, text: str) -> None:
        self.armed = False
        self._say(SEVERITY_INFO, text)
        if self.failsafe:  # PX4 falls back to the mode the user had chosen
            self._set_mode(self._user_mode)
        elif self.mode in (Mode.TAKEOFF, Mode.LAND, Mode.RTL):
            self._set_mode(Mode.HOLD)

    def request_mode(self, mode: Mode | None, t_s: float) -> int:
        """DO_SET_MODE / SET_MODE: PX4 answers TEMPORARILY_REJECTED when it cannot switch."""
        if mode is None:
            return MAV_RESULT_DENIED
        if mode in NEEDS_RC or (mode == Mode.ORBIT and self.mode != Mode.ORBIT) or (
            mode == Mode.MISSION and not self.auto.has_mission()
        ) or (mode == Mode.OFFBOARD and not self.offboard_available(t_s)):
            self._say(SEVERITY_CRITICAL, f"Switching to {mode.px4_name} is currently not available")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if mode == Mode.TAKEOFF:
            return self.takeoff(t_s)
        if mode == Mode.MISSION and self.mode != Mode.MISSION:
            s = self.state
            self.auto.start(s.pos_ned_m, s.yaw_rad, self.land_detector.landed, self.params)
        if mode != self.mode or self.failsafe:
            self._set_mode(mode)
        return MAV_RESULT_ACCEPTED

    def takeoff(self, t_s: float, alt_m: float = math.nan) -> int:
        if self.in_air and self.mode != Mode.TAKEOFF:
            self._say(SEVERITY_CRITICAL, "Takeoff denied: already flying")
            return MAV_RESULT_TEMPORARILY_REJECTED
        given = math.isfinite(alt_m) and alt_m > 0.0
        self._takeoff_alt_m = float(alt_m) if given else float(self.params["MIS_TAKEOFF_ALT"])
        if not given:
            self._say(SEVERITY_INFO, f"Using default takeoff altitude: {self._takeoff_alt_m:.1f} m")
        self._set_mode(Mode.TAKEOFF)
        self._takeoff_t = t_s
        return MAV_RESULT_ACCEPTED

    def land(self, t_s: float) -> int:
        self._set_mode(Mode.LAND)
        self._say(SEVERITY_INFO, "Landing at current position")
        return MAV_RESULT_ACCEPTED

    def return_to_launch(self, t_s: float) -> int:
        self._set_mode(Mode.RTL)
        self._say(SEVERITY_INFO, "Returning to launch")
        return MAV_RESULT_ACCEPTED

    def hold_at(self, pos_ned_m: tuple[float, float, float], yaw_rad: float = math.nan) -> None:
        """In HOLD, hold this local NED position (and yaw, unless NaN) instead: DO_REPOSITION."""
        if self.mode == Mode.HOLD:
            self._hold_pos = pos_ned_m
            if math.isfinite(yaw_rad):
                self._hold_yaw = yaw_rad

    def start_orbit(self, t_s: float, orbit: auto.Orbit) -> int:
        """DO_ORBIT: circle `orbit` in PX4's Orbit mode; only in the air, as PX4."""
        if not self.armed or self.land_detector.landed:
            self._say(SEVERITY_CRITICAL, "Orbit denied: not flying")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.auto.orbit = orbit
        self._set_mode(Mode.ORBIT)
        return MAV_RESULT_ACCEPTED

    def fail_motor(self, motor: int) -> None:
        """Rotor `motor` (1..4) stops for good; 0: all four, the vehicle is off (a fault)."""
        if motor not in range(5):
            raise ValueError(f"motor must be 0..4, got {motor!r}")
        health = [0.0] * 4 if motor == 0 else list(self.env.rotor_health)
        if motor:
            health[motor - 1] = 0.0
        rotor_health = (health[0], health[1], health[2], health[3])
        self.env = dataclasses.replace(self.env, rotor_health=rotor_health)
        self._say(SEVERITY_CRITICAL, "Motor failure detected" if motor else
                  "Vehicle failure: motors off")  # fmt: skip
        if motor == 0:
            self.kill()

    def kill(self) -> None:
        """Motors off now, whatever the state (flight termination or a vehicle failure)."""
        self.armed, self.killed = False, True

    # --- offboard ---------------------------------------------------------------------

    def offboard_available(self, t_s: float) -> bool:
        """PX4 offboardCheck.cpp: the last offboard setpoint is younger than COM_OF_LOSS_T
        (the estimate every setpoint kind needs is always valid here)."""
        return self._sp is not None and t_s < self._sp_last_t + self.params["COM_OF_LOSS_T"]

    def offboard_local(self, t_s: float, type_mask: int, frame: int,
                       pos: tuple[float, float, float], vel: tuple[float, float, float],
                       acc: tuple[float, float, float], yaw_rad: float,
                       yaw_rate_rad_s: float) -> bool:  # fmt: skip
        """A SET_POSITION_TARGET_LOCAL_NED. False (ignored) for an unsupported frame or an
        infinite value in a used field; NaN in a used field means "not given", as in PX4."""
        sp = local_target_setpoint(self.state, type_mask, frame, pos, vel, acc, yaw_rad,
                                   yaw_rate_rad_s)  # fmt: skip
        if sp is None:
            return False
        self.offboard_setpoint(t_s, sp)
        return True

    def offboard_setpoint(self, t_s: float, sp: Setpoint) -> None:
        self._sp = sp
        self._sp_last_t = t_s

    # --- time -------------------------------------------------------------------------

    def tick(self, t_s: float, dt: float, env: Env | None = None) -> None:
        """Mode logic at time `t_s`, then one physics step of `dt`."""
        if env is not None:
            self.env = env
        self.t_s, self._dt = t_s, dt
        commander.mode_logic(self, t_s)
        sp = self._sp  # flying OFFBOARD: what mode_setpoint and takeoff_handling would give
        if sp is None or self.mode is not M_OFFBOARD or self._tko != "flight":
            sp = navigator.takeoff_handling(self, t_s, navigator.mode_setpoint(self))
        motors = self.armed and not self.killed
        env_now = self.env
        if motors != env_now.motors_on:  # the same Env with the motors off, made once
            held = self._env_motors
            if held[0] is not env_now:
                held = self._env_motors = (env_now, dataclasses.replace(env_now, motors_on=motors))
            env_now = held[1]
        s = self.state
        if s is self._rest and self._rest_key == (self.model_params, dt, env_now):
            new = self._rest = replaced(s, t_s=s.t_s + dt)  # what step gives: s, a step later
        else:
            new = self._step(s, sp, dt, env_now)
        self.state = new
        detector = self.land_detector
        was_landed = detector.landed
        if not detector.unchanged_by(new, self.armed):
            detector.update(t_s + dt, new, self.model_params, self.params, self.armed,
                            sp.vel_ned_m_s[2])  # fmt: skip
        if detector.landed != was_landed and self.armed:
            if was_landed:
                self._flew = True
                self._say(SEVERITY_INFO, "Takeoff detected")
            else:
                self._landed_t, self._tko = t_s, "idle"
                self._say(SEVERITY_INFO, "Landing detected")

    def _step(self, s: QuadState, sp: Setpoint, dt: float, env_now: Env) -> QuadState:
        """One physics step from `s`, noting a motors-off rest (`sim.model.rests`) for tick."""
        try:
            new = step(self.model_params, s, sp, dt, env_now)
            x, y, z = new.pos_ned_m
            vx, vy, vz = new.vel_ned_m_s
            qw, qx, qy, qz = new.q
            # x - x is 0.0 for a finite x, NaN for inf or NaN: one sum tells all ten; a sum of
            # finite floats is finite unless it overflows, so that sum only when this one is not
            total = x + y + z + vx + vy + vz + qw + qx + qy + qz
            if total - total != 0.0 and (x - x) + (y - y) + (z - z) + (vx - vx) + (vy - vy) \
                    + (vz - vz) + (qw - qw) + (qx - qx) + (qy - qy) + (qz - qz) != 0.0:
                raise OverflowError("non-finite state")
        except (OverflowError, ZeroDivisionError, ValueError):
            # Gains or airframe figures no vehicle can fly with (a PARAM_SET can give
            # them): like PX4 it would tumble and crash; the simulator drops it where it was.
            x, y, _ = self.state.pos_ned_m
            new = initial_state(self.state.yaw_rad if math.isfinite(self.state.yaw_rad)
                                else 0.0, (x, y, 0.0) if math.isfinite(x + y) else (0, 0, 0))
            self.kill()
            self._say(SEVERITY_CRITICAL, "Vehicle failure: control diverged, motors off")
            return new  # not the step's: no rest
        if not env_now.motors_on and new.on_ground and rests(s, new):
            self._rest, self._rest_key = new, (self.model_params, dt, env_now)
        else:
            self._rest = None  # (its key is read only with a rest)
        return new
