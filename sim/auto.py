"""Guidance for the PX4 auto modes a MAVLink client can start: MISSION, ORBIT and goto
(DO_REPOSITION in HOLD). Functions of the vehicle's state, the mission items and the time
→ a model Setpoint (NED, metres; NaN = "not given"). RTL is sim.navigator's, with PX4's
return altitude from sim.px4modes.rtl_return_alt_m.

`AutoState` is what the vehicle carries between ticks (the mission in its local frame, the
current item, what was reached, an orbit); `mission_setpoint` advances it and says when the
mission hands over to another mode. Semantics follow PX4's navigator where a user notices:
- an item is reached within its acceptance radius (param2, else NAV_ACC_RAD) horizontally and
  NAV_MC_ALT_RAD vertically, then held for its hold time (param1) before the next one;
- a mission started on the ground climbs first, vertically, to the first item's altitude (at
  least MIS_TAKEOFF_ALT); legs are flown at MPC_XY_CRUISE, or a DO_CHANGE_SPEED speed;
- NAV_LAND lands at the item in MISSION mode (the vehicle disarms after touchdown),
  NAV_RETURN_TO_LAUNCH hands over to RTL, NAV_LOITER_UNLIM stays; after the last item the
  vehicle holds there (`"hold"`);
- other DO_* items (camera, gimbal, ...) are passed at once.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from sim.model import Setpoint

NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME = 16, 17, 19
NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, NAV_DELAY = 20, 21, 22, 93
DO_CHANGE_SPEED = 178
_NAV = (NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF)

# PX4 defaults for the parameters used here, if the vehicle's table lacks one.
PX4_DEFAULTS = {
    "NAV_ACC_RAD": 2.0, "NAV_MC_ALT_RAD": 0.8, "MPC_XY_CRUISE": 5.0, "MPC_XY_P": 0.95,
    "MIS_TAKEOFF_ALT": 2.5, "MPC_LAND_SPEED": 0.7,
}  # fmt: skip
_NAN3 = (math.nan, math.nan, math.nan)


def param(params: dict[str, float], name: str) -> float:
    return float(params.get(name, PX4_DEFAULTS[name]))


@dataclass(frozen=True)
class Item:
    """One mission item in the vehicle's local NED frame (NaN: keep the current value)."""

    seq: int
    command: int
    pos_ned_m: tuple[float, float, float] = _NAN3
    param1: float = 0.0
    param2: float = 0.0


@dataclass(frozen=True)
class Orbit:
    center_ne_m: tuple[float, float]
    radius_m: float  # > 0 clockwise seen from above, < 0 counter-clockwise (as DO_ORBIT)
    speed_m_s: float
    down_m: float
    t0_s: float = 0.0  # when it began, and the bearing of the point on the circle then
    bearing0_rad: float = 0.0


@dataclass
class AutoState:
    items: tuple[Item, ...] = ()
    current: int = 0
    reached: deque[int] = field(default_factory=deque)  # seqs reached, for the endpoint
    finished: bool = False
    orbit: Orbit | None = None
    _arrived_t: float | None = None
    _climb_to_m: float | None = None  # down coordinate of the implicit takeoff
    _speed_m_s: float = math.nan
    _yaw_rad: float = 0.0
    _from_ne: tuple[float, float] | None = None  # where the current leg began (NaN fill)
    hold_ned_m: tuple[float, float, float] | None = None  # the last item's point: hold there

    def has_mission(self) -> bool:
        return any(it.command in _NAV for it in self.items)

    def set_items(self, items: tuple[Item, ...]) -> None:
        self.items, self.finished = items, False
        self.set_current(0)

    def set_current(self, seq: int) -> None:
        self.current = max(0, min(seq, max(len(self.items) - 1, 0)))
        self._arrived_t, self.finished = None, False

    def start(self, pos_ned_m, yaw_rad: float, on_ground: bool, params) -> None:
        """Entering MISSION: restart a finished mission; climb first when on the ground."""
        if self.finished:
            self.set_current(0)
        self._arrived_t, self._speed_m_s, self._yaw_rad = None, math.nan, yaw_rad
        self._from_ne = (pos_ned_m[0], pos_ned_m[1])
        self._climb_to_m = None
        if on_ground:
            nav = [it for it in self.items[self.current :] if it.command in _NAV]
            first_down = nav[0].pos_ned_m[2] if nav else math.nan
            floor = -param(params, "MIS_TAKEOFF_ALT")
            self._climb_to_m = min(first_down, floor) if math.isfinite(first_down) else floor


def approach(pos_ned_m, target_ned_m, speed_m_s: float, xy_p: float, yaw_rad: float) -> Setpoint:
    """Fly straight at `target` at up to `speed`, slowing as PX4's position loop does
    (velocity = MPC_XY_P × distance) and ending on a position setpoint."""
    tx, ty, tz = target_ned_m
    dx, dy = tx - pos_ned_m[0], ty - pos_ned_m[1]
    d = math.hypot(dx, dy)
    if d < 0.5:
        return Setpoint((tx, ty, tz), yaw_rad=yaw_rad)
    v = min(speed_m_s, xy_p * d)
    return Setpoint((math.nan, math.nan, tz), (v * dx / d, v * dy / d, math.nan), yaw_rad=yaw_rad)


def goto_setpoint(pos_ned_m, hold_ned_m, yaw_rad: float, params) -> Setpoint | None:
    """HOLD with a far hold point (after DO_REPOSITION): PX4 flies there at MPC_XY_CRUISE
    instead of at full tilt. None when the point is within NAV_ACC_RAD (plain HOLD)."""
    if math.hypot(hold_ned_m[0] - pos_ned_m[0], hold_ned_m[1] - pos_ned_m[1]) <= param(
        params, "NAV_ACC_RAD"
    ):
        return None
    return approach(pos_ned_m, hold_ned_m, param(params, "MPC_XY_CRUISE"),
                    param(params, "MPC_XY_P"), yaw_rad)  # fmt: skip


def orbit_setpoint(pos_ned_m, orbit: Orbit, t_s: float) -> Setpoint:
    """A point running round the circle at the orbit speed from where the orbit began, with
    its velocity and centripetal acceleration fed forward, nose to the centre (PX4's default
    yaw behaviour): the position loop makes up what drag costs, so the orbit is flown at the
    speed asked."""
    cn, ce = orbit.center_ne_m
    r = abs(orbit.radius_m)
    sense = 1.0 if orbit.radius_m > 0 else -1.0  # clockwise = increasing bearing (NED)
    v = orbit.speed_m_s
    bearing = orbit.bearing0_rad + sense * v / r * (t_s - orbit.t0_s)
    cb, sb = math.cos(bearing), math.sin(bearing)
    yaw = math.atan2(ce - pos_ned_m[1], cn - pos_ned_m[0])
    return Setpoint(
        (cn + r * cb, ce + r * sb, orbit.down_m),
        (-sense * v * sb, sense * v * cb, 0.0),
        (-v * v / r * cb, -v * v / r * sb, 0.0),
        yaw_rad=yaw,
    )


def mission_setpoint(st: AutoState, pos_ned_m, on_ground: bool, t_s: float,
                     params) -> tuple[Setpoint, str]:  # fmt: skip
    """The setpoint for this tick and what the vehicle should do: "" (stay in MISSION),
    "rtl" (hand over to RTL), "hold" (mission finished: hold here, or stay landed)."""
    if st._climb_to_m is not None:  # implicit takeoff from the ground
        if pos_ned_m[2] > st._climb_to_m + param(params, "NAV_MC_ALT_RAD"):
            x, y = st._from_ne or (pos_ned_m[0], pos_ned_m[1])
            return Setpoint((x, y, st._climb_to_m), yaw_rad=st._yaw_rad), ""
        st._climb_to_m = None
    while st.current < len(st.items):
        it = st.items[st.current]
        if it.command not in _NAV and it.command not in (NAV_RETURN_TO_LAUNCH, NAV_DELAY):
            if it.command == DO_CHANGE_SPEED:
                st._speed_m_s = it.param2 if it.param2 > 0 else math.nan
            _reached(st, pos_ned_m)
            continue
        if it.command == NAV_RETURN_TO_LAUNCH:
            _reached(st, pos_ned_m)
            st.finished = True
            return Setpoint(pos_ned_m, yaw_rad=st._yaw_rad), "rtl"
        target = _fill(it.pos_ned_m, pos_ned_m, st._from_ne)
        st.hold_ned_m = target
        if it.command == NAV_DELAY:
            target = (*(st._from_ne or pos_ned_m[:2]), pos_ned_m[2])
        d_xy = math.hypot(target[0] - pos_ned_m[0], target[1] - pos_ned_m[1])
        if d_xy > 1.0:
            st._yaw_rad = math.atan2(target[1] - pos_ned_m[1], target[0] - pos_ned_m[0])
        accept = it.param2 if it.command == NAV_WAYPOINT and it.param2 > 0 else (
            param(params, "NAV_ACC_RAD")
        )
        if it.command == NAV_LAND and d_xy <= accept and on_ground and st._climb_to_m is None:
            _reached(st, pos_ned_m)  # touched down: the land item is done
            continue
        if it.command == NAV_LAND and d_xy <= accept:
            land = (target[0], target[1], math.nan)
            sp = Setpoint(land, (math.nan, math.nan, param(params, "MPC_LAND_SPEED")),
                          yaw_rad=st._yaw_rad)  # fmt: skip
            return sp, ""
        if it.command == NAV_LAND:
            target = (target[0], target[1], pos_ned_m[2])  # the descent begins over the item
        arrived = it.command == NAV_DELAY or (
            d_xy <= accept and abs(target[2] - pos_ned_m[2]) <= param(params, "NAV_MC_ALT_RAD")
        )
        if arrived and it.command != NAV_LOITER_UNLIM:
            if st._arrived_t is None:
                st._arrived_t = t_s
            hold = it.param1 if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME, NAV_DELAY) else 0
            if t_s - st._arrived_t >= max(0.0, hold):
                _reached(st, pos_ned_m)
                continue
        speed = st._speed_m_s if math.isfinite(st._speed_m_s) else param(params, "MPC_XY_CRUISE")
        return approach(pos_ned_m, target, speed, param(params, "MPC_XY_P"), st._yaw_rad), ""
    st.finished = True
    st.current = max(0, len(st.items) - 1)
    end = st.hold_ned_m or tuple(pos_ned_m)
    return Setpoint(end, yaw_rad=st._yaw_rad), "hold"


def _reached(st: AutoState, pos_ned_m) -> None:
    st.reached.append(st.items[st.current].seq)
    st.current += 1
    st._arrived_t = None
    st._from_ne = (pos_ned_m[0], pos_ned_m[1])


def _fill(target, pos_ned_m, from_ne) -> tuple[float, float, float]:
    """NaN coordinates of an item (e.g. a takeoff without a position) keep the current ones."""
    x, y = from_ne or (pos_ned_m[0], pos_ned_m[1])
    return (
        target[0] if math.isfinite(target[0]) else x,
        target[1] if math.isfinite(target[1]) else y,
        target[2] if math.isfinite(target[2]) else pos_ned_m[2],
    )

