"""`cpf sim` links behave like PX4's MAVLink module, seen from the receiving side:
sequence numbers count up per link, HEARTBEAT comes strictly at 1 Hz whatever changes, its
base_mode carries PX4's flags, and random datagrams never take a vehicle's link."""

from __future__ import annotations

import math
import random
import socket
import time

import pytest
from mav_peer import Peer
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav
from sim_process import run_sim

from agent.netutil import LOOPBACK, free_port, free_udp_block

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

HOLD = (4 << 16) | (3 << 24)
OFFBOARD = 6 << 16
# PX4's HEARTBEAT base_mode for a multicopter (HEARTBEAT.hpp from vehicle_control_mode)
AUTO_FLAGS = 1 | 4 | 8 | 16  # CUSTOM_MODE | AUTO | GUIDED | STABILIZE
ARMED = 128


SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: datagrams the kernel dropped


def _capture(ports: tuple[int, ...], until) -> dict[int, tuple[list[bytes], int]]:
    """port → (every datagram received, how many the kernel dropped on that socket for want
    of buffer space: on a loaded machine a reader can fall behind 480 datagrams a second,
    and that loss is the receiver's, not the link's)."""
    import selectors
    import struct

    socks = {}
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind((LOOPBACK, port))
        s.setblocking(False)
        socks[port] = s
    got: dict[int, list[bytes]] = {port: [] for port in ports}
    dropped = dict.fromkeys(ports, 0)
    with selectors.DefaultSelector() as sel:
        for port, s in socks.items():
            sel.register(s, selectors.EVENT_READ, port)
        try:
            while not until(got):
                for key, _ in sel.select(0.1):
                    port, s = key.data, key.fileobj
                    while True:
                        try:
                            data, anc, _, _ = s.recvmsg(65535, socket.CMSG_SPACE(4))
                        except BlockingIOError:
                            break
                        got[port].append(data)
                        for level, kind, value in anc:
                            if (level, kind) == (socket.SOL_SOCKET, SO_RXQ_OVFL):
                                dropped[port] = struct.unpack("I", value[:4])[0]
        finally:
            for s in socks.values():
                s.close()
    return {port: (got[port], dropped[port]) for port in ports}


def test_sequence_numbers_count_up_per_link_and_mavproxy_sees_no_loss():
    with run_sim(vehicles=1) as sim:
        ports = (sim.port(0), sim.gcs_port)
        deadline = time.monotonic() + 30
        enough = lambda got: (  # noqa: E731
            (len(got[ports[0]]) >= 600 and len(got[ports[1]]) >= 100)
            or time.monotonic() > deadline
        )
        captured = _capture(ports, enough)
        assert sim.stop() == 0
    # MAVProxy's link-loss figure comes from these counters (mavutil.post_message): the
    # datagrams are fed to a mavutil connection as its own recv would.
    conn = mavutil.mavlink_connection(f"udpin:{LOOPBACK}:{free_port()}", source_system=245)
    try:
        links = {}
        for port, (datagrams, _) in captured.items():
            parser = mav.MAVLink(None)
            parser.robust_parsing = True
            msgs = [m for d in datagrams for m in parser.parse_buffer(d) or []
                    if m.get_type() != "BAD_DATA"]  # fmt: skip
            links[port] = msgs
        for m in links[ports[0]]:
            conn.post_message(m)
        for port, msgs in links.items():
            seqs = [m.get_seq() for m in msgs]
            assert len(seqs) >= (600 if port == ports[0] else 100)
            # Every step is one, but where the kernel dropped datagrams for a reader that
            # fell behind: the gaps then add up to exactly what it dropped.
            gaps = [(b - a) % 256 - 1 for a, b in zip(seqs, seqs[1:], strict=False)]
            dropped = captured[port][1]
            assert sum(gaps) == dropped, (sorted(set(gaps)), dropped)
            if port == ports[0]:
                assert 255 in seqs[:-1]  # and the next one was 0: it wraps mod 256
                assert conn.mav_count >= 600 and conn.mav_loss == dropped
    finally:
        conn.close()


class StampedBeats:
    """Heartbeats stamped in simulation time: with LOCAL_POSITION_NED asked at 250 Hz, the
    simulator sends one on every tick right after the tick's heartbeat, so the first stamp
    after a heartbeat is the heartbeat's own simulation time."""

    def __init__(self, peer: Peer) -> None:
        self.peer = peer
        self.beats: list[tuple[float, object]] = []
        self.acks: list[tuple[float, object]] = []
        self._pending: list[object] = []
        self._pending_acks: list[object] = []
        self.t_s = 0.0

    def pump(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            m = self.peer.recv(0.05)
            if m is None:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT":
                self._pending.append(m)
            elif kind == "COMMAND_ACK":
                self._pending_acks.append(m)
            elif kind == "LOCAL_POSITION_NED":
                self.t_s = m.time_boot_ms / 1000.0
                self.beats += [(self.t_s, hb) for hb in self._pending]
                self.acks += [(self.t_s, a) for a in self._pending_acks]
                self._pending, self._pending_acks = [], []

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        n = len(self.acks)
        self.peer.send(1, self.peer.mav.command_long_encode(1, 1, cmd, 0, *p))
        deadline = time.monotonic() + 5
        while len(self.acks) == n and time.monotonic() < deadline:
            self.pump(0.05)
        assert len(self.acks) > n, f"no COMMAND_ACK for {cmd}"
        return self.acks[-1][1].result


def test_heartbeat_is_strictly_1_hz_across_arm_and_mode_changes_with_px4_flags():
    with run_sim("--speed", "2", vehicles=1) as sim:
        peer = Peer(sim.port(0))
        try:
            assert peer.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            beats = StampedBeats(peer)
            local = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
            assert beats.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, local, 4000) == 0
            # Pumps in wall time at twice real time: armed for 1.4 s of simulation time (the
            # next periodic heartbeat is at most 1 s away), disarmed for 1 s, the take-off 4 s.
            beats.pump(1.0)
            arm_acks = []
            for _ in range(3):  # arm and disarm on the ground, as the reference did
                assert beats.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
                arm_acks.append(beats.acks[-1][0])
                beats.pump(0.7)
                assert beats.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
                beats.pump(0.5)
            assert beats.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
            assert beats.command(mav.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7) == 0
            beats.pump(2.0)
            sp = peer.mav.set_position_target_local_ned_encode(
                0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x9F8, 0.0, 0.0, -2.5, 0, 0, 0, 0, 0, 0, 0, 0
            )
            peer.send(1, sp)
            assert beats.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0  # OFFBOARD
            for _ in range(30):
                peer.send(1, sp)
                beats.pump(0.05)
            assert beats.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3) == 0  # HOLD
            beats.pump(1.0)

            times = [t for t, _ in beats.beats]
            gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
            assert len(gaps) > 10
            assert min(gaps) >= 0.9, gaps  # never an extra heartbeat on a change
            for t_ack in arm_acks:  # the armed flag shows with the next periodic heartbeat
                first = next(t for t, hb in beats.beats if t >= t_ack and hb.base_mode & ARMED)
                assert first - t_ack <= 1.05
            seen = {(hb.custom_mode, hb.base_mode, hb.system_status) for _, hb in beats.beats}
            assert (HOLD, AUTO_FLAGS, mav.MAV_STATE_STANDBY) in seen
            assert (HOLD, AUTO_FLAGS | ARMED, mav.MAV_STATE_ACTIVE) in seen
            assert (OFFBOARD, 1 | 16 | ARMED, mav.MAV_STATE_ACTIVE) in seen  # STABILIZE only
        finally:
            peer.close()
        assert sim.stop() == 0


def test_random_datagrams_never_take_the_link_nor_get_an_answer():
    """5,000 seeded random datagrams at a vehicle's offboard port, while a client that
    spoke valid MAVLink holds the link: nothing reaches the fuzzer, the client sees every
    message (no sequence gap) and is answered afterwards. The seed's 5,000 hold every length
    from 1 to 300 bytes, 40 that start with a MAVLink magic byte and two that are exactly one
    frame long by their length byte, one v1 and one v2 (20,000 of the seed before held no v1
    one)."""
    with run_sim(vehicles=1) as sim:
        client = Peer(0)  # not on the default remote: the link follows who spoke last
        fuzzer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzzer.bind((LOOPBACK, 0))
        fuzzer.setblocking(False)
        default = Peer(sim.port(0))
        try:
            assert default.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            client.sim_addr[1] = default.sim_addr[1]
            assert client.command(1, mav.MAV_CMD_REQUEST_MESSAGE, 148) == 0  # takes the link
            for unused in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                           mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):  # fmt: skip
                # what a client that does not use them does (PX4 streams them at 100 and
                # 50 Hz on this link): on a loaded machine this process must keep up
                assert client.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, unused, -1) == 0
            before = sim.control({"cmd": "stats"})["vehicles"]["1"]
            rng = random.Random(20261308)
            seqs: list[int] = []
            for k in range(5_000):
                fuzzer.sendto(rng.randbytes(rng.randint(1, 300)), client.sim_addr[1])
                if k % 100 == 99:
                    seqs += [m.get_seq() for m in client.drain()]
                    # Let the simulator keep up, so that the kernel never drops one for a full
                    # socket buffer (on a loaded machine it did: 495 of 20,000): every
                    # datagram is read and counted.
                    caught_up = time.monotonic() + 10
                    while (sim.control({"cmd": "stats"})["vehicles"]["1"].get("rx_garbage", 0)
                           - before.get("rx_garbage", 0) < k + 1 - 10):  # fmt: skip
                        assert time.monotonic() < caught_up, "the simulator fell behind"
                        seqs += [m.get_seq() for m in client.drain()]
                        time.sleep(0.002)
            after = sim.wait_sim_time(sim.control({"cmd": "stats"})["t_s"] + 1.0)
            v0, v1 = before, after["vehicles"]["1"]
            assert v1["rx_garbage"] - v0.get("rx_garbage", 0) >= 5_000  # every one counted
            assert v1["rx"] == v0["rx"] and v1.get("remote_changes") == v0.get("remote_changes")
            seqs += [m.get_seq() for m in client.drain()]
            assert len(seqs) > 50
            assert {(b - a) % 256 for a, b in zip(seqs, seqs[1:], strict=False)} == {1}
            with pytest.raises(BlockingIOError):
                fuzzer.recvfrom(65535)  # not one datagram came back to the fuzzer
            assert client.command(1, mav.MAV_CMD_REQUEST_MESSAGE, 148) == 0
            assert sim.proc.poll() is None
        finally:
            client.close()
            default.close()
            fuzzer.close()
        assert sim.stop() == 0


def test_ground_station_basics_param_list_ftp_modes_unknown_param():
    """What MAVProxy and QGroundControl do first on a PX4: FTP for the parameters (NAK: fall
    back at once), the full PARAM_VALUE list with true count and indices, a mode change
    needing RC (refused as PX4 does), an unknown parameter (PARAM_ERROR, not silence)."""
    from sim.vehicle import Vehicle

    expected = list(Vehicle(1).params)
    with run_sim(vehicles=1) as sim:
        gcs = Peer(sim.gcs_port)
        try:
            assert gcs.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            open_ro = bytearray(251)
            open_ro[0:2] = (7).to_bytes(2, "little")
            open_ro[3], path = 4, b"@PARAM/param.pck?withdefaults=1"
            open_ro[4], open_ro[12 : 12 + len(path)] = len(path), path
            t0 = time.monotonic()
            gcs.send(1, gcs.mav.file_transfer_protocol_encode(0, 1, 1, list(open_ro)))
            nak = gcs.recv(2, lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL")
            assert nak is not None and time.monotonic() - t0 < 1.0
            payload = bytes(nak.payload)
            assert int.from_bytes(payload[0:2], "little") == 8  # seq + 1
            assert payload[3] == 129 and payload[5] == 4  # NAK of OpenFileRO
            assert payload[12] == 10  # FileNotFound

            gcs.send(1, gcs.mav.param_request_list_encode(1, 1))
            got: dict[int, object] = {}
            deadline = time.monotonic() + 20
            while len(got) < len(expected) and time.monotonic() < deadline:
                m = gcs.recv(1.0, lambda m: m.get_type() == "PARAM_VALUE")
                if m is not None:
                    got[m.param_index] = m
            assert sorted(got) == list(range(len(expected)))
            assert {m.param_count for m in got.values()} == {len(expected)}
            assert [got[i].param_id for i in range(len(expected))] == expected

            gcs.send(1, gcs.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
            err = gcs.recv(3, lambda m: m.get_type() in ("PARAM_ERROR", "PARAM_VALUE"))
            assert err is not None and err.get_type() == "PARAM_ERROR"
            assert err.param_id == "NO_SUCH_PARAM"
            assert err.error == mav.MAV_PARAM_ERROR_DOES_NOT_EXIST
            gcs.send(1, gcs.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
            err = gcs.recv(3, lambda m: m.get_type() in ("PARAM_ERROR", "PARAM_VALUE"))
            assert err is not None and err.get_type() == "PARAM_ERROR"

            posctl = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0)
            assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, *posctl) == (
                mav.MAV_RESULT_TEMPORARILY_REJECTED
            )
            text = gcs.recv(3, lambda m: m.get_type() == "STATUSTEXT")
            assert text is not None and "Position" in text.text
            hb = gcs.recv(3, lambda m: m.get_type() == "HEARTBEAT")
            assert hb.custom_mode == HOLD
            # what cpf does not simulate is refused, never silence
            assert gcs.command(1, mav.MAV_CMD_PREFLIGHT_CALIBRATION, 1) == (
                mav.MAV_RESULT_UNSUPPORTED
            )
            assert gcs.command(1, mav.MAV_CMD_INJECT_FAILURE, 101, 1, 1) == (
                mav.MAV_RESULT_DENIED  # SYS_FAILURE_EN = 0, as on PX4
            )
        finally:
            gcs.close()
        assert sim.stop() == 0


def test_mission_protocol_handshake_retries_download_and_progress():
    """PX4's mission protocol seen by a pymavlink ground station: each item requested in
    turn (again if it does not come), ACK, the same items back on download, a bad frame
    refused without touching the stored mission, and MISSION_CURRENT / MISSION_ITEM_REACHED
    while MISSION mode flies it."""
    from protocol.frames import Geodetic, enu_to_geodetic

    with run_sim("--speed", "2", vehicles=1) as sim:
        gcs = Peer(sim.port(0))
        try:
            assert gcs.recv(5, lambda m: m.get_type() == "HEARTBEAT") is not None
            home = Geodetic(*sim.homes[1])
            north = enu_to_geodetic((0.0, 4.0, 0.0), home)
            at = (round(north.lat_deg * 1e7), round(north.lon_deg * 1e7))
            back = (round(home.lat_deg * 1e7), round(home.lon_deg * 1e7))
            m = gcs.mav
            rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            items = [
                m.mission_item_int_encode(1, 1, 0, rel, 22, 1, 1, 0, 0, 0, math.nan, 0, 0, 3.0),
                m.mission_item_int_encode(1, 1, 1, rel, 16, 0, 1, 0, 0, 0, math.nan, *at, 3.0),
                m.mission_item_int_encode(1, 1, 2, rel, 16, 0, 1, 0, 0, 0, math.nan, *back, 3.0),
            ]

            def request(seq: int):
                r = gcs.recv(3, lambda x: x.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"))
                assert r is not None and r.get_type() == "MISSION_REQUEST_INT" and r.seq == seq
                return r

            gcs.send(1, m.mission_count_encode(1, 1, 3, 0))
            request(0)
            gcs.send(1, items[0])
            request(1)
            request(1)  # not sent: PX4 asks again
            gcs.send(1, items[1])
            request(2)
            gcs.send(1, items[2])
            ack = gcs.recv(3, lambda x: x.get_type() == "MISSION_ACK")
            assert ack.type == mav.MAV_MISSION_ACCEPTED

            gcs.send(1, m.mission_request_list_encode(1, 1, 0))
            assert gcs.recv(3, lambda x: x.get_type() == "MISSION_COUNT").count == 3
            for want in items:
                gcs.send(1, m.mission_request_int_encode(1, 1, want.seq, 0))
                got = gcs.recv(3, lambda x: x.get_type() == "MISSION_ITEM_INT")
                assert (got.seq, got.command, got.x, got.y, got.z) == (
                    want.seq, want.command, want.x, want.y, want.z)  # fmt: skip

            gcs.send(1, m.mission_count_encode(1, 1, 1, 0))
            request(0)
            gcs.send(1, m.mission_item_int_encode(1, 1, 0, mav.MAV_FRAME_LOCAL_NED, 16, 0, 1,
                                                  0, 0, 0, 0, 1, 1, -3.0))  # fmt: skip
            ack = gcs.recv(3, lambda x: x.get_type() == "MISSION_ACK")
            assert ack.type == mav.MAV_MISSION_UNSUPPORTED_FRAME
            gcs.send(1, m.mission_request_list_encode(1, 1, 0))
            assert gcs.recv(3, lambda x: x.get_type() == "MISSION_COUNT").count == 3  # kept

            assert gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
            assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 1, 4, 4) == 0  # AUTO.MISSION
            reached, currents = [], []
            deadline = time.monotonic() + 40
            while len(reached) < 3 and time.monotonic() < deadline:
                x = gcs.recv(1, lambda x: x.get_type() in ("MISSION_ITEM_REACHED",
                                                            "MISSION_CURRENT"))  # fmt: skip
                if x is not None and x.get_type() == "MISSION_ITEM_REACHED":
                    reached.append(x.seq)
                elif x is not None:
                    currents.append((x.seq, x.total, x.mission_state))
            assert reached == [0, 1, 2]
            assert {c[1] for c in currents} == {3}
            assert (1, 3, mav.MISSION_STATE_ACTIVE) in currents
            hb = gcs.recv(5, lambda x: x.get_type() == "HEARTBEAT" and x.custom_mode == HOLD)
            assert hb is not None  # finished: it holds at the last item
            gcs.send(1, m.mission_clear_all_encode(1, 1, 0))
            ack = gcs.recv(3, lambda x: x.get_type() == "MISSION_ACK")
            assert ack.type == mav.MAV_MISSION_ACCEPTED
            gcs.send(1, m.mission_request_list_encode(1, 1, 0))
            assert gcs.recv(3, lambda x: x.get_type() == "MISSION_COUNT").count == 0
        finally:
            gcs.close()
        assert sim.stop() == 0


def test_a_remote_flight_controller_sends_to_its_companion_computer_not_its_bind_address():
    """`cpf sim --bind A --send-to B`: a simulated autopilot on host A talks to the companion
    computer on B (here two loopback addresses), as a telemetry radio link would, and answers
    whichever client then speaks valid MAVLink to it (PX4's behaviour)."""
    companion_ip = "127.0.0.2"
    base, gcs = free_udp_block(1), free_port()
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as companion,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as on_bind_address,
    ):
        companion.bind((companion_ip, base))
        on_bind_address.bind(("127.0.0.1", base))  # where it would send without --send-to
        for s in (companion, on_bind_address):
            s.settimeout(0.2)
        with run_sim("--bind", "127.0.0.1", "--send-to", companion_ip,
                     offboard_base_port=base, gcs_port=gcs):  # fmt: skip
            codec = mav.MAVLink(None, srcSystem=245, srcComponent=190)
            deadline, sim_addr, seen = time.monotonic() + 10.0, None, set()
            while time.monotonic() < deadline and "HEARTBEAT" not in seen:
                try:
                    data, sim_addr = companion.recvfrom(65535)
                except TimeoutError:
                    continue
                seen |= {m.get_type() for m in codec.parse_buffer(data) or []}
            assert "HEARTBEAT" in seen and sim_addr[0] == "127.0.0.1"
            with pytest.raises(TimeoutError):
                on_bind_address.recvfrom(65535)  # nothing went to the bind address
            # The companion speaks from another port: the link now answers there.
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as moved:
                moved.bind((companion_ip, 0))
                moved.settimeout(0.2)
                hb = codec.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                moved.sendto(hb.pack(codec), sim_addr)
                got = b""
                deadline = time.monotonic() + 5.0
                while not got and time.monotonic() < deadline:
                    try:
                        got = moved.recv(65535)
                    except TimeoutError:
                        continue
                assert got, "the link did not answer the client that spoke"


def test_send_to_must_be_an_address(capsys):
    from agent.cli import main

    assert main(["sim", "--vehicles", "1", "--send-to", "companion"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--send-to" in err[0] and "IP address" in err[0]
