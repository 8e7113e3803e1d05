"""The fleet's ground station asks each autopilot's ground-station link for what it reads and
nothing else, and gives the link back as PX4 sets it up when it closes.

A real `cpf sim` process and a real `agent.gcs.GroundStation` over loopback UDP. Rates are
counted over windows of simulation time (the simulator's clock, read on its control channel),
so they do not depend on the machine's load: every message that reaches the ground station's
socket is counted, before its pre-parse filter.
"""

from __future__ import annotations

import asyncio
import socket
from collections import Counter
from contextlib import ExitStack

import pytest
from mav_peer import Peer
from pymavlink.dialects.v20 import common as mav
from sim_process import SimProcess, run_sim

from agent.gcs import GroundStation
from agent.gcsstreams import READ_RATES_HZ, UNREAD_STREAMS, intervals
from agent.netutil import LOOPBACK, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

WINDOW_S = 5.0  # of simulation time
# PX4's GCS link after interval 0 for each stream (mavlink_main.cpp streams_mode_normal): its
# mode's defaults, not the 50 Hz px4-rc.mavlink set at boot, for the streams the simulator has.
PX4_NORMAL_HZ = {
    "HEARTBEAT": 1, "SYS_STATUS": 1, "EXTENDED_SYS_STATE": 1, "LOCAL_POSITION_NED": 1,
    "GLOBAL_POSITION_INT": 5, "ATTITUDE": 15, "ATTITUDE_QUATERNION": 10, "GPS_RAW_INT": 5,
    "HOME_POSITION": 0.5, "BATTERY_STATUS": 0.5, "VFR_HUD": 4, "MISSION_CURRENT": 1,
}  # fmt: skip
# What the ground station is left with: what it reads, and MISSION_CURRENT, which PX4 sends
# from its mission manager (no stream, so no interval to set).
LEFT = {"HEARTBEAT", *READ_RATES_HZ, "MISSION_CURRENT"}


class Counting(GroundStation):
    """A ground station that counts every message reaching its socket by type, and the
    COMMAND_ACKs of SET_MESSAGE_INTERVAL by result."""

    def __init__(self, listen: tuple[str, int] = (LOOPBACK, 0)) -> None:
        super().__init__(listen)
        self.tap = mav.MAVLink(None)
        self.tap.robust_parsing = True
        self.counts: Counter[str] = Counter()
        self.interval_acks: Counter[int] = Counter()
        self.acked = asyncio.Event()
        self.want_acks = 0

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.tap.parse_buffer(data) or []:
            self.counts[m.get_type()] += 1
            if m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.interval_acks[m.result] += 1
                if self.interval_acks.total() >= self.want_acks:
                    self.acked.set()
        super().datagram_received(data, addr)


async def sim_time_after(sim: SimProcess, seconds: float) -> tuple[float, float]:
    """(start, end) simulation time of `seconds` of it passing, polled on the control channel
    (the simulator's clock is in another process: there is no event to wait for)."""
    t0 = t1 = (await sim.control_async({"cmd": "stats"}))["t_s"]
    for _ in range(100_000):
        if t1 >= t0 + seconds:
            break
        await asyncio.sleep(0.05)
        t1 = (await sim.control_async({"cmd": "stats"}))["t_s"]
    return t0, t1


async def settle(sim: SimProcess) -> None:
    """Half a second of simulation time: the frames sent before the last request are in."""
    await sim_time_after(sim, 0.5)


async def count_window(gcs: Counting, sim: SimProcess,
                       seconds: float = WINDOW_S) -> tuple[Counter[str], float]:  # fmt: skip
    """What reached `gcs` during `seconds` of simulation time, and the window's length."""
    gcs.counts.clear()
    t0, t1 = await sim_time_after(sim, seconds)
    return Counter(gcs.counts), t1 - t0


def count_window_peer(peer: Peer, sim: SimProcess) -> tuple[Counter[str], float]:
    counts: Counter[str] = Counter()
    t0 = sim.control({"cmd": "stats"})["t_s"]
    t1 = t0
    while t1 < t0 + WINDOW_S:
        try:
            data, _ = peer.sock.recvfrom(65535)
        except TimeoutError:
            data = b""
        counts.update(m.get_type() for m in peer.parser.parse_buffer(data) or [])
        t1 = sim.control({"cmd": "stats"})["t_s"]
    return counts, t1 - t0


def assert_only_what_it_reads(counts: Counter[str], dt_s: float) -> None:
    assert set(counts) - {"COMMAND_ACK", "STATUSTEXT"} <= LEFT, counts
    assert not set(UNREAD_STREAMS) & set(counts), counts
    for name, hz in READ_RATES_HZ.items():
        assert_at_rate(counts, name, hz, dt_s)
    assert_at_rate(counts, "HEARTBEAT", 1.0, dt_s)


def assert_at_rate(counts: Counter[str], name: str, hz: float, dt_s: float) -> None:
    """`name` came at `hz` over `dt_s` of simulation time: never more than that (one frame of
    slack at either end of the window), and not under 3/4 of it. A stream is sent at most once
    a tick, late if the tick is late, and never twice to catch up (as PX4's streams: no
    bursts), so a simulator kept off the CPU sends fewer, never more; 3/4 still tells 15 Hz
    from the 10 or 50 Hz of another table. Streams faster than 2 Hz are counted at --speed 1:
    at --speed 4 a tick 17 ms late on a loaded machine is a 15 Hz frame lost."""
    expected = hz * dt_s
    assert 0.75 * expected - 1 <= counts[name] <= expected + 2, (name, expected, counts)


def test_the_link_carries_only_what_it_reads_and_px4s_defaults_again_after_close():
    gcs_local = free_port()  # --speed 1: the link is counted again at PX4's 15 Hz ATTITUDE
    with run_sim("--speed", "1", "--gcs-local-base-port", str(gcs_local), vehicles=1) as sim:
        link = (LOOPBACK, gcs_local)

        async def fly() -> tuple[Counter[str], float, Counter[int]]:
            async with Counting() as gcs:
                # one request per stream at `add` (again at the first HEARTBEAT only if that
                # came before any answer)
                gcs.want_acks = len(intervals(mav))
                gcs.add(1, link)
                await asyncio.wait_for(gcs.acked.wait(), 30.0)
                await settle(sim)
                counts, dt_s = await count_window(gcs, sim)
                assert await gcs.wait_heartbeat(1, 5.0)
                return counts, dt_s, gcs.interval_acks

        counts, dt_s, acks = asyncio.run(fly())
        assert_only_what_it_reads(counts, dt_s)
        # the simulator takes a rate for what it streams, and refuses, as PX4 does, a
        # message it has no stream for; an ACK is all either answer costs
        n, simulated = len(intervals(mav)), set(PX4_NORMAL_HZ) & {*READ_RATES_HZ, *UNREAD_STREAMS}
        asks = acks.total() // n
        assert acks == {mav.MAV_RESULT_ACCEPTED: asks * len(simulated),
                        mav.MAV_RESULT_FAILED: asks * (n - len(simulated))}, acks  # fmt: skip
        # closed: the link is PX4's again, which a ground station that only speaks (asks
        # for one AUTOPILOT_VERSION, changing no rate) then gets
        peer = Peer(0)
        try:
            peer.sim_addr[1] = link
            assert peer.command(1, mav.MAV_CMD_REQUEST_MESSAGE,
                                mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0  # fmt: skip
            after, dt_s = count_window_peer(peer, sim)
        finally:
            peer.close()
    for name, hz in PX4_NORMAL_HZ.items():
        assert_at_rate(after, name, hz, dt_s)


def test_an_autopilot_that_comes_up_late_is_asked_at_its_first_heartbeat():
    gcs_local, gcs_port = free_port(), free_port()

    async def fly() -> tuple[Counter[str], float]:
        # listening where the simulator's link sends (PX4: 14550), speaking to where it
        # will be: nothing is there yet, no ACK comes, and nothing waits for one
        async with Counting((LOOPBACK, gcs_port)) as gcs:
            gcs.add(1, (LOOPBACK, gcs_local))
            with ExitStack() as stack:  # started and stopped off the event loop
                sim = await asyncio.to_thread(stack.enter_context, run_sim(
                    "--speed", "4", "--gcs-local-base-port", str(gcs_local),
                    gcs_port=gcs_port, vehicles=1))  # fmt: skip
                try:
                    gcs.want_acks = len(intervals(mav))  # those of the first HEARTBEAT
                    await asyncio.wait_for(gcs.acked.wait(), 30.0)
                    await settle(sim)  # 2.5 s at --speed 4: 20 frames of the 2 Hz streams
                    return await count_window(gcs, sim, 2 * WINDOW_S)
                finally:
                    await asyncio.to_thread(stack.close)

    counts, dt_s = asyncio.run(fly())
    assert_only_what_it_reads(counts, dt_s)


def test_closing_asks_nothing_of_an_autopilot_never_asked_and_never_raises():
    async def open_close() -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((LOOPBACK, 0))
            s.setblocking(False)
            async with GroundStation() as gcs:
                gcs.wake(s.getsockname())  # no system id: one untargeted request only
            gcs.close()  # twice is fine
            await asyncio.sleep(0.1)
            n = 0
            while True:
                try:
                    s.recv(65535)
                except BlockingIOError:
                    return n
                n += 1

    assert asyncio.run(open_close()) == 1
