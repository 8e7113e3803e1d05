"""`cpf sim` on the wire, seen with pymavlink as a ground station or a hostile peer would."""

from __future__ import annotations

import argparse
import math
import random
import socket
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mav_peer import Peer
from pymavlink.dialects.v20 import common as mav
from sim_process import run_sim

from agent.netutil import LOOPBACK, free_port, free_udp_block
from protocol.frames import Geodetic, enu_to_geodetic, geodetic_to_enu_m
from sim import cli as sim_cli
from sim.link import GCS_RATES_HZ, Endpoint, Link
from sim.vehicle import Vehicle

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_ground_station_sees_every_vehicle_with_its_own_id_and_position():
    gcs_port = free_port()
    gcs = Peer(gcs_port)
    try:
        with run_sim(vehicles=3, gcs_port=gcs_port) as sim:
            seen: dict[int, object] = {}
            beats: dict[int, object] = {}
            deadline = time.monotonic() + 10
            while (len(seen) < 3 or len(beats) < 3) and time.monotonic() < deadline:
                m = gcs.recv(1.0, lambda m: m.get_type() in ("GLOBAL_POSITION_INT", "HEARTBEAT"))
                if m is None:
                    continue
                (seen if m.get_type() == "GLOBAL_POSITION_INT" else beats)[m.get_srcSystem()] = m
            assert sorted(seen) == [1, 2, 3] and sorted(beats) == [1, 2, 3]
            for sysid, hb in beats.items():
                assert hb.type == mav.MAV_TYPE_QUADROTOR
                assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
                assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER (hold)
                lat, lon, alt = sim.homes[sysid]
                g = seen[sysid]
                assert g.lat * 1e-7 == pytest.approx(lat, abs=1e-6)
                assert g.lon * 1e-7 == pytest.approx(lon, abs=1e-6)
                assert g.relative_alt == 0
            spots = [geodetic_to_enu_m(Geodetic(*sim.homes[i]), Geodetic(*sim.homes[1]))
                     for i in (1, 2, 3)]  # fmt: skip
            gaps = [math.dist(spots[i], spots[j]) for i, j in ((0, 1), (1, 2), (0, 2))]
            assert min(gaps) > 3.0  # distinct spawn points, hence distinct local origins
            assert sim.stop() == 0
    finally:
        gcs.close()


def _valid_frames() -> list[bytes]:
    m = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    nan = math.nan
    msgs = [
        m.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, 22, 0, nan, nan, nan, nan, nan, nan, nan),
        m.command_int_encode(1, 1, 6, 192, 0, 0, 0, 0, 0, 0, 473977420, 85455940, 500.0),
        m.set_position_target_local_ned_encode(0, 1, 1, 1, 0x800, 1, 2, -3, 0, 0, 0, 0, 0, 0,
                                               0, 0),  # fmt: skip
        m.set_position_target_global_int_encode(0, 1, 1, 6, 0x9F8, 473977420, 85455940, 5.0,
                                                0, 0, 0, 0, 0, 0, 0, 0),  # fmt: skip
        m.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 1.0, mav.MAV_PARAM_TYPE_INT32),
        m.param_request_read_encode(1, 1, b"", 3),
        m.set_mode_encode(1, 1, 6 << 16),
        m.heartbeat_encode(6, 8, 0, 0, 0),
        m.mission_count_encode(1, 1, 2, 0),
        m.mission_item_int_encode(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, nan, 473977420, 85455940, 5.0),
        m.mission_request_int_encode(1, 1, 0, 0),
        m.mission_clear_all_encode(1, 1, 0),
        m.command_long_encode(1, 1, 34, 0, 5, 2, 0, 0, nan, nan, nan),  # DO_ORBIT
        m.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5),
        m.file_transfer_protocol_encode(0, 1, 1, [0] * 251),
        m.param_request_list_encode(1, 1),
    ]
    return [msg.pack(m) for msg in msgs]


def _edit(frame: bytes, edits: list[tuple[int, int]]) -> bytes:
    b = bytearray(frame)
    for pos, value in edits:
        if pos < len(b):
            b[pos] = value
        else:
            b.append(value)
    return bytes(b)


_VALID_FRAMES = _valid_frames()


@pytest.fixture(scope="module")
def fuzz_endpoint():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((LOOPBACK, 0))
        link = Link("offboard", sock, (LOOPBACK, free_port()), dict(GCS_RATES_HZ))
        yield Endpoint(Vehicle(1), Geodetic(47.0, 8.0, 400.0), [link])


def _mutations(frame: bytes, rng: random.Random):
    for _ in range(40):
        b = bytearray(frame)
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        yield bytes(b)
    yield frame[: len(frame) // 2]  # truncated
    yield frame[:-1]
    yield b""
    yield frame[:5] + b"\xff" * 300  # claims a payload it does not have


def test_garbage_is_counted_and_the_vehicle_keeps_answering():
    with run_sim(vehicles=1) as sim:
        peer = Peer(sim.port(0))
        try:
            assert peer.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            rng = random.Random(20261214)
            frame = peer.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                 1, 0, 0, 0, 0, 0, 0).pack(peer.mav)  # fmt: skip
            sp = peer.mav.set_position_target_local_ned_encode(
                0, 1, 1, 1, 0x9F8, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0
            ).pack(peer.mav)
            junk = [rng.randbytes(rng.randint(1, 400)) for _ in range(60)]
            junk += list(_mutations(frame, rng)) + list(_mutations(sp, rng))
            junk = [j for j in junk if j not in (frame, sp)]
            for j in junk:
                peer.sock.sendto(j, peer.sim_addr[1])
            # a MAVLink 1 frame and a message for another system: foreign, ignored
            v1 = mav.MAVLink(None, srcSystem=9, srcComponent=9)
            v1.WIRE_PROTOCOL_VERSION = "1.0"
            peer.sock.sendto(v1.heartbeat_encode(6, 8, 0, 0, 0).pack(v1), peer.sim_addr[1])
            peer.send(1, peer.mav.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))

            assert peer.command(1, mav.MAV_CMD_REQUEST_MESSAGE,
                                mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0  # fmt: skip
            stats = sim.control({"cmd": "stats"})["vehicles"]["1"]
            assert stats["rx_garbage"] >= len([j for j in junk if j])
            assert stats["rx_foreign"] >= 1
            assert stats["armed"] is False  # nothing in the junk armed it
            assert sim.proc.poll() is None
            assert peer.recv(3, lambda m: m.get_type() == "HEARTBEAT") is not None
        finally:
            peer.close()
        assert sim.stop() == 0


def test_commands_are_answered_like_px4():
    with run_sim("--speed", "2", vehicles=1) as sim:
        peer = Peer(sim.port(0))
        try:
            assert peer.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            # unknown commands: UNSUPPORTED, never silence
            for cmd in (31000, mav.MAV_CMD_DO_SET_SERVO, mav.MAV_CMD_PREFLIGHT_CALIBRATION):
                assert peer.command(1, cmd) == mav.MAV_RESULT_UNSUPPORTED
            # OFFBOARD without any setpoint: refused, with PX4's words
            offboard = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            assert peer.command(1, mav.MAV_CMD_DO_SET_MODE, *offboard) == (
                mav.MAV_RESULT_TEMPORARILY_REJECTED
            )
            text = peer.recv(3, lambda m: m.get_type() == "STATUSTEXT" and "Offboard" in m.text)
            assert text is not None
            assert text.text == "Switching to Offboard is currently not available"
            # parameters: read, set (echoed), and used by the takeoff
            peer.send(1, peer.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 3.5,
                                                   mav.MAV_PARAM_TYPE_REAL32))  # fmt: skip
            echo = peer.recv(3, lambda m: m.get_type() == "PARAM_VALUE")
            assert echo.param_id == "MIS_TAKEOFF_ALT" and echo.param_value == 3.5
            # a command to no system in particular (target 0) is not carried out: FAILED
            arm = peer.mav.command_long_encode(0, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1, 0, 0, 0, 0, 0, 0)  # fmt: skip
            peer.send(1, arm)
            ack = peer.recv(3, lambda m: m.get_type() == "COMMAND_ACK")
            assert ack is not None and ack.result == mav.MAV_RESULT_FAILED
            hb = peer.recv(3, lambda m: m.get_type() == "HEARTBEAT")
            assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            assert peer.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
            nan = math.nan
            assert peer.command(1, mav.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan,
                                nan) == mav.MAV_RESULT_ACCEPTED  # fmt: skip
            up = peer.recv(30, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -3.4)
            assert up is not None and up.z == pytest.approx(-3.5, abs=0.2)
            ext = peer.recv(3, lambda m: m.get_type() == "EXTENDED_SYS_STATE")
            assert ext.landed_state in (mav.MAV_LANDED_STATE_IN_AIR, mav.MAV_LANDED_STATE_TAKEOFF)
            # disarming in the air is refused; the heartbeat still says armed
            assert peer.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == (
                mav.MAV_RESULT_TEMPORARILY_REJECTED
            )
            hb = peer.recv(3, lambda m: m.get_type() == "HEARTBEAT")
            assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            # one fresh setpoint is enough (PX4 offboardCheck.cpp), as MAVSDK's offboard.start()
            setpoint = peer.mav.set_position_target_local_ned_encode(
                0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x9F8, 2.0, 0.0, -3.5, 0, 0, 0, 0, 0, 0, 0, 0)
            peer.send(1, setpoint)
            assert peer.command(1, mav.MAV_CMD_DO_SET_MODE, *offboard) == mav.MAV_RESULT_ACCEPTED
            hb = None
            for _ in range(100):  # keep it alive (20 Hz) until a heartbeat shows OFFBOARD
                peer.send(1, setpoint)
                hb = peer.recv(0.05, lambda m: m.get_type() == "HEARTBEAT")
                if hb is not None:
                    break
            assert hb is not None and hb.custom_mode == 6 << 16
            # the stream stops: PX4's failsafe (no RC, COM_OBL_RC_ACT 0) reports Position mode
            fs = peer.recv(10, lambda m: m.get_type() == "STATUSTEXT" and "Failsafe" in m.text)
            assert fs is not None and fs.severity <= mav.MAV_SEVERITY_CRITICAL
            hb = peer.recv(3, lambda m: m.get_type() == "HEARTBEAT")
            assert hb.custom_mode == 3 << 16
        finally:
            peer.close()
        assert sim.stop() == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300) | st.builds(
    lambda frame, edits: _edit(frame, edits),
    st.sampled_from(_VALID_FRAMES),
    st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=4),
))  # fmt: skip
def test_no_datagram_can_raise_out_of_the_endpoint(fuzz_endpoint, datagram):
    ep = fuzz_endpoint
    before = sum(ep.counters.values())
    ep.receive(ep.links[0], datagram, (LOOPBACK, 9), 1.0)
    after = sum(ep.counters.values())
    assert after > before or datagram == b""  # everything is counted somewhere
    assert all(math.isfinite(c) for c in ep.vehicle.state.pos_ned_m)


def test_message_intervals_follow_set_message_interval():
    with run_sim(vehicles=1) as sim:
        peer = Peer(sim.port(0))
        try:
            assert peer.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            local = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
            assert peer.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, local, 20000) == 0  # 50 Hz
            stamps = []
            while len(stamps) < 40:
                m = peer.recv(5, lambda m: m.get_type() == "LOCAL_POSITION_NED")
                assert m is not None
                stamps.append(m.time_boot_ms)
            mean_ms = (stamps[-1] - stamps[5]) / (len(stamps) - 6)  # simulation time
            assert mean_ms == pytest.approx(20.0, abs=3.0)
            assert peer.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, local, -1) == 0  # off
            peer.recv(0.5, lambda m: False)  # let in-flight ones pass
            assert peer.recv(1.5, lambda m: m.get_type() == "LOCAL_POSITION_NED") is None
            assert peer.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == (
                mav.MAV_RESULT_FAILED  # PX4: no stream for that id
            )
        finally:
            peer.close()


class Bench:
    """One Endpoint in this process, a pymavlink peer on a loopback socket, and the vehicle
    stepped in simulation time: commands over real UDP without a simulator process."""

    HOME = Geodetic(47.0, 8.0, 400.0)

    def __init__(self) -> None:
        self.sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sim_sock.bind((LOOPBACK, 0))
        self.peer = Peer(0)
        peer_addr = self.peer.sock.getsockname()
        link = Link("offboard", self.sim_sock, peer_addr, dict(GCS_RATES_HZ))
        self.ep = Endpoint(Vehicle(1), self.HOME, [link])
        self.t_s = 0.0

    def close(self) -> None:
        self.sim_sock.close()
        self.peer.close()

    def command(self, msg) -> int:
        self.ep.receive(self.ep.links[0], msg.pack(self.peer.mav),
                        self.peer.sock.getsockname(), self.t_s)  # fmt: skip
        ack = self.peer.recv(2, lambda m: m.get_type() == "COMMAND_ACK")
        assert ack is not None
        return ack.result

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 250))):
            self.ep.vehicle.tick(self.t_s, 1 / 250)
            self.t_s += 1 / 250


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


@pytest.mark.parametrize(
    ("frame", "z", "height_m"),
    [
        (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 4.0, 4.0),
        (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, 3.0, 3.0),
        (mav.MAV_FRAME_GLOBAL_INT, 405.0, 5.0),  # AMSL
        (mav.MAV_FRAME_GLOBAL, math.nan, 2.5),  # not given: MIS_TAKEOFF_ALT
    ],
)
def test_command_int_takeoff_reads_its_altitude_in_the_frame_given(bench, frame, z, height_m):
    m = bench.peer.mav
    assert bench.command(m.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1, 0, 0, 0, 0, 0, 0)) == 0  # fmt: skip
    nan = math.nan
    takeoff = m.command_int_encode(1, 1, frame, mav.MAV_CMD_NAV_TAKEOFF, 0, 0,
                                   nan, nan, nan, nan, 0, 0, z)  # fmt: skip
    assert bench.command(takeoff) == mav.MAV_RESULT_ACCEPTED
    bench.run(16.0)  # PX4: climbs ~3.3 s after the command, then at most ~1.5 m/s
    assert -bench.ep.vehicle.state.pos_ned_m[2] == pytest.approx(height_m, abs=0.2)


def test_command_int_reposition_honours_its_frame_and_an_unknown_frame_is_denied(bench):
    m = bench.peer.mav
    bench.ep.vehicle.arm(bench.t_s)
    bench.ep.vehicle.takeoff(bench.t_s, 3.0)
    bench.run(5.0)
    east, north = 8.0, -6.0
    g = enu_to_geodetic((east, north, 0.0), Bench.HOME)
    lat, lon = int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7))
    nan = math.nan

    def reposition(frame, z):
        return m.command_int_encode(1, 1, frame, mav.MAV_CMD_DO_REPOSITION, 0, 0,
                                    -1, 1, 0, 90.0, lat, lon, z)  # fmt: skip

    assert bench.command(reposition(mav.MAV_FRAME_LOCAL_NED, 6.0)) == mav.MAV_RESULT_DENIED
    assert bench.command(reposition(mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 6.0)) == 0
    bench.run(12.0)
    s = bench.ep.vehicle.state
    assert s.pos_ned_m == pytest.approx((north, east, -6.0), abs=0.2)
    assert math.degrees(s.yaw_rad) == pytest.approx(90.0, abs=3.0)
    assert bench.command(reposition(mav.MAV_FRAME_GLOBAL_INT, 404.0)) == 0  # AMSL
    bench.run(8.0)
    assert bench.ep.vehicle.state.pos_ned_m[2] == pytest.approx(-4.0, abs=0.2)
    assert bench.command(reposition(mav.MAV_FRAME_GLOBAL_INT, nan)) == 0  # keep altitude
    bench.run(3.0)
    assert bench.ep.vehicle.state.pos_ned_m[2] == pytest.approx(-4.0, abs=0.2)


def test_fixed_local_ports_let_a_tool_send_first_like_to_px4_sitl():
    """With fixed local ports (PX4 SITL: 14580+k and 18570+k; free ones here), a peer that
    only knows the port (MAVSDK udpout://, QGC's manual link) talks first and is answered."""
    off, gcs = free_udp_block(2), free_udp_block(2)
    with run_sim("--offboard-local-base-port", str(off), "--gcs-local-base-port", str(gcs),
                 vehicles=2) as sim:  # fmt: skip
        peer = Peer(0)
        try:
            for sysid, port in ((2, off + 1), (1, gcs)):
                peer.sim_addr[sysid] = (LOOPBACK, port)
                version = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
                assert peer.command(sysid, mav.MAV_CMD_REQUEST_MESSAGE, version) == 0
                hb = peer.recv(3, lambda m, s=sysid: m.get_type() == "HEARTBEAT"
                               and m.get_srcSystem() == s)  # fmt: skip
                assert hb is not None  # and it keeps talking to the peer
        finally:
            peer.close()
        assert sim.stop() == 0


def test_px4_ports_option_binds_where_px4_sitl_does():
    parser = argparse.ArgumentParser()
    sim_cli.configure(parser)
    cfg = sim_cli.build_config(parser.parse_args(["--vehicles", "3", "--px4-ports"]))
    assert (cfg.offboard_local_base_port, cfg.gcs_local_base_port) == (14580, 18570)
    default = sim_cli.build_config(parser.parse_args(["--vehicles", "3"]))
    assert (default.offboard_local_base_port, default.gcs_local_base_port) == (None, None)


def _inbound_datagrams() -> list[bytes]:
    """Seeded frames of the messages sim.link_frames.Unframer reads (random field values,
    NaN, sequence numbers and ids), each also torn, extended, bit-flipped, doubled, signed."""
    rng = random.Random(20261223)
    m = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    out = []
    for k in range(120):
        m.seq, m.srcSystem, m.srcComponent = k % 256, rng.randrange(256), rng.randrange(256)
        f = [rng.choice([rng.uniform(-1e4, 1e4), math.nan, 0.0, 1.5]) for _ in range(11)]
        mask, frame, target = rng.randrange(2**16), rng.randrange(256), rng.choice([0, 1, 2])
        msg = [
            m.heartbeat_encode(rng.randrange(256), rng.randrange(256), rng.randrange(256),
                               rng.randrange(2**32), rng.randrange(256)),
            m.set_position_target_local_ned_encode(rng.randrange(2**32), target, 1, frame, mask,
                                                   *f),
            m.set_position_target_global_int_encode(
                rng.randrange(2**32), target, rng.choice([0, 1]), frame, mask,
                rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), *f[:9]),
        ][k % 3]  # fmt: skip
        good = msg.pack(m)
        out.append(good)
        out += [good[:-1], good + b"\x00", good * 2, good[:2] + b"\x01" + good[3:]]
        out.append(_edit(good, [(rng.randrange(len(good)), rng.randrange(256))]))
    return out + _VALID_FRAMES


def test_the_fast_frame_reader_reads_as_pymavlink_does(monkeypatch):
    """What sim.link_frames.Unframer takes (nearly every datagram a fleet sends), pymavlink
    reads as one valid message with the same fields, sequence number and ids; what it leaves
    (anything else) goes to pymavlink. An endpoint fed the same datagrams with it and
    without it counts the same and flies the same setpoint."""
    from sim import link
    from sim.link_frames import Unframer

    fast = Unframer(("HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED",
                     "SET_POSITION_TARGET_GLOBAL_INT"))  # fmt: skip
    taken = 0
    for data in _inbound_datagrams():
        got = fast.decode(data)
        if got is None:
            continue
        taken += 1
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        (msg,) = parser.parse_buffer(data)
        assert parser.buf_len() == 0 and msg.get_type() == got.get_type()
        assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq(), msg.get_msgId()) \
            == (got.get_srcSystem(), got.get_srcComponent(), got.get_seq(), got.get_msgId())
        for name in msg.get_fieldnames():
            a, b = getattr(msg, name), getattr(got, name)
            assert a == b or (a != a and b != b), (name, a, b)
    assert taken == 120 + 3  # the genuine frames (and _VALID_FRAMES' three), nothing else

    def fly(unframer) -> tuple:
        monkeypatch.setattr(link, "_UNFRAMER", unframer)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((LOOPBACK, 0))
            lk = Link("offboard", sock, (LOOPBACK, free_port()), dict(GCS_RATES_HZ))
            ep = Endpoint(Vehicle(1), Geodetic(47.0, 8.0, 400.0), [lk])
            setpoints = []
            for data in _inbound_datagrams():
                ep.receive(lk, data, (LOOPBACK, 9), 1.0)
                setpoints.append(repr(ep.vehicle._sp))
            return dict(ep.counters), setpoints

    class _Never:
        def decode(self, data: bytes) -> None:
            return None

    assert fly(fast) == fly(_Never())
