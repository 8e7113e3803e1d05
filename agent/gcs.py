"""A ground station over MAVLink: what `cpf fleet` and `cpf mission land` use to land a vehicle
whose agent is gone, and to say from telemetry where each vehicle is.

One UDP socket speaks to any number of autopilots (PX4's ground-station link: PX4 SITL instance
k listens on UDP 18570+k and answers whoever spoke to it last; the bundled simulator's link
named "gcs" in `cpf sim --ready-json`), told apart by MAVLink system id. It speaks first to the
addresses it is given (`add`), or listens where the autopilots send (`udpin://`, e.g. PX4's
14550) and answers each from where it came. It sends no HEARTBEAT (it is not a GCS PX4 would
miss when it goes), only COMMAND_LONG: NAV_LAND, and SET_MESSAGE_INTERVAL (fire and forget,
on that link only) to ask each autopilot for what it reads and nothing else — when it first
speaks to it (`add`), and at its first HEARTBEAT unless it answered (one that came up late) —
and, on `close`, for PX4's default rate (interval 0) of every stream it changed, so a
QGroundControl sharing the link gets what PX4 gives it. PX4's default is its link mode's
table (streams_mode_normal), not the 50 Hz SITL's px4-rc.mavlink sets at boot. An autopilot
that refuses or never answers just keeps streaming PX4's defaults, which the pre-parse filter
(`may_hold_read_messages`) skips.

What it reads (`Seen`, per system id, stamped on the event loop's clock): HEARTBEAT (PX4's
custom mode and the armed flag, 1 Hz), EXTENDED_SYS_STATE (landed state), LOCAL_POSITION_NED
and GLOBAL_POSITION_INT (height above home), at `agent.gcsstreams.READ_RATES_HZ`. "Landed
and disarmed" is only ever what a HEARTBEAT and an EXTENDED_SYS_STATE newer than the LAND said
(`Seen.down_since`).

pymavlink comes with cpf[sim]; it is imported when a ground station is opened.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from agent.gcsstreams import DEFAULT_US, intervals, may_hold_read_messages, read_ids
from protocol.errors import ConfigError, CpfError

GCS_SYSTEM_ID = 254  # ours on the wire (QGroundControl is 255)
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER
ACK_WAIT_S = 1.0  # per try of a command
TRIES = 3
PX4_GCS_BASE_PORT = 18570  # PX4 SITL instance k: its ground-station link on UDP 18570 + k
UNDEFINED, ON_GROUND, IN_AIR, TAKEOFF, LANDING = range(5)  # MAV_LANDED_STATE
LANDED_NAMES = {UNDEFINED: "landed state unknown", ON_GROUND: "on the ground",
                IN_AIR: "in the air", TAKEOFF: "taking off", LANDING: "landing"}  # fmt: skip
# PX4's custom_mode: main mode << 16 | sub mode << 24 (px4_custom_mode.h)
_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
         7: "STABILIZED", 8: "RATTITUDE"}  # fmt: skip
_AUTO = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
         7: "RTGS", 8: "FOLLOW_TARGET", 9: "PRECLAND"}  # fmt: skip


def _mav() -> Any:
    try:
        from pymavlink.dialects.v20 import common
    except ImportError:
        raise ConfigError("the ground-station link needs pymavlink: pip install 'cpf[sim]'") \
            from None
    return common


def px4_mode(custom_mode: int) -> str:
    """PX4's mode name of a HEARTBEAT's custom_mode ("AUTO.LAND", "POSCTL", ...)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = _MAIN.get(main, f"mode {main}")
    if main == 4:
        return f"AUTO.{_AUTO.get(sub, sub)}"
    return name


def parse_url(url: str) -> tuple[str, str, int]:
    """`udp://HOST:PORT` (speak first to the autopilot there) or `udpin://HOST:PORT` (listen
    there for autopilots): (kind, host, port); ConfigError naming what to fix."""
    for scheme, kind in (("udp://", "to"), ("udpout://", "to"), ("udpin://", "in")):
        if url.startswith(scheme):
            host, _, port = url.removeprefix(scheme).rpartition(":")
            if host and port.isdigit() and 0 < int(port) < 65536:
                return kind, host, int(port)
            break
    raise ConfigError(f"--mavlink {url!r}: expected udp://HOST:PORT (the autopilot's "
                      "ground-station port, e.g. PX4 SITL udp://127.0.0.1:18570) or "
                      "udpin://HOST:PORT (where it sends, e.g. udpin://0.0.0.0:14550)")  # fmt: skip


@dataclass
class Seen:
    """What the ground station last heard from one autopilot; times on the loop's clock."""

    sysid: int
    addr: tuple[str, int] | None = None
    mode: str = "unknown"
    armed: bool | None = None
    heartbeat_s: float = -math.inf
    landed_state: int = 0
    landed_s: float = -math.inf
    pos_ned_m: tuple[float, float, float] | None = None
    height_m: float | None = None  # above home (GLOBAL_POSITION_INT.relative_alt)
    heard_s: float = -math.inf
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def down_since(self, t_s: float) -> bool:
        """Landed and disarmed per a HEARTBEAT and an EXTENDED_SYS_STATE both newer than t_s."""
        return (self.heartbeat_s > t_s and self.armed is False and self.landed_s > t_s
                and self.landed_state == ON_GROUND)  # fmt: skip

    def armed_in_air(self) -> bool:
        """Armed and, as last heard, in the air, taking off or landing (or, the landed state
        unknown, more than 1 m above home)."""
        flying = self.landed_state in (IN_AIR, TAKEOFF, LANDING) or (
            self.landed_state == UNDEFINED and (self.height_m or 0.0) > 1.0)
        return bool(self.armed) and flying

    def describe(self, now_s: float) -> str:
        """Where it is and in which mode, as telemetry said (and how long ago)."""
        if self.heard_s == -math.inf:
            return "no telemetry heard"
        where = LANDED_NAMES.get(self.landed_state, "landed state unknown")
        if self.height_m is not None:
            where += f" {self.height_m:.1f} m above home"
        if self.pos_ned_m is not None:
            n, e, _ = self.pos_ned_m
            where += f" at {n:.1f} m N {e:.1f} m E of its origin"
        armed = {True: "armed", False: "disarmed", None: "armed state unknown"}[self.armed]
        said = f"{where}, mode {self.mode}, {armed}"
        age = now_s - self.heard_s
        return f"nothing heard for {age:.0f} s; last: {said}" if age > 2 else said


class GroundStation(asyncio.DatagramProtocol):
    """One UDP socket, many autopilots (module docstring). `async with` opens and closes it."""

    def __init__(self, listen: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.mav = _mav()
        self._read_ids = read_ids(self.mav)
        self.listen = listen
        self.seen: dict[int, Seen] = {}
        self.transport: asyncio.DatagramTransport | None = None
        self._encoder = self.mav.MAVLink(None, srcSystem=GCS_SYSTEM_ID,
                                         srcComponent=GCS_COMPONENT_ID)  # fmt: skip
        self._acks: dict[tuple[int, int], asyncio.Future[int]] = {}
        self.dropped = 0  # datagrams that were no MAVLink (counted, never raised)
        self.arrived = asyncio.Event()  # a vehicle heard for the first time
        self._intervals = intervals(self.mav)
        self._asked: set[int] = set()  # system ids whose streams we changed (`close` restores)
        self._answered: set[int] = set()  # ... that acknowledged one of them (any result)

    async def __aenter__(self) -> GroundStation:
        loop = asyncio.get_running_loop()
        try:
            await loop.create_datagram_endpoint(lambda: self, local_addr=self.listen)
        except OSError as exc:
            raise ConfigError(f"cannot listen on UDP {self.listen[0]}:{self.listen[1]} for "
                              f"MAVLink ({exc.strerror})") from None  # fmt: skip
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Ask every autopilot we changed for PX4's default rates back (fire and forget,
        module docstring), then close the socket."""
        if self.transport is not None:
            for sysid in sorted(self._asked):
                addr = self.seen[sysid].addr
                if addr is not None:
                    self._ask(addr, sysid, restore=True)
            self._asked.clear()
            self.transport.close()
            self.transport = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    def add(self, sysid: int, addr: tuple[str, int]) -> Seen:
        """An autopilot we speak to first, at `addr` (`wake`)."""
        seen = self.seen.setdefault(sysid, Seen(sysid))
        seen.addr = addr
        self.wake(addr, sysid)
        return seen

    def wake(self, addr: tuple[str, int], sysid: int = 0) -> None:
        """Speak to the autopilot(s) at `addr` (PX4 and the simulator answer whoever spoke to
        them last), asking system `sysid` for what we read (`agent.gcsstreams`). With
        `sysid` 0 (whichever system is there) only EXTENDED_SYS_STATE at 2 Hz: PX4
        refuses an untargeted SET_MESSAGE_INTERVAL (MavlinkReceiver::evaluate_target_ok), but
        the link then speaks to us, and the first HEARTBEAT brings the targeted requests."""
        if sysid:
            self._ask(addr, sysid)
        elif self.transport is not None:
            mav = self.mav
            msg = self._encoder.command_long_encode(
                0, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 500_000, 0, 0, 0, 0, 0)  # fmt: skip
            self.transport.sendto(msg.pack(self._encoder), addr)

    def _ask(self, addr: tuple[str, int], sysid: int, restore: bool = False) -> None:
        """SET_MESSAGE_INTERVAL to `sysid` at `addr` for each of our streams (PX4's default
        rate if `restore`), one datagram each, no ACK awaited. param3 (PX4: the link's data
        rate if > 0) stays 0."""
        if self.transport is None:
            return
        if not restore:
            self._asked.add(sysid)
        enc, cmd = self._encoder, self.mav.MAV_CMD_SET_MESSAGE_INTERVAL
        for msg_id, interval_us in self._intervals:
            us = DEFAULT_US if restore else interval_us
            msg = enc.command_long_encode(sysid, 1, cmd, 0, msg_id, us, 0, 0, 0, 0, 0)
            self.transport.sendto(msg.pack(enc), addr)

    # --- receiving ----------------------------------------------------------------------

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        # A datagram is whole MAVLink packets: each parsed on its own, so junk in one cannot
        # swallow the next (and nobody's address costs us state).
        if not may_hold_read_messages(data, self._read_ids):
            return
        parser = self.mav.MAVLink(None)
        parser.robust_parsing = True
        try:
            messages = parser.parse_buffer(data) or []
        except Exception:  # malformed input is counted and dropped
            self.dropped += 1
            return
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                self.dropped += 1
            elif msg.get_srcComponent() == 1:  # the autopilot
                self._on_message(msg, addr)

    def _on_message(self, msg: Any, addr: tuple[str, int]) -> None:
        sysid = msg.get_srcSystem()
        seen = self.seen.get(sysid)
        if seen is None:
            seen = self.seen[sysid] = Seen(sysid)
            self.arrived.set()
        now = self.now()
        seen.addr, seen.heard_s = addr, now
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if seen.heartbeat_s == -math.inf and sysid not in self._answered:
                self._ask(addr, sysid)  # its first, and it was not up at `add` (or not asked)
            seen.heartbeat_s = now
            seen.armed = bool(msg.base_mode & self.mav.MAV_MODE_FLAG_SAFETY_ARMED)
            seen.mode = px4_mode(msg.custom_mode)
        elif kind == "EXTENDED_SYS_STATE":
            seen.landed_state, seen.landed_s = int(msg.landed_state), now
        elif kind == "LOCAL_POSITION_NED":
            seen.pos_ned_m = (float(msg.x), float(msg.y), float(msg.z))
        elif kind == "GLOBAL_POSITION_INT":
            seen.height_m = msg.relative_alt / 1000.0
        elif kind == "COMMAND_ACK":
            if msg.command == self.mav.MAV_CMD_SET_MESSAGE_INTERVAL and sysid in self._asked:
                self._answered.add(sysid)  # our targeted requests reached it
            waiter = self._acks.get((sysid, int(msg.command)))
            if waiter is not None and not waiter.done():
                waiter.set_result(int(msg.result))
        seen.changed.set()

    # --- commands -----------------------------------------------------------------------

    def _send(self, seen: Seen, msg: Any) -> None:
        if self.transport is not None and seen.addr is not None:
            self.transport.sendto(msg.pack(self._encoder), seen.addr)

    async def command(self, sysid: int, command: int, *params: float) -> int:
        """COMMAND_LONG to `sysid`, tried TRIES times ACK_WAIT_S apart: its MAV_RESULT;
        CpfError if never acknowledged (its line names the command; the caller names the
        vehicle, as `land_and_follow`'s callers do)."""
        seen = self.seen.get(sysid)
        if seen is None or seen.addr is None:
            raise CpfError("nothing heard from it on the MAVLink link")
        p = [*params, *([0.0] * 7)][:7]
        for attempt in range(TRIES):
            waiter: asyncio.Future[int] = asyncio.get_running_loop().create_future()
            self._acks[(sysid, command)] = waiter
            self._send(seen, self._encoder.command_long_encode(sysid, 1, command, attempt, *p))
            try:
                return await asyncio.wait_for(waiter, ACK_WAIT_S)
            except TimeoutError:
                continue
            finally:
                self._acks.pop((sysid, command), None)
        raise CpfError(f"{self._name(command)} not acknowledged "
                       f"({TRIES} tries, {TRIES * ACK_WAIT_S:g} s)")  # fmt: skip

    async def land(self, sysid: int) -> float:
        """NAV_LAND (land where it is), accepted: the loop time it was sent; CpfError (one
        line) if refused or never acknowledged."""
        sent_s = self.now()
        result = await self.command(sysid, self.mav.MAV_CMD_NAV_LAND, *([math.nan] * 7))
        if result not in (self.mav.MAV_RESULT_ACCEPTED, self.mav.MAV_RESULT_IN_PROGRESS):
            raise CpfError(f"LAND refused ({self._name(result, 'MAV_RESULT')})")
        return sent_s

    def _name(self, value: int, enum: str = "MAV_CMD") -> str:
        """MAVLink's name of `value` in `enum`, else the number; a command without its
        MAV_CMD_ (and NAV_) prefix: LAND for MAV_CMD_NAV_LAND."""
        entry = self.mav.enums[enum].get(value)
        if entry is None:
            return str(value)
        return entry.name.removeprefix("MAV_CMD_").removeprefix("NAV_") if enum == "MAV_CMD" \
            else entry.name  # fmt: skip

    async def wait_heard(self, sysid: int, timeout_s: float) -> bool:
        """Until something was heard from `sysid` (True), at most `timeout_s` (False)."""
        return await self._wait(sysid, lambda s: s.heard_s > -math.inf, timeout_s)

    async def wait_heartbeat(self, sysid: int, timeout_s: float) -> bool:
        """Until a HEARTBEAT and an EXTENDED_SYS_STATE were heard (True), at most `timeout_s`."""
        ok = lambda s: s.heartbeat_s > -math.inf and s.landed_s > -math.inf  # noqa: E731
        return await self._wait(sysid, ok, timeout_s)

    async def _wait(self, sysid: int, ok: Callable[[Seen], bool], timeout_s: float) -> bool:
        seen = self.seen.setdefault(sysid, Seen(sysid))
        try:
            async with asyncio.timeout(timeout_s):
                while not ok(seen):
                    seen.changed.clear()
                    await seen.changed.wait()
        except TimeoutError:
            return False
        return True

    async def follow(self, sysid: int, since_s: float, timeout_s: float,
                     progress: Callable[[Seen], None] | None = None,
                     every_s: float = 5.0) -> bool:  # fmt: skip
        """Until telemetry newer than `since_s` says landed and disarmed (True), at most
        `timeout_s` (False); `progress(seen)` about every `every_s` meanwhile."""
        seen = self.seen.setdefault(sysid, Seen(sysid))
        deadline = self.now() + timeout_s
        next_report = self.now() + every_s
        while not seen.down_since(since_s):
            left = min(deadline, next_report) - self.now()
            if self.now() >= deadline:
                return False
            seen.changed.clear()
            try:
                await asyncio.wait_for(seen.changed.wait(), max(left, 0.0))
            except TimeoutError:
                pass
            if progress is not None and self.now() >= next_report:
                next_report += every_s
                progress(seen)
        return True


async def land_and_follow(
    gcs: GroundStation, sysid: int, timeout_s: float,
    progress: Callable[[Seen], None] | None = None,
) -> tuple[bool, str]:  # fmt: skip
    """LAND `sysid`, follow it until landed and disarmed (bounded): (down, what telemetry
    showed, one line). Never raises CpfError: a refused LAND is part of the line."""
    seen = gcs.seen.setdefault(sysid, Seen(sysid))
    try:
        sent_s = await gcs.land(sysid)
    except CpfError as exc:
        if seen.down_since(gcs.now() - 3.0):
            return True, f"landed and disarmed per telemetry ({exc}, already down)"
        return False, f"{exc}; telemetry: {seen.describe(gcs.now())}"
    if await gcs.follow(sysid, sent_s, timeout_s, progress):
        return True, "landed and disarmed per telemetry"
    return False, (f"not seen landed and disarmed within {timeout_s:g} s of LAND; telemetry: "
                   f"{seen.describe(gcs.now())}")  # fmt: skip
