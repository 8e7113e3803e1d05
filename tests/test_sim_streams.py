"""The simulator's telemetry streams are PX4 SITL's: what it sends unasked on each link, at
PX4's default rates, and what a client changes with SET_MESSAGE_INTERVAL (MAVSDK's
`set_rate_*`) or asks once with REQUEST_MESSAGE.

One endpoint in this process, its links on real loopback UDP sockets, stepped in simulation
time (so every rate is exact and nothing depends on the machine's load); the frames are
decoded by pymavlink as a client would.
"""

from __future__ import annotations

import errno
import math
import random
import socket
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as mav

from agent.netutil import LOOPBACK
from protocol.frames import Geodetic
from sim.link import (
    GCS_DEFAULT_HZ,
    GCS_RATES_HZ,
    OFFBOARD_DEFAULT_HZ,
    OFFBOARD_RATES_HZ,
    STREAMS,
    Endpoint,
    Link,
)
from sim.link_frames import framer
from sim.vehicle import Vehicle

pytestmark = pytest.mark.integration

DT_S = 0.004  # the physics step: send_due runs at least this often

# PX4's default streams of the two SITL links (mavlink_main.cpp configure_streams_to_default:
# streams_mode_onboard for the API/offboard link started with `-m onboard` by px4-rc.mavlink,
# streams_mode_normal plus px4-rc.mavlink's `mavlink stream -r 50` for the GCS link), with
# HEARTBEAT (every link) and MISSION_CURRENT (the mission manager). Whatever the simulator
# sends unasked must be among them, at no more than PX4's rate.
PX4_ONBOARD_DEFAULT_HZ = {
    "HEARTBEAT": 1, "MISSION_CURRENT": 1, "TIMESYNC": 10, "HIGHRES_IMU": 50,
    "LOCAL_POSITION_NED": 30, "ATTITUDE": 100, "ALTITUDE": 10, "ODOMETRY": 30,
    "ATTITUDE_QUATERNION": 50, "ATTITUDE_TARGET": 10, "BATTERY_STATUS": 0.5,
    "ESTIMATOR_STATUS": 1, "EXTENDED_SYS_STATE": 5, "GLOBAL_POSITION_INT": 50,
    "GPS_RAW_INT": 8, "HOME_POSITION": 0.5, "SYS_STATUS": 5, "VFR_HUD": 10, "PING": 1,
    "POSITION_TARGET_LOCAL_NED": 10, "POSITION_TARGET_GLOBAL_INT": 10, "SYSTEM_TIME": 1,
    "SCALED_PRESSURE": 1, "SERVO_OUTPUT_RAW": 10, "VIBRATION": 0.5, "WIND_COV": 10,
}  # fmt: skip
PX4_GCS_DEFAULT_HZ = {
    "HEARTBEAT": 1, "MISSION_CURRENT": 1, "ALTITUDE": 1, "ATTITUDE": 50,
    "ATTITUDE_QUATERNION": 50, "ATTITUDE_TARGET": 50, "BATTERY_STATUS": 0.5,
    "EXTENDED_SYS_STATE": 1, "GLOBAL_POSITION_INT": 50, "GPS_RAW_INT": 5,
    "HOME_POSITION": 0.5, "LOCAL_POSITION_NED": 50, "SYS_STATUS": 1, "VFR_HUD": 4,
    "POSITION_TARGET_LOCAL_NED": 50, "SCALED_PRESSURE": 1, "SERVO_OUTPUT_RAW": 50,
}  # fmt: skip


class Rig:
    """An endpoint with an offboard and a GCS link, each sending to its own client socket."""

    HOME = Geodetic(47.397742, 8.545594, 488.0)

    def __init__(self) -> None:
        self.socks: list[socket.socket] = []
        self.clients: dict[str, socket.socket] = {}
        links = []
        for name, rates, defaults in (("offboard", OFFBOARD_RATES_HZ, OFFBOARD_DEFAULT_HZ),
                                      ("gcs", GCS_RATES_HZ, GCS_DEFAULT_HZ)):  # as sim.fleet
            sim_sock, client = self._sock(), self._sock()
            self.clients[name] = client
            links.append(Link(name, sim_sock, client.getsockname(), dict(rates),
                              defaults_hz=dict(defaults)))  # fmt: skip
        self.ep = Endpoint(Vehicle(1), self.HOME, links)
        self.links = {link.name: link for link in links}
        self.mav = mav.MAVLink(None, srcSystem=245, srcComponent=190)
        self.parsers = {name: mav.MAVLink(None) for name in self.clients}
        self.t_s = 0.0
        self.seen: dict[str, list] = {name: [] for name in self.clients}

    def _sock(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, 0))
        s.setblocking(False)
        self.socks.append(s)
        return s

    def close(self) -> None:
        for s in self.socks:
            s.close()

    def _drain(self, decode: tuple[str, ...]) -> None:
        """Read every datagram the links sent; decode those of the links in `decode` into
        `seen` (the others' are read and dropped: nothing looks at them)."""
        for name, client in self.clients.items():
            while True:
                try:
                    data = client.recv(65535)
                except BlockingIOError:
                    break
                if name in decode:
                    msgs = self.parsers[name].parse_buffer(data) or []
                    self.seen[name] += [m for m in msgs if m.get_type() != "BAD_DATA"]

    def run(self, seconds: float, decode: tuple[str, ...] = ("offboard", "gcs")) -> None:
        for _ in range(int(round(seconds / DT_S))):
            self.ep.vehicle.tick(self.t_s, DT_S)
            self.t_s += DT_S
            self.ep.send_due(self.t_s)
            self._drain(decode)

    def counts(self, name: str, seconds: float) -> Counter[str]:
        """Messages of each type received on link `name` during the last `seconds`."""
        self.seen[name].clear()
        self.run(seconds, decode=(name,))
        return Counter(m.get_type() for m in self.seen[name])

    def command(self, link: str, cmd: int, *params: float) -> int:
        p = [*params] + [0.0] * (7 - len(params))
        msg = self.mav.command_long_encode(1, 1, cmd, 0, *p)
        self.seen[link].clear()
        addr = self.clients[link].getsockname()
        self.ep.receive(self.links[link], msg.pack(self.mav), addr, self.t_s)
        self._drain(decode=(link,))
        acks = [m for m in self.seen[link] if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1, f"one COMMAND_ACK for {cmd} expected, got {acks}"
        return int(acks[0].result)


@pytest.fixture
def rig():
    r = Rig()
    r.run(1.0, decode=())  # everything due at t = 0 has gone (each test counts afresh)
    yield r
    r.close()


@pytest.mark.parametrize(("link", "px4"), [("offboard", PX4_ONBOARD_DEFAULT_HZ),
                                           ("gcs", PX4_GCS_DEFAULT_HZ)])  # fmt: skip
def test_each_link_streams_what_px4_streams_by_default_at_its_rate(rig, link, px4):
    seconds = 20.0
    got = rig.counts(link, seconds)
    not_px4 = sorted(set(got) - set(px4))
    assert not_px4 == [], f"{link}: PX4 does not stream {not_px4} on this link by default"
    rates = {name: n / seconds for name, n in got.items()}
    for name, hz in rates.items():
        assert hz == pytest.approx(px4[name], rel=0.03, abs=0.06), name
    # and the simulated telemetry a client needs is all there (the agent: position, state)
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT",
            "HOME_POSITION", "SYS_STATUS", "ATTITUDE"} <= set(got)  # fmt: skip


def test_autopilot_version_is_not_streamed_only_answered(rig):
    got = rig.counts("offboard", 5.0)
    assert "AUTOPILOT_VERSION" not in got
    assert rig.command("offboard", mav.MAV_CMD_REQUEST_MESSAGE,
                       mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED  # fmt: skip
    assert [m.get_type() for m in rig.seen["offboard"]].count("AUTOPILOT_VERSION") == 1


def test_a_requested_interval_is_honoured_on_that_link_only(rig):
    local = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    # MAVSDK's set_rate_position_velocity_ned(50): interval 20000 us
    assert rig.command("offboard", mav.MAV_CMD_SET_MESSAGE_INTERVAL, local, 20000) == 0
    got = rig.counts("offboard", 10.0)
    assert got["LOCAL_POSITION_NED"] == pytest.approx(500, abs=2)
    gcs = rig.counts("gcs", 10.0)
    assert gcs["LOCAL_POSITION_NED"] == pytest.approx(500, abs=2)  # its own 50 Hz default
    assert got["ATTITUDE"] == pytest.approx(1000, abs=2)  # the others are untouched


def test_a_stream_turned_off_stops_and_interval_0_restores_px4s_default(rig):
    att = mav.MAVLINK_MSG_ID_ATTITUDE
    assert rig.command("offboard", mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1) == 0
    assert rig.counts("offboard", 5.0)["ATTITUDE"] == 0
    assert rig.counts("gcs", 1.0)["ATTITUDE"] == pytest.approx(50, abs=1)
    assert rig.command("offboard", mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0) == 0
    assert rig.counts("offboard", 5.0)["ATTITUDE"] == pytest.approx(500, abs=2)
    # and any other interval: 2 Hz
    assert rig.command("offboard", mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, 500_000) == 0
    assert rig.counts("offboard", 10.0)["ATTITUDE"] == pytest.approx(20, abs=1)


def test_interval_0_on_the_gcs_link_restores_px4s_normal_mode_rate_not_sitls_50_hz(rig):
    # PX4: interval 0 → configure_streams_to_default(name), the link mode's table
    # (streams_mode_normal), not the `mavlink stream -r 50` px4-rc.mavlink ran at boot. The
    # four streams are turned off and restored side by side (each by its own command), so
    # one window of each length counts all four.
    normal_hz = {"ATTITUDE": 15, "LOCAL_POSITION_NED": 1, "GLOBAL_POSITION_INT": 5,
                 "ATTITUDE_QUATERNION": 10}  # fmt: skip
    ids = {name: getattr(mav, f"MAVLINK_MSG_ID_{name}") for name in normal_hz}
    got = rig.counts("gcs", 2.0)
    for name in normal_hz:
        assert got[name] == pytest.approx(100, abs=1), name  # 50 Hz from boot
    for name, msg_id in ids.items():
        assert rig.command("gcs", mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == 0, name
    got = rig.counts("gcs", 2.0)
    assert {name: got[name] for name in normal_hz} == dict.fromkeys(normal_hz, 0)
    for name, msg_id in ids.items():
        assert rig.command("gcs", mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 0) == 0, name
    got = rig.counts("gcs", 10.0)
    for name, hz in normal_hz.items():
        assert got[name] == pytest.approx(10 * hz, abs=1), name


def test_every_stream_goes_out_in_the_first_tick():
    # A new link has sent nothing: each of its streams is due at once, as PX4 sends a stream
    # that has never been sent (and the per-link wake time starts before the first tick).
    r = Rig()
    try:
        r.run(DT_S)
        for link, rates in (("offboard", OFFBOARD_RATES_HZ), ("gcs", GCS_RATES_HZ)):
            got = {m.get_type() for m in r.seen[link]}
            assert got == {n for n, hz in rates.items() if hz > 0}, link
    finally:
        r.close()


def test_a_stream_asked_for_on_a_quiet_link_starts_with_the_next_tick(rig):
    # Every GCS stream off but HEARTBEAT (1 Hz, fixed): nothing else is due on the link for up
    # to a second. A stream asked for then goes out in the next tick, not with the link's next
    # heartbeat (PX4 sends a stream that has never been sent at once).
    for name in STREAMS:
        if name != "HEARTBEAT":
            msg_id = getattr(mav, f"MAVLINK_MSG_ID_{name}")
            assert rig.command("gcs", mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == 0, name
    assert set(rig.counts("gcs", 2.3)) == {"HEARTBEAT"}  # 0.3 s to the next one
    att = mav.MAVLINK_MSG_ID_ATTITUDE
    assert rig.command("gcs", mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000) == 0
    assert rig.counts("gcs", DT_S) == {"ATTITUDE": 1}
    assert rig.counts("gcs", 0.5)["ATTITUDE"] == pytest.approx(5, abs=1)  # 10 Hz from then on


def test_heartbeat_and_messages_without_a_stream_refuse_a_new_interval(rig):
    hb = mav.MAVLINK_MSG_ID_HEARTBEAT
    assert rig.command("offboard", mav.MAV_CMD_SET_MESSAGE_INTERVAL, hb, 100_000) == (
        mav.MAV_RESULT_FAILED
    )
    assert rig.command("offboard", mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == (
        mav.MAV_RESULT_FAILED
    )
    assert rig.counts("offboard", 10.0)["HEARTBEAT"] == pytest.approx(10, abs=1)  # 1 Hz


def test_request_message_sends_one_now_without_changing_the_stream(rig):
    home = mav.MAVLINK_MSG_ID_HOME_POSITION
    assert rig.command("offboard", mav.MAV_CMD_REQUEST_MESSAGE, home) == 0
    assert [m.get_type() for m in rig.seen["offboard"]].count("HOME_POSITION") == 1
    assert rig.counts("offboard", 10.0)["HOME_POSITION"] == pytest.approx(5, abs=1)  # 0.5 Hz


def test_frames_are_byte_for_byte_pymavlinks():
    """sim.link_frames packs the stream messages exactly as pymavlink's msg.pack does, for
    seeded random field values of every type (arrays, extensions, trailing zeros)."""
    rng = random.Random(20261215)
    enc = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    for name in (*STREAMS, "AUTOPILOT_VERSION"):
        cls = mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{name}")]
        f = framer(name)
        array_len = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        for k in range(50):
            zero = k % 5 == 0  # all-zero payloads: truncated to one byte
            values: list = []
            for fname, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
                n = array_len[fname]
                values.append([_random_value(rng, ftype, zero) for _ in range(n)] if n
                              else _random_value(rng, ftype, zero))  # fmt: skip
            enc.seq = k % 256
            want = getattr(enc, name.lower() + "_encode")(*values).pack(enc)
            assert f.frame(k % 256, 7, 1, values) == want, (name, values)


def _random_value(rng: random.Random, ftype: str, zero: bool) -> float | int:
    if zero:
        return 0
    if ftype in ("float", "double"):
        return rng.choice([rng.uniform(-1e6, 1e6), math.nan, 0.0, 1.0])
    bits = int("".join(c for c in ftype if c.isdigit()))
    if ftype.startswith("u"):
        return rng.randrange(0, 2**bits)
    return rng.randrange(-(2 ** (bits - 1)), 2 ** (bits - 1))


class _Failing:
    """A link's socket whose every `every`-th send fails as a full send buffer does (ENOBUFS);
    the others go out on the real socket."""

    def __init__(self, sock: socket.socket, every: int) -> None:
        self.sock, self.every, self.calls, self.failed = sock, every, 0, 0

    def sendto(self, data: bytes, addr) -> int:
        self.calls += 1
        if self.calls % self.every == 0:
            self.failed += 1
            raise OSError(errno.ENOBUFS, "No buffer space available")
        return self.sock.sendto(data, addr)


def test_a_failed_send_is_counted_and_the_link_streams_on_with_its_sequence(rig):
    """Sends that fail are counted as tx_errors, the rest as tx; the messages after them still
    go out, and each failed message's sequence number is skipped, not reused."""
    link = rig.links["offboard"]
    failing = _Failing(link.sock, every=7)
    link.sock = failing
    rig.links["gcs"].sock = _Failing(rig.links["gcs"].sock, every=10**9)
    before = Counter(rig.ep.counters)
    rig.seen["offboard"].clear()
    rig.run(2.0, decode=("offboard",))
    got = rig.seen["offboard"]
    sent_gcs = rig.links["gcs"].sock.calls
    assert failing.failed > 10
    assert rig.ep.counters["tx_errors"] - before["tx_errors"] == failing.failed
    assert rig.ep.counters["tx"] - before["tx"] == len(got) + sent_gcs
    assert len(got) == failing.calls - failing.failed
    # Every message took a sequence number: the gaps between those received are the failures.
    gaps = sum((b.get_seq() - a.get_seq()) % 256 - 1 for a, b in zip(got, got[1:], strict=False))
    assert gaps == failing.failed - (failing.calls % failing.every == 0)  # not a trailing one
