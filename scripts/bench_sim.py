"""Cost of `cpf sim`: CPU time of the simulator process over wall time, with a flying fleet.

Starts `cpf sim --vehicles N` on free ports, plays a ground station on every offboard port
(arm, take off, then stream position setpoints at 20 Hz like MAVSDK), and after the climb
measures the simulator's own user+system CPU time over a window of wall time. Prints the
figures; the issue's budget is 10 vehicles at 250 Hz under 50 % of one core.

    scripts/bench-sim [--vehicles 10] [--seconds 20] [--physics-rate 250]
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import socket
import subprocess
import sys
import time

from pymavlink.dialects.v20 import common as mav

from agent.netutil import LOOPBACK, free_port, free_udp_block


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/bench-sim")
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--physics-rate", type=float, default=250.0)
    args = ap.parse_args(argv)
    n = args.vehicles
    base = free_udp_block(n)
    gcs_port = free_port()
    socks = []
    for k in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, base + k))
        s.setblocking(False)
        socks.append(s)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((LOOPBACK, gcs_port))
    gcs.setblocking(False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "sim", "--vehicles", str(n),
         "--offboard-base-port", str(base), "--gcs-port", str(gcs_port),
         "--physics-rate", str(args.physics_rate)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        ready = [proc.stdout.readline() for _ in range(n + 1)]
        if not ready[-1].startswith("sim ready"):
            print("simulator did not start:", ready, proc.stderr.read(), file=sys.stderr)
            return 1
        gcs_mav = mav.MAVLink(None, srcSystem=245, srcComponent=190)
        peers: dict[int, tuple[str, int]] = {}
        rx = {"msgs": 0}

        def drain(wait_s: float) -> None:
            r, _, _ = select.select([*socks, gcs], [], [], wait_s)
            for s in r:
                while True:
                    try:
                        data, addr = s.recvfrom(65535)
                    except BlockingIOError:
                        break
                    rx["msgs"] += 1
                    if s is not gcs:
                        peers[socks.index(s)] = addr

        def to_all(make) -> None:
            for k, s in enumerate(socks):
                if k in peers:
                    s.sendto(make(k + 1).pack(gcs_mav), peers[k])

        t_end = time.monotonic() + 5.0
        while len(peers) < n and time.monotonic() < t_end:
            drain(0.1)
        def cmd(c, *p):
            return lambda sysid: gcs_mav.command_long_encode(sysid, 1, c, 0, *p)

        to_all(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0))
        drain(0.2)
        to_all(cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"),
                   float("nan"), float("nan")))  # fmt: skip

        def setpoint(sysid: int):
            return gcs_mav.set_position_target_local_ned_encode(
                0, sysid, 1, 1, 0x9F8, 2.0, 1.0, -5.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0
            )

        def stream(seconds: float) -> None:
            t_stop = time.monotonic() + seconds
            next_sp = time.monotonic()
            while time.monotonic() < t_stop:
                if time.monotonic() >= next_sp:
                    to_all(setpoint)
                    next_sp += 0.05
                drain(0.01)

        stream(4.0)
        to_all(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0, 0, 0, 0, 0))
        stream(2.0)
        cpu0, wall0 = _cpu_s(proc.pid), time.monotonic()
        stream(args.seconds)
        cpu1, wall1 = _cpu_s(proc.pid), time.monotonic()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            err = ""
        for s in [*socks, gcs]:
            s.close()
    frac = (cpu1 - cpu0) / (wall1 - wall0)
    stopped = [line for line in err.splitlines() if line.startswith("sim stopped")]
    print(f"vehicles={n} physics_hz={args.physics_rate:g} window_s={wall1 - wall0:.1f} "
          f"sim_cpu_s={cpu1 - cpu0:.2f} cpu_per_wall={100 * frac:.1f}% of one core "
          f"datagrams_received_by_bench={rx['msgs']} exit={proc.returncode}")  # fmt: skip
    if stopped:
        print(stopped[0][:400])
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
