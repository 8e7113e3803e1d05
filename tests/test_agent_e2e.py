"""The agent's real-process layer: one `cpf agent` flight through real processes (a Zenoh
router, the bundled simulator over real UDP MAVLink, real MAVSDK), every process stopped by
PID. Every other agent behaviour is tested in process on virtual time; this rig keeps what only
real processes show, and pays for one flight:

- the shipped SITL agent file (configs/sim/paper-1.toml, pointed at the simulator and router on
  ports the test picked) takes the README's START, signed by `cpf mission start --key-file
  configs/keys/DEMO-INSECURE-sim-only.key`, and coordinates;
- then its event loop really stalls (SIGUSR1 with --fault-injection: a blocking sleep past the
  watchdog's timeout) and the watchdog thread, on real time, holds the vehicle through MAVSDK
  while the loop is blocked; the agent then aborts (kind stall) and lands the vehicle. Once
  PX4 is landing it, two SIGTERMs stop the agent's wait for touchdown (a 20 m descent that the
  in-process tests and the paper fleet end to end already cover).

The agent talks to the simulator through a MAVLink tap in this process (its own thread) that
records, in order, the vehicle's flight mode (its heartbeats), each setpoint the agent sends and
its commands to HOLD: on the wire, no setpoint follows the agent's command to hold. (MAVSDK 4.1
itself stops resending once a heartbeat shows the vehicle out of OFFBOARD; the agent does not
rely on that, which matters when the HOLD is refused or its heartbeat does not arrive.)
"""

from __future__ import annotations

import asyncio
import select
import signal
import socket
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from agent_util import Rig, gone

from agent.fleet import CPF
from agent.netutil import free_udp_block

ROOT = Path(__file__).parents[1]
PAPER = ROOT / "configs" / "missions" / "paper.toml"
SHIPPED = ROOT / "configs" / "sim" / "paper-1.toml"
DEMO_KEY = ROOT / "configs" / "keys" / "DEMO-INSECURE-sim-only.key"
pytestmark = pytest.mark.e2e

HOLD = 4 << 16 | 3 << 24  # PX4 custom_mode of AUTO.LOITER (DO_SET_MODE main 4, sub 3)
OFFBOARD = 6 << 16


class MavlinkTap:
    """A UDP relay between the simulator (which sends to `sim_port`) and an agent listening on
    `agent_port`; `log` is what crossed it in order: ("mode", custom_mode) for the vehicle's
    heartbeats, ("setpoint", None) for each SET_POSITION_TARGET_LOCAL_NED of the agent and
    ("hold", None) for each command of the agent to switch to HOLD. On its own thread, so the
    test's event loop never blocks on it."""

    def __init__(self, sim_port: int, agent_port: int) -> None:
        self.sim_port, self.agent_port = sim_port, agent_port
        self.log: list[tuple[str, int | None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-tap", daemon=True)
        self._sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._agent_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def start(self) -> MavlinkTap:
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
class TappedRig(Rig):
    """A `Rig` whose agent talks to the simulator through a `MavlinkTap`."""

    taps: dict[int, MavlinkTap] = field(default_factory=dict)

    async def link_port(self, vid: int, sim_port: int) -> int:
        port = free_udp_block(1)
        self.taps[vid] = MavlinkTap(sim_port, port).start()
        return port

    def stop(self) -> None:
        super().stop()
        for tap in self.taps.values():
            tap.close()


async def _readme_start(rig: Rig) -> subprocess.CompletedProcess:
    """The README's `cpf mission start`, with the demo key, on the rig's router."""
    proc = await asyncio.create_subprocess_exec(
        *CPF, "mission", "start", str(PAPER), "--connect", rig.router, "--key-file",
        str(DEMO_KEY), "--in-s", "1", stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode is not None
    return subprocess.CompletedProcess([], proc.returncode, out.decode(), err.decode())


async def _flight(out: Path) -> dict:
    rig = TappedRig(out, PAPER, (1,), agent_config=SHIPPED, args=["--fault-injection"])
    await rig.start()
    try:
        await rig.wait_until(lambda: "READY" in rig.transitions(1), 150, "READY")
        start = await _readme_start(rig)
        await rig.wait_until(lambda: rig.flight_t_s(1) >= 1.0, 60, "1 s of coordinated flight")
        rig.signal_agent(1, signal.SIGUSR1)  # the event loop blocks past the watchdog
        await rig.wait_until(lambda: "LAND" in rig.transitions(1), 60, "LAND")
        sim = await _sim_until(rig, lambda v: v["mode"] == "LAND", 30, "the vehicle in LAND")
        # PX4 is landing it: stop waiting for touchdown (a second signal), so the rig pays
        # for one flight, not for a 20 m descent; landing to the ground and the agent seeing
        # it are tested in process (the same code) and by the paper fleet end to end.
        for n in (1, 2):
            rig.signal_agent(1, signal.SIGTERM)
            await rig.wait_until(lambda n=n: _count(rig, "signal") >= n, 30, f"signal {n}")
        codes = await rig.wait_agents(60)
        return {"rig": rig, "codes": codes, "start": start, "sim": sim}
    finally:
        await asyncio.to_thread(rig.stop)


def _count(rig: Rig, event: str) -> int:
    return sum(1 for e in rig.events(1) if e["event"] == event)


async def _sim_until(rig: Rig, predicate, timeout_s: float, what: str) -> dict:
    """The simulator's own state of vehicle 1, once `predicate` holds for it."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not predicate(vehicle := await asyncio.to_thread(rig.sim_vehicle, 1)):
        assert asyncio.get_running_loop().time() < deadline, f"{what}: {vehicle}"
        await asyncio.sleep(0.2)
    return vehicle


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return asyncio.run(_flight(tmp_path_factory.mktemp("e2e")))


def test_shipped_sitl_agent_file_takes_the_readme_start(flight):
    """configs/sim/paper-1.toml accepts the START that `cpf mission start --key-file
    configs/keys/...` signs, and coordinates."""
    start, rig = flight["start"], flight["rig"]
    assert start.returncode == 0, start.stderr
    assert "agents alive: 1" in start.stdout
    coordinating = [e for e in rig.events(1) if e.get("to") == "COORDINATING"]
    assert len(coordinating) == 1 and coordinating[0]["start_from"] == 0  # the operator's
    assert rig.transitions(1)[-1] == "DONE"
    assert all(gone(pid) for pid in rig.pids())


def test_stalled_event_loop_is_held_by_the_watchdog(flight):
    rig = flight["rig"]
    events = rig.events(1)
    (stall,) = [e for e in events if e["event"] == "stall_injected"]
    fired = [e for e in events if e["event"] == "watchdog"]
    assert len(fired) == 1 and fired[0]["hold_acknowledged"] is True
    assert 1.0 < fired[0]["stalled_s"] < stall["stall_s"]  # while the loop was still blocked
    abort = [e for e in events if e.get("to") == "ABORT"][0]
    assert abort["kind"] == "stall"
    assert rig.transitions(1)[-4:] == ["COORDINATING", "ABORT", "LAND", "DONE"]
    assert flight["codes"] == {1: 1}
    sim = flight["sim"]  # the simulator's own state: PX4 landing it, on the agent's LAND
    assert sim["mode"] == "LAND" and sim["armed"] is True, sim
    assert [e["event"] for e in events if e["event"] == "land_not_awaited"] == ["land_not_awaited"]


def test_watchdog_hold_stops_the_setpoint_stream(flight):
    rig = flight["rig"]
    before, after = rig.taps[1].setpoints_after_hold()
    assert before > 0
    assert after == 0  # held by the watchdog while the loop was blocked, and stays so
