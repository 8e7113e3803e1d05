"""The agent's MAVSDK link asks for the telemetry it uses and stops what it does not read.

A real `cpf sim` process and a real `MavsdkVehicle`, with a UDP tap between them on loopback
that counts every message the simulator sends on the agent's link. After `connect()`, the
link carries LOCAL_POSITION_NED at the control rate (20 Hz here, for a 20 Hz mission; PX4's
onboard default is 30 Hz; at most 50 Hz whatever the control rate) and none of the streams
MAVSDK would parse for nobody (ATTITUDE at 100 Hz, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT,
GPS_RAW_INT, VFR_HUD). Rates are judged against SYS_STATUS, which keeps PX4's 5 Hz: both are
scheduled in simulation time, so the ratio does not depend on the machine's load.
"""

from __future__ import annotations

import asyncio
import select
import socket
import threading
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as mav
from sim_process import run_sim

from agent.netutil import LOOPBACK, free_port
from agent.runtime.coordinate import MAX_EXTRAPOLATION_S
from agent.runtime.link import MIN_POSITION_RATE_HZ, POSITION_RATE_HZ, position_rate_hz
from agent.runtime.mavsdk_telemetry import STOPPED_STREAMS
from agent.runtime.vehicle import MavsdkVehicle

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


class Tap:
    """Forwards datagrams between the simulator (which sends to `port`) and a MAVSDK
    listening on `client_port`, counting the simulator's messages by name while `counting`."""

    def __init__(self, port: int, client_port: int) -> None:
        self.outer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.outer.bind((LOOPBACK, port))
        self.inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.inner.bind((LOOPBACK, 0))
        self.client = (LOOPBACK, client_port)
        self.sim_addr: tuple[str, int] | None = None
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.counts: Counter[str] = Counter()
        self.counting = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tap", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.outer, self.inner], [], [], 0.1)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if sock is self.outer:
                    self.sim_addr = addr
                    self.inner.sendto(data, self.client)
                    if self.counting:
                        for m in self.parser.parse_buffer(data) or []:
                            self.counts[m.get_type()] += 1
                elif self.sim_addr is not None:
                    self.outer.sendto(data, self.sim_addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.outer.close()
        self.inner.close()


async def test_link_streams_the_position_at_the_rate_asked_and_nothing_unread():
    with run_sim("--speed", "2") as sim:  # the rates are in simulation time: 4 s counted in 2
        client_port = free_port()
        tap = Tap(sim.port(0), client_port)
        url = f"udpin://{LOOPBACK}:{client_port}"
        vehicle = MavsdkVehicle(url, own_system_id=203)
        try:
            await vehicle.connect(20.0, position_rate_hz(20.0))
            # The simulator has every stream the agent stops but HIGHRES_IMU, ODOMETRY and
            # ALTITUDE, and refuses a rate for a message it does not send.
            unsimulated = {"set_rate_imu", "set_rate_odometry", "set_rate_altitude"}
            expected = {"set_rate_position_velocity_ned"}
            expected |= {s for s, _, _ in STOPPED_STREAMS if s not in unsimulated}
            accepted = {s for s, result in vehicle.stream_rates.items() if result == "ok"}
            assert accepted == expected, vehicle.stream_rates
            await asyncio.sleep(0.5)  # frames already in flight when the last ack came
            tap.counts.clear()
            tap.counting = True
            await asyncio.sleep(2.0)
            tap.counting = False
            counts = dict(tap.counts)
            assert vehicle.state.pos_samples > 0
            assert vehicle.systems_heard() == 1  # the simulated autopilot, nothing else
        finally:
            await vehicle.close()
            tap.close()
    stopped = {name for _, name, _ in STOPPED_STREAMS}
    assert not stopped & set(counts), counts
    # LOCAL_POSITION_NED at 20 Hz against SYS_STATUS at 5 Hz: 4 (PX4's default 30 Hz: 6).
    assert counts.get("SYS_STATUS", 0) >= 10, counts
    ratio = counts.get("LOCAL_POSITION_NED", 0) / counts["SYS_STATUS"]
    assert ratio == pytest.approx(20.0 / 5.0, rel=0.15), counts
    for still in ("HEARTBEAT", "EXTENDED_SYS_STATE", "SYS_STATUS"):  # what the agent reads
        assert counts.get(still, 0) > 0, counts


def test_position_is_asked_at_half_the_control_rate_between_twenty_and_fifty_hertz():
    assert [position_rate_hz(hz) for hz in (20.0, 40.0, 50.0, 80.0)] == [20.0, 20.0, 25.0, 40.0]
    assert position_rate_hz(500.0) == POSITION_RATE_HZ == 50.0  # a faster loop extrapolates
    # A slower loop still gets samples young enough for the loop to carry them forward.
    assert position_rate_hz(5.0) == MIN_POSITION_RATE_HZ == 20.0
    assert 1.0 / MIN_POSITION_RATE_HZ <= MAX_EXTRAPOLATION_S / 2
