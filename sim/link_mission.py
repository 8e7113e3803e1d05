"""PX4's mission protocol for one simulated vehicle (as MavlinkMissionManager speaks it),
mixed into `sim.link.Endpoint`:

- upload: MISSION_COUNT → MISSION_REQUEST_INT for each seq in turn (re-sent after
  `RETRY_S` without an answer, given up after `TIMEOUT_S`) → MISSION_ITEM_INT (or the float
  MISSION_ITEM) → MISSION_ACK; a count of 0 clears; bad frames or too many items are refused
  in the MISSION_ACK;
- download: MISSION_REQUEST_LIST → MISSION_COUNT, MISSION_REQUEST_INT / MISSION_REQUEST →
  the stored item exactly as uploaded (current flag on the current item);
- MISSION_CLEAR_ALL, MISSION_SET_CURRENT (and MAV_CMD_DO_SET_MISSION_CURRENT /
  MAV_CMD_MISSION_START through the command module);
- while flying it: MISSION_CURRENT (1 Hz, and at once on a change) and MISSION_ITEM_REACHED.
Missions (type 0) are flown by `sim.auto` in MISSION mode; fence and rally lists are kept and
served back but do not act.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mav

from protocol.frames import Geodetic, geodetic_to_px4_local
from sim import auto
from sim.link_host import LinkHost
from sim.px4modes import M_MISSION
from sim.vehicle import MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, Mode

if TYPE_CHECKING:
    from sim.link import Link

RETRY_S = 0.25  # PX4 re-requests an item after this long (simulation time)
TIMEOUT_S = 5.0  # and gives the transfer up after this long without progress
MAX_ITEMS = 1000
_REL_FRAMES = (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
               mav.MAV_FRAME_GLOBAL_TERRAIN_ALT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)  # fmt: skip
_ABS_FRAMES = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT)
_FRAMES = (*_REL_FRAMES, *_ABS_FRAMES, mav.MAV_FRAME_MISSION)


@dataclass(frozen=True)
class RawItem:
    """A MISSION_ITEM_INT's fields as uploaded (lat/lon × 1e7), kept for download."""

    seq: int
    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass
class Upload:
    mission_type: int
    count: int
    peer: tuple[int, int]
    items: list[RawItem] = field(default_factory=list)
    last_t_s: float = 0.0
    progress_t_s: float = 0.0


def _raw(msg) -> RawItem:
    p = (msg.param1, msg.param2, msg.param3, msg.param4)
    if msg.get_type() == "MISSION_ITEM":  # float lat/lon in degrees
        lat, lon = (round(c * 1e7) if math.isfinite(c) else 0 for c in (msg.x, msg.y))
        return RawItem(msg.seq, msg.frame, msg.command, msg.autocontinue, p, lat, lon, msg.z)
    return RawItem(msg.seq, msg.frame, msg.command, msg.autocontinue, p, msg.x, msg.y, msg.z)


def _item_reached(seq: int, enc: Any) -> Any:
    return enc.mission_item_reached_encode(seq)


def _invalid(it: RawItem) -> int | None:
    """The MISSION_ACK error for an item outside the world, or None."""
    if it.frame == mav.MAV_FRAME_MISSION:
        return None
    if abs(it.x) > 900_000_000:
        return mav.MAV_MISSION_INVALID_PARAM5_X
    if abs(it.y) > 1_800_000_000:
        return mav.MAV_MISSION_INVALID_PARAM6_Y
    if math.isinf(it.z) or abs(it.z) > 100_000.0:
        return mav.MAV_MISSION_INVALID_PARAM7
    return None


class Mission(LinkHost):
    """Mission store and transfers; the vehicle's `auto` state flies type-0 missions."""

    def _mission_init(self) -> None:
        self._plans: dict[int, list[RawItem]] = {0: [], 1: [], 2: []}
        self._uploads: dict[str, Upload] = {}  # by link name
        self._sent_current: tuple[int, int, int] | None = None

    # --- upload ----------------------------------------------------------------------

    def _on_mission_count(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        mtype = msg.mission_type
        if mtype not in self._plans:
            self._mission_ack(link, msg, mav.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count > MAX_ITEMS:
            self._mission_ack(link, msg, mav.MAV_MISSION_NO_SPACE, mtype)
            return
        if msg.count == 0:
            self._store(mtype, [])
            self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED, mtype)
            return
        up = Upload(mtype, msg.count, (msg.get_srcSystem(), msg.get_srcComponent()))
        up.progress_t_s = t_s
        self._uploads[link.name] = up
        self._request_item(link, up, t_s)

    def _request_item(self, link: Link, up: Upload, t_s: float) -> None:
        up.last_t_s = t_s
        self._send(link, link.encoder.mission_request_int_encode(
            *up.peer, len(up.items), up.mission_type))  # fmt: skip

    def _on_mission_item(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        up = self._uploads.get(link.name)
        if up is None or msg.mission_type != up.mission_type:
            self.counters["mission_unexpected"] += 1
            return
        if msg.seq != len(up.items):  # a repeat or out of order: ask again for the one due
            self._request_item(link, up, t_s)
            return
        if msg.frame not in _FRAMES:
            del self._uploads[link.name]
            self._mission_ack(link, msg, mav.MAV_MISSION_UNSUPPORTED_FRAME, up.mission_type)
            return
        item = _raw(msg)
        bad = _invalid(item)
        if bad is not None:  # PX4 refuses an item it could not fly, naming the field
            del self._uploads[link.name]
            self._mission_ack(link, msg, bad, up.mission_type)
            return
        up.items.append(item)
        up.progress_t_s = t_s
        if len(up.items) < up.count:
            self._request_item(link, up, t_s)
            return
        del self._uploads[link.name]
        self._store(up.mission_type, up.items)
        self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED, up.mission_type)

    def mission_tick(self, link: Link, t_s: float) -> None:
        """Re-request a missing item; give a stalled upload up (MISSION_ACK OPERATION_CANCELLED
        as PX4 does after its timeout)."""
        up = self._uploads.get(link.name)
        if up is None:
            return
        if t_s - up.progress_t_s > TIMEOUT_S:
            del self._uploads[link.name]
            self._send(link, link.encoder.mission_ack_encode(
                *up.peer, mav.MAV_MISSION_OPERATION_CANCELLED, up.mission_type))  # fmt: skip
        elif t_s - up.last_t_s > RETRY_S:
            self._request_item(link, up, t_s)

    def _store(self, mtype: int, items: list[RawItem]) -> None:
        self._plans[mtype] = list(items)
        if mtype == mav.MAV_MISSION_TYPE_MISSION:
            self.vehicle.auto.set_items(tuple(self._local(it) for it in items))
            if self.vehicle.mode == Mode.MISSION and not items:
                self.vehicle.request_mode(Mode.HOLD, self._t_s)

    def _local(self, it: RawItem) -> auto.Item:
        """A stored item in the vehicle's local NED frame (NaN where it gives no position)."""
        nan = math.nan
        pos = (nan, nan, nan)
        if it.frame in _REL_FRAMES or it.frame in _ABS_FRAMES:
            amsl = it.z + (self.home.alt_m if it.frame in _REL_FRAMES else 0.0)
            if (it.x, it.y) != (0, 0):
                local = geodetic_to_px4_local(Geodetic(it.x * 1e-7, it.y * 1e-7, amsl), self.home)
                pos = (float(local[0]), float(local[1]), float(local[2]))
            elif math.isfinite(amsl):
                pos = (nan, nan, self.home.alt_m - amsl)
        return auto.Item(it.seq, it.command, pos, it.params[0], it.params[1])

    # --- download, clear, current ----------------------------------------------------

    def _on_mission_request_list(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        items = self._plans.get(msg.mission_type)
        if items is None:
            self._mission_ack(link, msg, mav.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        self._send(link, link.encoder.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), len(items), msg.mission_type))  # fmt: skip

    def _on_mission_request(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        items = self._plans.get(msg.mission_type, [])
        if not 0 <= msg.seq < len(items):
            self._mission_ack(link, msg, mav.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        it = items[msg.seq]
        current = int(msg.mission_type == 0 and it.seq == self.vehicle.auto.current)
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "MISSION_REQUEST":
            out = link.encoder.mission_item_encode(
                *peer, it.seq, it.frame, it.command, current, it.autocontinue, *it.params,
                it.x * 1e-7, it.y * 1e-7, it.z, msg.mission_type)  # fmt: skip
        else:
            out = link.encoder.mission_item_int_encode(
                *peer, it.seq, it.frame, it.command, current, it.autocontinue, *it.params,
                it.x, it.y, it.z, msg.mission_type)  # fmt: skip
        self._send(link, out)

    def _on_mission_clear_all(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        kinds = list(self._plans) if msg.mission_type == mav.MAV_MISSION_TYPE_ALL else (
            [msg.mission_type] if msg.mission_type in self._plans else []
        )
        if not kinds:
            self._mission_ack(link, msg, mav.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        for kind in kinds:
            self._store(kind, [])
        self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _on_mission_set_current(self, link: Link, msg, t_s: float) -> None:
        if self._for_us(msg):
            self._set_current(msg.seq)

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self._plans[0]):
            return False
        self.vehicle.auto.set_current(seq)
        return True

    def _mission_command(self, link: Link, cmd: int, p: list[float], t_s: float) -> int:
        """DO_SET_MISSION_CURRENT (param1 seq) and MISSION_START (param1 first item)."""
        seq = int(p[0]) if math.isfinite(p[0]) and p[0] >= 0 else None
        if seq is not None and not self._set_current(seq):
            return MAV_RESULT_DENIED
        if cmd == mav.MAV_CMD_MISSION_START:
            return self.vehicle.request_mode(Mode.MISSION, t_s)
        return MAV_RESULT_ACCEPTED

    def _mission_ack(self, link: Link, msg, result: int, mtype: int) -> None:
        self.counters[f"mission_ack_{result}"] += 1
        self._send(link, link.encoder.mission_ack_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), result, mtype))  # fmt: skip

    # --- progress --------------------------------------------------------------------

    def _mission_current(self, enc: Any) -> Any:
        return enc.mission_current_encode(*self._v_mission_current())

    def _v_mission_current(self) -> tuple[Any, ...]:
        a, v = self.vehicle.auto, self.vehicle
        total = len(self._plans[0])
        if not total:
            state = mav.MISSION_STATE_NO_MISSION
        elif a.finished:
            state = mav.MISSION_STATE_COMPLETE
        elif v.mode == Mode.MISSION:
            state = mav.MISSION_STATE_ACTIVE
        else:
            state = mav.MISSION_STATE_NOT_STARTED if a.current == 0 else (
                mav.MISSION_STATE_PAUSED
            )
        mode = int(v.mode == Mode.MISSION)
        return (a.current, total if total else 0xFFFF, state, mode)

    def send_mission_events(self) -> None:
        """MISSION_ITEM_REACHED for each item reached, MISSION_CURRENT on any change."""
        a = self.vehicle.auto
        while a.reached:
            seq = a.reached.popleft()
            self._send_all(partial(_item_reached, seq))
        now = (a.current, int(a.finished), int(self.vehicle.mode == M_MISSION))
        if now != self._sent_current:
            self._sent_current = now
            self._send_all(self._mission_current)


HANDLERS = {
    "MISSION_COUNT": Mission._on_mission_count,
    "MISSION_ITEM_INT": Mission._on_mission_item,
    "MISSION_ITEM": Mission._on_mission_item,
    "MISSION_REQUEST_LIST": Mission._on_mission_request_list,
    "MISSION_REQUEST_INT": Mission._on_mission_request,
    "MISSION_REQUEST": Mission._on_mission_request,
    "MISSION_CLEAR_ALL": Mission._on_mission_clear_all,
    "MISSION_SET_CURRENT": Mission._on_mission_set_current,
}
