"""Safety paths of `cpf agent` against the bundled simulator: real processes, real UDP MAVLink,
real Zenoh, every process stopped by PID. The rigs fly at the same time (one flight of wall time):

- fatal: an unexpected error in the control loop (SIGUSR2 with --fault-injection) mid-flight;
- stall: the event loop blocked (SIGUSR1 with --fault-injection) mid-flight, the watchdog holds;
- takeoff: SIGTERM while the vehicle is taking off;
- fence: a geofence the planned trajectory leaves, so the agent refuses to arm.

The fatal and stall rigs relay the vehicle's MAVLink through a tap in this process that
records, in order, the vehicle's flight mode (its heartbeats), each setpoint the agent sends and
its commands to HOLD: on the wire, no setpoint follows the agent's command to hold. (MAVSDK 4.1
itself stops resending once a heartbeat shows the vehicle out of OFFBOARD; the agent no longer
relies on that, which matters when the HOLD is refused or its heartbeat does not arrive.)
"""

from __future__ import annotations

import select
import signal
import socket
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from agent_util import Rig, fly_concurrently, gone, result

from agent.netutil import free_udp_block

PAIR = Path(__file__).parent / "missions" / "pair.toml"
pytestmark = pytest.mark.integration

HOLD = 4 << 16 | 3 << 24  # PX4 custom_mode of AUTO.LOITER (DO_SET_MODE main 4, sub 3)
OFFBOARD = 6 << 16


class MavlinkTap:
    """A UDP relay between the simulator (which sends to `sim_port`) and an agent listening on
    `agent_port`; `log` is what crossed it in order: ("mode", custom_mode) for the vehicle's
    heartbeats, ("setpoint", None) for each SET_POSITION_TARGET_LOCAL_NED of the agent and
    ("hold", None) for each command of the agent to switch to HOLD.
    It runs on its own thread: the rigs' event loop also makes blocking calls (`Rig.armed`)."""

    def __init__(self, sim_port: int, agent_port: int) -> None:
        self.sim_port, self.agent_port = sim_port, agent_port
        self.log: list[tuple[str, int | None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-tap", daemon=True)
        self._sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._agent_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    async def start(self) -> MavlinkTap:
        self._sim_sock.bind(("127.0.0.1", self.sim_port))
        self._agent_sock.bind(("127.0.0.1", 0))
        self._thread.start()
        return self

    def _run(self) -> None:
        from pymavlink.dialects.v20 import common as mav

        parsers = {self._sim_sock: mav.MAVLink(None), self._agent_sock: mav.MAVLink(None)}
        for parser in parsers.values():
            parser.robust_parsing = True
        sim_addr = None
        while not self._stop.is_set():
            readable, _, _ = select.select(list(parsers), [], [], 0.2)
            for sock in readable:
                data, addr = sock.recvfrom(65535)
                if sock is self._sim_sock:
                    sim_addr = addr
                    self._agent_sock.sendto(data, ("127.0.0.1", self.agent_port))
                elif sim_addr is not None:
                    self._sim_sock.sendto(data, sim_addr)
                for msg in parsers[sock].parse_buffer(data) or []:
                    kind = msg.get_type()
                    if sock is self._sim_sock and kind == "HEARTBEAT":
                        self.log.append(("mode", msg.custom_mode))
                    elif sock is self._agent_sock and kind == "SET_POSITION_TARGET_LOCAL_NED":
                        self.log.append(("setpoint", None))
                    elif (
                        sock is self._agent_sock
                        and kind == "COMMAND_LONG"
                        and msg.command == mav.MAV_CMD_DO_SET_MODE
                        and (msg.param2, msg.param3) == (4, 3)
                    ):
                        self.log.append(("hold", None))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sim_sock.close()
        self._agent_sock.close()

    def setpoints_after_hold(self) -> tuple[int, int]:
        """(setpoints before, setpoints after) the agent's first command to HOLD once the
        vehicle was in OFFBOARD; asserts that the vehicle then reported HOLD."""
        seen_offboard, asked, held, before, after = False, False, False, 0, 0
        for what, mode in self.log:
            if what == "mode":
                seen_offboard |= mode == OFFBOARD
                held |= asked and mode == HOLD
            elif what == "hold":
                asked |= seen_offboard
            elif asked:
                after += 1
            else:
                before += 1
        assert held, "the agent never held the vehicle from OFFBOARD"
        return before, after


@dataclass
class SafetyRig(Rig):
    """A `Rig` whose agents optionally talk to the simulator through a MAVLink tap."""

    tap: bool = False
    taps: dict[int, MavlinkTap] = field(default_factory=dict)

    async def link_port(self, vid: int, sim_port: int) -> int:
        if not self.tap:
            return sim_port
        port = free_udp_block(1)
        self.taps[vid] = await MavlinkTap(sim_port, port).start()
        return port

    def stop(self) -> None:
        super().stop()
        for tap in self.taps.values():
            tap.close()


async def _start_when_ready(rig: Rig) -> None:
    from test_agent_flight import _operator

    await rig.wait_until(lambda: "READY" in rig.transitions(1), 150, "READY")
    await _operator(rig, "start")


async def _mid_flight_fault(out: Path, sig: int) -> dict:
    rig = await SafetyRig(out, PAIR, (1,), args=["--fault-injection"], tap=True).start()
    try:
        await _start_when_ready(rig)
        await rig.wait_until(lambda: rig.flight_t_s(1) >= 3.0, 60, "3 s of coordinated flight")
        rig.signal_agent(1, sig)
        codes = await rig.wait_agents(90)
        return {"rig": rig, "codes": codes, "armed": rig.armed(1)}
    finally:
        rig.stop()


async def _fatal(out: Path) -> dict:
    return await _mid_flight_fault(out, signal.SIGUSR2)


async def _stall(out: Path) -> dict:
    return await _mid_flight_fault(out, signal.SIGUSR1)


async def _takeoff(out: Path) -> dict:
    rig = await SafetyRig(out, PAIR, (1,)).start()
    try:
        await rig.wait_until(lambda: "TAKEOFF" in rig.transitions(1), 150, "TAKEOFF")
        rig.signal_agent(1)
        codes = await rig.wait_agents(90)
        return {"rig": rig, "codes": codes, "armed": rig.armed(1)}
    finally:
        rig.stop()


async def _fence(out: Path) -> dict:
    # pair.toml flies vehicle 1 from 0 to 30 m north of the mission origin.
    fence = "[safety]\ngeofence_radius_m = 20.0\n"
    rig = await SafetyRig(out, PAIR, (1,), agent_extra=fence).start()
    try:
        codes = await rig.wait_agents(90)
        return {"rig": rig, "codes": codes, "armed": rig.armed(1)}
    finally:
        rig.stop()


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    runs = {"fatal": _fatal, "stall": _stall, "takeoff": _takeoff, "fence": _fence}
    return fly_concurrently(tmp_path_factory.mktemp("safety"), runs)


def test_unexpected_error_mid_flight_logs_it_holds_and_lands(flights):
    r = result(flights, "fatal")
    rig = r["rig"]
    events = rig.events(1)
    fatal = [e for e in events if e["event"] == "fatal_error"]
    assert len(fatal) == 1
    assert fatal[0]["why"] == "RuntimeError: injected fault (SIGUSR2)"
    assert "Traceback" in fatal[0]["traceback"] and "_check" in fatal[0]["traceback"]
    abort = [e for e in events if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "fatal" and abort["from"] == "COORDINATING"
    assert rig.transitions(1)[-3:] == ["ABORT", "LAND", "DONE"]
    assert r["codes"] == {1: 1}
    assert r["armed"] is False  # the simulator says: landed and disarmed
    assert all(gone(pid) for pid in rig.pids())


def test_unexpected_error_stops_the_setpoint_stream_before_landing(flights):
    rig = result(flights, "fatal")["rig"]
    before, after = rig.taps[1].setpoints_after_hold()
    assert before > 0
    assert after == 0  # the stream was stopped before the command to hold, not after


def test_stalled_event_loop_is_held_by_the_watchdog(flights):
    r = result(flights, "stall")
    rig = r["rig"]
    events = rig.events(1)
    fired = [e for e in events if e["event"] == "watchdog"]
    assert len(fired) == 1 and fired[0]["hold_acknowledged"] is True
    abort = [e for e in events if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "stall"
    assert rig.transitions(1)[-4:] == ["COORDINATING", "ABORT", "LAND", "DONE"]
    assert r["codes"] == {1: 1}
    assert r["armed"] is False


def test_watchdog_hold_stops_the_setpoint_stream(flights):
    rig = result(flights, "stall")["rig"]
    before, after = rig.taps[1].setpoints_after_hold()
    assert before > 0
    assert after == 0  # held by the watchdog while the loop was blocked, and stays so


def test_sigterm_during_takeoff_lands_and_disarms(flights):
    r = result(flights, "takeoff")
    rig = r["rig"]
    abort = [e for e in rig.events(1) if e.get("to") == "ABORT"][0]
    assert abort["from"] == "TAKEOFF" and abort["kind"] == "shutdown"
    assert rig.transitions(1)[-3:] == ["ABORT", "LAND", "DONE"]
    assert r["codes"] == {1: 0}
    assert r["armed"] is False  # not left climbing or hovering after the takeoff
    assert all(gone(pid) for pid in rig.pids())


def test_trajectory_outside_the_geofence_is_refused_before_arming(flights):
    r = result(flights, "fence")
    rig = r["rig"]
    abort = [e for e in rig.events(1) if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "preflight" and abort["from"] == "HEALTH"
    assert abort["why"] == (
        "refusing to arm: the planned trajectory reaches 30.0 m from the mission origin, "
        "outside geofence_radius_m = 20"
    )
    assert "ARM" not in rig.transitions(1)
    assert rig.transitions(1)[-2:] == ["ABORT", "DONE"]
    assert r["codes"] == {1: 1}
    assert r["armed"] is False  # never armed
