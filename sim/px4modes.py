"""PX4's vocabulary and the small PX4 state machines the simulated vehicle runs.

- Mode: PX4 modes as (main mode, sub mode), custom_mode encoding main << 16 | sub << 24,
  with PX4's user-facing names ("Offboard", "Hold", ...);
- MAV_RESULT_* / SEVERITY_* / LANDED_* as MAVLink has them;
- LandDetector: PX4's multicopter land detector (ground contact → maybe landed → landed,
  each held for LNDMC_TRIG_TIME / 3, on PX4's thrust and movement conditions);
- land_descent_speed: PX4's auto-land speed by altitude (MPC_LAND_ALT1/2/3, MPC_Z_V_AUTO_DN,
  MPC_LAND_SPEED, MPC_LAND_CRWL), and takeoff_ramp_up_m_s: PX4's takeoff thrust ramp
  (MPC_TKO_RAMP_T from -g / MPC_Z_VEL_P_ACC up to MPC_TKO_SPEED).
Pure: state in, state out; no clock.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from sim.model import GRAVITY_M_S2, QuadParams, QuadState, Setpoint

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
    ORBIT = (3, 1)  # PX4's NAVIGATION_STATE_ORBIT: main POSCTL, sub ORBIT (DO_ORBIT)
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

    @property
    def px4_name(self) -> str:
        """The name PX4's commander uses in its messages (mode_util nav_state_names)."""
        return _PX4_NAMES[self]

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        for mode in cls:  # an exact match first: (3, 1) is ORBIT, not POSCTL
            if mode.value == (main, sub):
                return mode
        for mode in cls:
            if mode.value == (main, 0) and main != 4:
                return mode
        return None


# The members the physics step asks about, as module constants: in Python 3.11 `Mode.HOLD` is
# a lookup through EnumType.__getattr__ (0.1 µs), and a step compares the mode up to ten times.
M_HOLD, M_OFFBOARD, M_TAKEOFF, M_LAND = Mode.HOLD, Mode.OFFBOARD, Mode.TAKEOFF, Mode.LAND
M_RTL, M_ORBIT, M_MISSION, M_POSCTL = Mode.RTL, Mode.ORBIT, Mode.MISSION, Mode.POSCTL

_PX4_NAMES = {
    Mode.MANUAL: "Manual", Mode.ALTCTL: "Altitude", Mode.POSCTL: "Position",
    Mode.ORBIT: "Orbit",
    Mode.TAKEOFF: "Takeoff", Mode.HOLD: "Hold", Mode.MISSION: "Mission", Mode.RTL: "Return",
    Mode.LAND: "Land", Mode.ACRO: "Acro", Mode.OFFBOARD: "Offboard",
    Mode.STABILIZED: "Stabilized",
}  # fmt: skip
# Modes that need a manual control input (RC or joystick); the simulator has none.
NEEDS_RC = frozenset({Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.ACRO, Mode.STABILIZED})


# SET_POSITION_TARGET_* type_mask bits (MAVLink POSITION_TARGET_TYPEMASK)
_IGN_POS, _IGN_VEL, _IGN_ACC = 0x007, 0x038, 0x1C0
_IGN_YAW, _IGN_YAW_RATE = 0x400, 0x800
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9


def _not_nan3(vec: Sequence[float]) -> tuple[float, float, float]:
    """vec[0..2] with a NaN made math.nan, for values known not to be infinite (the same as
    `v if math.isfinite(v) else math.nan` for each, without three calls)."""
    x, y, z = vec[0], vec[1], vec[2]
    return (x if x == x else _NAN, y if y == y else _NAN, z if z == z else _NAN)


_NAN, _INF, _NINF = math.nan, math.inf, -math.inf
_INFS = (_INF, _NINF)


def _used3(vec: Sequence[float]) -> tuple[float, float, float] | None:
    """vec[0..2] of a field the setpoint uses: None if one is infinite, a NaN made math.nan."""
    x, y, z = vec[0], vec[1], vec[2]
    total = x + y + z
    if total - total == 0.0:  # all finite (a sum of finite values that overflows: below)
        return (x, y, z)
    if x in _INFS or y in _INFS or z in _INFS:  # math.isinf: == inf or == -inf
        return None
    return _not_nan3(vec)


def local_target_setpoint(s: QuadState, type_mask: int, frame: int, pos: Sequence[float],
                          vel: Sequence[float], acc: Sequence[float], yaw_rad: float,
                          yaw_rate_rad_s: float) -> Setpoint | None:  # fmt: skip
    """A SET_POSITION_TARGET_LOCAL_NED as a local-NED Setpoint for a vehicle in state `s`:
    None for an unsupported frame or an infinite value in a used field; NaN in a used field
    means "not given", as in PX4. Body frames rotate by the heading; offset frames add the
    current position."""
    if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                     FRAME_BODY_OFFSET_NED):  # fmt: skip
        return None
    nan3 = (math.nan, math.nan, math.nan)
    p = nan3 if type_mask & _IGN_POS == _IGN_POS else _used3(pos)
    v = nan3 if type_mask & _IGN_VEL == _IGN_VEL else _used3(vel)
    a = nan3 if type_mask & _IGN_ACC == _IGN_ACC else _used3(acc)
    y = math.nan if type_mask & _IGN_YAW else yaw_rad
    yr = math.nan if type_mask & _IGN_YAW_RATE else yaw_rate_rad_s
    if p is None or v is None or a is None or y in _INFS or yr in _INFS:
        return None
    if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        cy, sy = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        v = (cy * v[0] - sy * v[1], sy * v[0] + cy * v[1], v[2])
        a = (cy * a[0] - sy * a[1], sy * a[0] + cy * a[1], a[2])
        if frame == FRAME_BODY_OFFSET_NED:
            p = (cy * p[0] - sy * p[1], sy * p[0] + cy * p[1], p[2])
    if frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED):
        here = s.pos_ned_m
        p = (here[0] + p[0], here[1] + p[1], here[2] + p[2])
    return Setpoint(p, v, a, y if y == y else _NAN, yr if yr == yr else _NAN)


@dataclass
class StatusText:
    severity: int
    text: str


def land_descent_speed(params: Mapping[str, float], alt_m: float) -> float:
    """PX4's auto-land descent speed (m/s, down) at height `alt_m` above home."""
    fast = params["MPC_Z_V_AUTO_DN"]
    land, crawl = params["MPC_LAND_SPEED"], params["MPC_LAND_CRWL"]
    alt1, alt2, alt3 = params["MPC_LAND_ALT1"], params["MPC_LAND_ALT2"], params["MPC_LAND_ALT3"]
    if alt_m >= alt1:
        v = fast
    elif alt_m > alt2 and alt1 > alt2:
        v = land + (fast - land) * (alt_m - alt2) / (alt1 - alt2)
    else:
        v = land
    if alt_m < alt3:  # SIH has a distance sensor: PX4 crawls the last metre
        v = min(v, crawl)
    return max(0.0, v)


def rtl_return_alt_m(params: Mapping[str, float], pos_ned_m) -> float:
    """PX4's RTL return altitude above home (home = the local origin): RTL_RETURN_ALT far
    away; within RTL_MIN_DIST the cone RTL_CONE_ANG (at least 2 · NAV_ACC_RAD); within
    NAV_ACC_RAD twice the distance; never below the current altitude (no descent first)."""
    d = math.hypot(pos_ned_m[0], pos_ned_m[1])
    full, acc_rad = params["RTL_RETURN_ALT"], params["NAV_ACC_RAD"]
    floor = 2.0 * acc_rad
    if d <= acc_rad:
        alt = 2.0 * d
    else:
        alt = full
        if d <= params["RTL_MIN_DIST"]:
            cone = math.radians(min(89.0, max(1.0, params["RTL_CONE_ANG"])))
            alt = min(full, max(floor, d / math.tan(cone)))
        alt = max(alt, floor)
    return max(alt, -pos_ned_m[2])


def takeoff_ramp_up_m_s(params: Mapping[str, float], since_start_s: float) -> float:
    """PX4's takeoff ramp: the upward velocity setpoint allowed `since_start_s` into it,
    from -g / MPC_Z_VEL_P_ACC (no thrust) to MPC_TKO_SPEED over MPC_TKO_RAMP_T."""
    v0 = -GRAVITY_M_S2 / max(0.1, params["MPC_Z_VEL_P_ACC"])
    v1, ramp = params["MPC_TKO_SPEED"], params["MPC_TKO_RAMP_T"]
    if ramp <= 0.0 or since_start_s >= ramp:
        return v1
    return v0 + (v1 - v0) * max(0.0, since_start_s) / ramp


GROUND_SENSOR_M = 1.0  # SIH's distance sensor range: the land detector looks no higher


@dataclass
class LandDetector:
    """PX4's multicopter land detector on the controller's thrust setpoint and the motion."""

    landed: bool = True
    maybe_landed: bool = True
    ground_contact: bool = True
    _gc_since: float | None = None
    _ml_since: float | None = None
    _ld_since: float | None = None
    # The last update found it armed above the distance sensor's range: the six above are at
    # their in-air values, which another such update leaves as they are (Vehicle.tick skips it).
    aloft: bool = False

    def unchanged_by(self, s: QuadState, armed: bool) -> bool:
        """An update with `s` would leave every field as it is: aloft before and after."""
        return self.aloft and armed and not -s.pos_ned_m[2] < GROUND_SENSOR_M

    def update(self, t_s: float, s: QuadState, qp: QuadParams, params: Mapping[str, float],
               armed: bool, vz_sp: float = math.nan) -> None:  # fmt: skip
        """`vz_sp`: the vertical velocity the mode asks for (PX4's trajectory setpoint vz,
        NaN when it gives none, e.g. a position-only offboard setpoint)."""
        if not armed:
            self.landed = self.maybe_landed = self.ground_contact = s.on_ground
            self._gc_since = self._ml_since = self._ld_since = None
            self.aloft = False
            return
        # SIH's distance sensor sees the ground within 1 m: above it (most of a flight) no
        # ground contact, so none of the three holds and nothing else need be looked at.
        self.aloft = not -s.pos_ned_m[2] < GROUND_SENSOR_M
        if self.aloft:
            self.landed = self.maybe_landed = self.ground_contact = False
            self._gc_since = self._ml_since = self._ld_since = None
            return
        hold = params["LNDMC_TRIG_TIME"] / 3.0
        hover, tmin = qp.derived.hover, qp.mpc_thr_min
        thr = s.thrust_sp_frac
        vn, ve, vd = s.vel_ned_m_s
        vertical = abs(vd) > params["LNDMC_Z_VEL_MAX"]
        horizontal = math.hypot(vn, ve) > params["LNDMC_XY_VEL_MAX"]
        # PX4: "low throttle" is 30 % of the range from MPC_THR_MIN to hover, 60 % with the
        # hover thrust estimator; descending at 90 % of MPC_LAND_SPEED without moving is
        # "hit ground".
        share = 0.6 if qp.mpc_use_hte else 0.3
        low_thrust = thr <= tmin + (hover - tmin) * share
        land_speed = max(params["MPC_LAND_SPEED"], 0.1)
        in_descend = math.isfinite(vz_sp) and vz_sp >= 0.9 * land_speed
        gc = not vertical and not horizontal and (low_thrust or in_descend)
        ox, oy, oz = s.omega_frd_rad_s
        w = abs(ox)  # max(|ω|) as max() takes it, first of equals (and of NaNs) kept
        w = abs(oy) if abs(oy) > w else w
        w = abs(oz) if abs(oz) > w else w
        rotating = w > math.radians(params["LNDMC_ROT_MAX"])
        minimal = low_thrust
        self.ground_contact, self._gc_since = self._held(
            gc, self.ground_contact, t_s, self._gc_since, hold
        )
        ml = self.ground_contact and minimal and not rotating
        self.maybe_landed, self._ml_since = self._held(
            ml, self.maybe_landed, t_s, self._ml_since, hold
        )
        self.landed, self._ld_since = self._held(
            self.maybe_landed, self.landed, t_s, self._ld_since, hold
        )

    @staticmethod
    def _held(cond: bool, now: bool, t_s: float, since: float | None, hold_s: float):
        """True once `cond` has held for `hold_s`; False as soon as it fails."""
        if not cond:
            return False, None
        if now:
            return True, since
        since = t_s if since is None else since
        return t_s - since >= hold_s, since
