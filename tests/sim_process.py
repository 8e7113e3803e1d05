"""Start `cpf sim` as a real process on free loopback ports, and stop it by its PID."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from agent.netutil import LOOPBACK, free_port, free_udp_block

_VEHICLE = re.compile(r"vehicle (\d+) sysid=(\d+) .* home=([-\d.]+),([-\d.]+),([-\d.]+)")


@dataclass
class SimProcess:
    proc: subprocess.Popen
    offboard_base_port: int
    gcs_port: int
    control_port: int
    homes: dict[int, tuple[float, float, float]]  # sysid → (lat_deg, lon_deg, alt_m)
    stopped: str = ""

    def port(self, k: int) -> int:
        return self.offboard_base_port + k

    def wait_sim_time(self, t_s: float, timeout_s: float = 30.0) -> dict:
        """Poll the control channel until simulation time reaches `t_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            stats = self.control({"cmd": "stats"})
            if stats["t_s"] >= t_s:
                return stats
            time.sleep(0.05)
        raise TimeoutError(f"simulation time did not reach {t_s} s")

    def control(self, request: dict | list | bytes, timeout_s: float = 5.0) -> dict:
        """One request (JSON-encoded unless already bytes) → the reply."""
        data = request if isinstance(request, bytes) else json.dumps(request).encode()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(data, (LOOPBACK, self.control_port))
            data, _ = s.recvfrom(65535)
        return json.loads(data)

    async def control_async(self, request: dict, timeout_s: float = 5.0) -> dict:
        """`control` without blocking the event loop (nor a thread of MAVSDK's executor)."""
        loop = asyncio.get_running_loop()
        reply: asyncio.Future[dict] = loop.create_future()

        class _Reply(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr) -> None:
                if not reply.done():
                    reply.set_result(json.loads(data))

        transport, _ = await loop.create_datagram_endpoint(
            _Reply, remote_addr=(LOOPBACK, self.control_port)
        )
        try:
            transport.sendto(json.dumps(request).encode())
            async with asyncio.timeout(timeout_s):
                return await reply
        finally:
            transport.close()

    async def truth(self, sysid: int = 1) -> tuple[float, list[float], list[float]]:
        """(simulation time s, position NED m, velocity NED m/s) of one vehicle, one snapshot."""
        stats = await self.control_async({"cmd": "stats"})
        v = stats["vehicles"][str(sysid)]
        return stats["t_s"], v["pos_ned_m"], v["vel_ned_m_s"]

    def stop(self) -> int:
        """SIGINT, then wait; kill only if it does not end by itself. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            _, err = self.proc.communicate(timeout=10)
            self.stopped += err or ""
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
        return self.proc.returncode


@contextmanager
def run_sim(
    *extra: str,
    vehicles: int = 1,
    gcs_port: int | None = None,
    offboard_base_port: int | None = None,
) -> Iterator[SimProcess]:
    """`cpf sim` with `extra` arguments (`--vehicles N` unless they give --fleet or --mission)
    on free ports, or sending to `offboard_base_port` + k if given; stopped by PID on exit."""
    base = offboard_base_port or free_udp_block(vehicles)
    gcs = gcs_port or free_port()
    control = free_port()
    args = ["--offboard-base-port", str(base), "--gcs-port", str(gcs), "--control-port",
            str(control), *extra]  # fmt: skip
    if "--fleet" not in extra and "--mission" not in extra:
        args = ["--vehicles", str(vehicles), *args]
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "sim", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    sim = SimProcess(proc, base, gcs, control, {})
    try:
        while True:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"cpf sim ended early: {proc.stderr.read()}")
            m = _VEHICLE.match(line)
            if m:
                sim.homes[int(m[2])] = (float(m[3]), float(m[4]), float(m[5]))
            if line.startswith("sim ready"):
                break
        yield sim
    finally:
        sim.stop()
