"""Before anything arms: listen to each autopilot's HOME_POSITION and compare it with the home
the mission's layout (`protocol.homes`) gives that vehicle.

`cpf fleet` binds, for a moment, the very UDP port its agent will listen on (PX4 SITL instance
k and the bundled simulator send MAVLink to 127.0.0.1:base+k on their own, and both stream
HOME_POSITION at 0.5 Hz), reads the first HOME_POSITION of each vehicle, and closes the port
again before the agents start (with `--sim`, bound before the simulator starts:
`HomeListeners`, so that the home it sends at its first tick is heard). It sends nothing, so it
cannot disturb an autopilot's link.
A home farther than the tolerance from the layout's (horizontal distance; altitude is not
checked: PX4 measures it with its baro/GPS fusion, and the agent takes every height from the
home it reports) refuses the flight with one line naming the vehicle, both homes and the
distance, as soon as it is seen.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from functools import partial

from protocol.errors import CpfError
from protocol.frames import Geodetic
from protocol.homes import format_home, home_error_m, px4_env

HOME_POSITION_ID = 242
HEARTBEAT_ID = 0


class HomeMismatch(CpfError):
    """An autopilot reports a home that is not the one the mission's layout gives it."""


@dataclass
class Heard:
    """What one vehicle's port received so far."""

    port: int
    datagrams: int = 0
    garbage: int = 0  # datagrams with no valid MAVLink message in them: counted and dropped
    sysid: int | None = None
    home: Geodetic | None = None


class _Listener(asyncio.DatagramProtocol):
    def __init__(self, heard: Heard, on_home) -> None:
        from pymavlink.dialects.v20 import common as mav

        self.heard = heard
        self.on_home = on_home
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True

    def datagram_received(self, data: bytes, addr) -> None:
        self.heard.datagrams += 1
        try:
            messages = self.parser.parse_buffer(data) or []
        except Exception:  # a malformed datagram is counted and dropped, never raised
            messages = []
        valid = [m for m in messages if not m.get_type().startswith(("BAD_DATA", "UNKNOWN"))]
        if not valid:
            self.heard.garbage += 1
        for msg in valid:
            msg_id = msg.get_msgId()
            if msg_id == HEARTBEAT_ID and self.heard.sysid is None:
                self.heard.sysid = msg.get_srcSystem()
            elif msg_id == HOME_POSITION_ID and self.heard.home is None:
                self.heard.sysid = msg.get_srcSystem()
                self.heard.home = Geodetic(msg.latitude / 1e7, msg.longitude / 1e7,
                                           msg.altitude / 1000.0)  # fmt: skip
                self.on_home()


def mismatch(vid: int, heard: Heard, expected: Geodetic, tolerance_m: float, where: str) -> str:
    """The refusal line for vehicle `vid`, or "" if its reported home is within tolerance."""
    assert heard.home is not None
    horizontal_m, _ = home_error_m(heard.home, expected)
    if horizontal_m <= tolerance_m:
        return ""
    return (
        f"vehicle {vid} ({where}, UDP {heard.port}) reports home {format_home(heard.home)} but "
        f"the mission puts it at {format_home(expected)}: {horizontal_m:.1f} m apart "
        f"(tolerance {tolerance_m:g} m); start it with {px4_env(expected)} "
        "(`cpf fleet MISSION --print-homes` lists every vehicle's)"
    )


class HomeListeners:
    """One UDP listener per vehicle port, bound by `bind` and closed by `close`. `cpf fleet
    --sim` binds them before it starts the simulator, so the HOME_POSITION the simulator sends
    at its first tick is heard rather than lost on a port not yet bound (the next one comes
    2 s later: HOME_POSITION streams at 0.5 Hz)."""

    def __init__(self, ports: dict[int, int], host: str = "127.0.0.1") -> None:
        try:
            import pymavlink.dialects.v20.common  # noqa: F401  (the parser of every listener)
        except ModuleNotFoundError:
            raise CpfError(
                "reading the autopilots' HOME_POSITION needs pymavlink: pip install 'cpf[sim]'"
            ) from None
        self.ports, self.host = dict(ports), host
        self.heard = {vid: Heard(port) for vid, port in ports.items()}
        self.changed = asyncio.Event()
        self._transports: list[asyncio.BaseTransport] = []

    async def bind(self) -> None:
        """Listen on every port; CpfError naming the vehicle if one cannot be bound."""
        loop = asyncio.get_running_loop()
        for vid, port in self.ports.items():
            try:
                transport, _ = await loop.create_datagram_endpoint(
                    partial(_Listener, self.heard[vid], self.changed.set),
                    local_addr=(self.host, port),
                )
            except OSError as exc:
                self.close()
                raise CpfError(
                    f"vehicle {vid}: cannot listen on UDP {self.host}:{port} ({exc.strerror}); "
                    "is an agent or another MAVLink program already connected to that autopilot?"
                ) from None
            self._transports.append(transport)

    async def homes(
        self,
        expected: dict[int, Geodetic],
        tolerance_m: float,
        timeout_s: float,
        where: dict[int, str],
        stop: asyncio.Event | None = None,
        failed=lambda: None,
    ) -> dict[int, Heard]:
        """`check_homes`'s answer over the bound listeners (which stay open: `close`)."""
        heard = self.heard
        deadline = time.monotonic() + timeout_s
        while True:
            for vid, h in heard.items():
                if h.home is not None and (line := mismatch(
                        vid, h, expected[vid], tolerance_m, where[vid])):  # fmt: skip
                    raise HomeMismatch(line)
            if all(h.home is not None for h in heard.values()):
                return heard
            if stop is not None and stop.is_set():
                raise CpfError("interrupted while checking the autopilots' homes")
            if why := failed():
                raise CpfError(f"while checking the autopilots' homes: {why}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise CpfError(_silent(heard, where, timeout_s))
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), min(left, 0.2))
            except TimeoutError:
                pass

    def hold(self) -> None:
        """Stop reading, keep every port bound. `cpf fleet --sim` holds them for the whole
        flight: the simulator sends vehicle k's MAVLink to its port until vehicle k's agent
        speaks (as PX4 sends to 14540 + k), so a port let go could become another process's
        ephemeral port, such as an agent's MAVSDK socket. That MAVSDK would hear vehicle k,
        answer it, and the simulator would then reply to the wrong agent. Of 40 random
        ephemeral ports, one lands in a block of 40 among ~28,000 about one run in 18. It was
        seen: a 40-vehicle run lost vehicle 29's telemetry during takeoff."""
        for transport in self._transports:
            transport.pause_reading()  # type: ignore[attr-defined]

    def close(self) -> None:
        for transport in self._transports:
            transport.close()
        self._transports.clear()


async def check_homes(
    ports: dict[int, int],
    expected: dict[int, Geodetic],
    tolerance_m: float,
    timeout_s: float,
    where: dict[int, str],
    stop: asyncio.Event | None = None,
    host: str = "127.0.0.1",
    failed=lambda: None,
    listeners: HomeListeners | None = None,
    hold: bool = False,
) -> dict[int, Heard]:
    """Vehicle id → what its port heard, once every vehicle reported a home within
    `tolerance_m` of `expected`. HomeMismatch on the first one outside it; CpfError if a port
    cannot be bound, if `stop` is set, if `failed()` says why the autopilots are gone (e.g. the
    simulator process exited), or naming the silent vehicles after `timeout_s`. `listeners`:
    already bound on `ports` (`HomeListeners`); closed here, or with `hold` held
    (`HomeListeners.hold`) once the homes are checked, for the caller to close."""
    if listeners is None:
        listeners = HomeListeners(ports, host)
        await listeners.bind()
    elif listeners.ports != ports:
        listeners.close()
        raise CpfError(f"the home check listens on {listeners.ports}, not on {ports}")
    try:
        heard = await listeners.homes(expected, tolerance_m, timeout_s, where, stop, failed)
    except BaseException:
        listeners.close()
        raise
    if hold:
        listeners.hold()
    else:
        listeners.close()
    return heard


def _silent(heard: dict[int, Heard], where: dict[int, str], timeout_s: float) -> str:
    parts = []
    for vid, h in heard.items():
        if h.home is not None:
            continue
        if h.datagrams == h.garbage:
            parts.append(f"vehicle {vid} ({where[vid]}, UDP {h.port}): no MAVLink at all")
        else:
            parts.append(
                f"vehicle {vid} ({where[vid]}, UDP {h.port}): MAVLink but no HOME_POSITION "
                "(no position fix yet?)"
            )
    return f"no home reported within {timeout_s:g} s: " + "; ".join(parts)
