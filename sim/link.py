"""MAVLink 2 endpoint of one simulated vehicle: two UDP links like PX4 SITL instance k.

Each link owns a socket bound on the bind address (ephemeral port), a default remote
(offboard link: offboard_base + k; ground-station link: gcs_port), its own sequence numbers
(counting up by one per message, mod 256, as on PX4) and stream rates, and it replies to
whichever address last sent it a CRC-valid, known MAVLink message. Anything else is counted
(`counters["rx_garbage"]`) and dropped, and never moves the link; nothing a peer sends can
raise out of `receive`. A datagram that is one plain frame of the setpoint streams or a
HEARTBEAT (nearly all that comes in) is read by `sim.link_frames.Unframer`, the rest by
pymavlink's parser; both check it alike. The protocol parts live in their own modules,
mixed in here: telemetry streams (`sim.link_streams`), commands and setpoints
(`sim.link_commands`), parameters (`sim.link_params`), missions (`sim.link_mission`).
"""

from __future__ import annotations

import math
import random
import socket
from collections import Counter, deque
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav

from protocol.frames import Geodetic
from sim import link_commands, link_mission, link_params
from sim.link_commands import Commands
from sim.link_frames import Unframer, assemble
from sim.link_mission import Mission
from sim.link_params import Params, decode_param, encode_param
from sim.link_streams import (
    FRAMERS,
    GCS_DEFAULT_HZ,
    GCS_RATES_HZ,
    OFFBOARD_DEFAULT_HZ,
    OFFBOARD_RATES_HZ,
    STREAMS,
    Streams,
)
from sim.model import Setpoint
from sim.vehicle import Vehicle

_UNFRAMER = Unframer(("HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED",
                      "SET_POSITION_TARGET_GLOBAL_INT"))  # fmt: skip


def _valid(msg) -> bool:
    """A message whose CRC pymavlink could check: a known id (the CRC needs the message's
    CRC_EXTRA, so an "UNKNOWN_<id>" is unverified) and not BAD_DATA."""
    return (
        not isinstance(msg, mav.MAVLink_bad_data)
        and msg.get_msgId() in mav.mavlink_map
        and msg.get_type() != "BAD_DATA"
    )


@dataclass
class Link:
    name: str
    sock: socket.socket
    remote: tuple[str, int]
    rates_hz: dict[str, float]
    encoder: mav.MAVLink = field(init=False)
    parser: mav.MAVLink = field(init=False)
    next_due: dict[str, float] = field(default_factory=dict)
    param_queue: deque[int] = field(default_factory=deque)  # indices of a requested list
    defaults_hz: dict[str, float] = field(default_factory=dict)  # interval 0; {}: rates_hz
    # The streams with a rate, in rates_hz's order, with their period and header tail
    # (None: list them again), and a time before which none of them is due: most ticks
    # send nothing on a link (send_due).
    streaming: list[tuple[str, float, bytes]] | None = field(default=None, init=False, repr=False)
    wake_s: float = field(default=-math.inf, init=False, repr=False)

    def __post_init__(self) -> None:
        self.defaults_hz = dict(self.defaults_hz or self.rates_hz)
        self.next_due = {name: 0.0 for name in self.rates_hz}

    def set_rate(self, name: str, hz: float, t_s: float) -> None:
        """Stream `name` at `hz` (0: stopped) from `t_s` on (its next message is due then)."""
        self.rates_hz[name] = hz
        self.next_due[name] = t_s
        self.streaming, self.wake_s = None, -math.inf

    def bind_codec(self, sysid: int) -> None:
        self.streaming = None  # its header tails hold the system id
        self.encoder = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.robust_parsing = True


class Endpoint(Streams, Commands, Params, Mission):
    """MAVLink for one vehicle. `receive` on a datagram, `send_due` every tick."""

    def __init__(
        self,
        vehicle: Vehicle,
        home: Geodetic,
        links: list[Link],
        seed: int = 0,
    ) -> None:
        self.vehicle = vehicle
        self.home = home
        self.links = links
        for link in links:
            link.bind_codec(vehicle.sysid)
        self.counters: Counter[str] = Counter()
        self.outage_until_s = -math.inf
        self.gps_noise_m = 0.0
        self._rng = random.Random(seed * 1000 + vehicle.sysid)
        self._noise = (0.0, 0.0, 0.0)
        self._t_s = 0.0
        self._mission_init()
        self._bind_streams()

    # --- output -----------------------------------------------------------------------

    def _send(self, link: Link, msg: mav.MAVLink_message) -> None:
        enc = link.encoder
        if self._t_s < self.outage_until_s:  # lost on the way: a gap the receiver can count
            enc.seq = (enc.seq + 1) % 256
            return
        self._send_frame(link, msg.pack(enc))

    def _send_frame(self, link: Link, data: bytes) -> None:
        """`data`, packed with the link's current sequence number, which then counts on."""
        enc = link.encoder
        enc.seq = (enc.seq + 1) % 256  # one per message on each link, as PX4 counts
        try:
            link.sock.sendto(data, link.remote)
            self.counters["tx"] += 1
        except OSError:
            self.counters["tx_errors"] += 1

    def _send_all(self, msg_factory) -> None:
        for link in self.links:
            self._send(link, msg_factory(link.encoder))

    def send_due(self, t_s: float) -> None:
        """Send what is due at time `t_s`: STATUSTEXT, then the streams. The HEARTBEAT is a
        stream like any other (1 Hz): PX4 never sends an extra one on a change."""
        self._t_s = t_s
        self._stream_payloads.clear()  # a new tick: the values have moved on
        v = self.vehicle
        if self.gps_noise_m > 0.0:
            g = self._rng.gauss
            self._noise = (g(0, self.gps_noise_m), g(0, self.gps_noise_m), g(0, self.gps_noise_m))
        else:
            self._noise = (0.0, 0.0, 0.0)
        while v.status:
            st = v.status.popleft()
            text = st.text.encode()[:50]
            self._send_all(lambda enc, st=st, text=text: enc.statustext_encode(st.severity, text))
        self.send_mission_events()
        for link in self.links:  # send_params and mission_tick: only with work to do
            if link.param_queue:
                self.send_params(link)
            if self._uploads:
                self.mission_tick(link, t_s)
            if t_s >= link.wake_s:
                link.wake_s = self._send_streams(link, t_s)

    def _send_streams(self, link: Link, t_s: float) -> float:
        """The link's streams due at `t_s`, in rates_hz's order; gives when the next is due.
        Each is one datagram, as PX4 sends it; the sequence number and the counters are kept
        in locals for the call (`_send_frame` does the same per message)."""
        streaming = link.streaming
        if streaming is None:
            enc = link.encoder
            streaming = link.streaming = [
                (n, 1.0 / r, FRAMERS[n].tail(enc.srcSystem, enc.srcComponent))
                for n, r in link.rates_hz.items() if r > 0.0
            ]  # fmt: skip
        due, enc = link.next_due, link.encoder
        lost = t_s < self.outage_until_s
        seq = enc.seq
        sent = 0
        wake = math.inf
        for name, period, tail in streaming:
            t_due = due[name]
            if t_s >= t_due:
                t_due = t_due + period
                if t_due < t_s:
                    t_due = t_s
                due[name] = t_due
                if not lost:
                    n, body, body_extra = self._stream_parts(name)
                    try:
                        link.sock.sendto(assemble(seq, tail, n, body, body_extra), link.remote)
                        sent += 1
                    except OSError:
                        if sent:  # the counters' keys and order as one by one
                            self.counters["tx"] += sent
                        sent = 0
                        self.counters["tx_errors"] += 1
                seq = (seq + 1) % 256
            if t_due < wake:
                wake = t_due
        enc.seq = seq
        if sent:
            self.counters["tx"] += sent
        return wake

    # --- input ------------------------------------------------------------------------

    def receive(self, link: Link, data: bytes, addr: tuple[str, int], t_s: float) -> None:
        """One datagram from `addr` on `link`. Never raises."""
        self._t_s = t_s
        if t_s < self.outage_until_s:
            self.counters["rx_dropped_outage"] += 1
            return
        one = _UNFRAMER.decode(data)
        if one is not None:
            self._take(link, one, addr, t_s)
            return
        parser = link.parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a peer's bytes must never stop the simulator
            msgs = None
        if msgs is None or parser.buf_len() > 0:
            # A torn frame must not swallow the next datagram.
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mav.HEADER_LEN_V1 + 2
            parser.have_prefix_error = False
            self.counters["rx_garbage"] += 1
            msgs = msgs or []
        for msg in msgs:
            if not _valid(msg):
                self.counters["rx_garbage"] += 1
                continue
            self._take(link, msg, addr, t_s)

    def _take(self, link: Link, msg, addr: tuple[str, int], t_s: float) -> None:
        """A CRC-valid message of a known id."""
        if link.remote != addr:
            link.remote = addr  # reply to whoever spoke valid MAVLink last
            self.counters["remote_changes"] += 1
        self.counters["rx"] += 1
        try:
            self._dispatch(link, msg, t_s)
        except Exception:  # noqa: BLE001 - a malformed but CRC-valid message
            self.counters["rx_errors"] += 1

    def _for_us(self, msg) -> bool:
        ok = getattr(msg, "target_system", 0) in (0, self.vehicle.sysid) and getattr(
            msg, "target_component", 0
        ) in (0, 1)
        if not ok:
            self.counters["rx_foreign"] += 1
        return ok

    def _dispatch(self, link: Link, msg, t_s: float) -> None:
        kind = msg.get_type()
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.counters["rx_ignored"] += 1
            return
        handler(self, link, msg, t_s)

    def _ack(self, link: Link, msg, command: int, result: int) -> None:
        self.counters[f"ack_{result}"] += 1
        self._send(
            link,
            link.encoder.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
        )


_HANDLERS = link_commands.HANDLERS | link_params.HANDLERS | link_mission.HANDLERS

__all__ = [
    "Endpoint", "Link", "OFFBOARD_RATES_HZ", "GCS_RATES_HZ", "OFFBOARD_DEFAULT_HZ",
    "GCS_DEFAULT_HZ", "STREAMS", "Setpoint",
    "decode_param", "encode_param",
]  # fmt: skip
