"""Cost of `cpf sim`: CPU time of the simulator process over wall time, with a flying fleet.

For each fleet size N: starts `cpf sim --vehicles N` on free ports and plays the agents on
every offboard port as MAVSDK does for them (LOCAL_POSITION_NED at 50 Hz by
SET_MESSAGE_INTERVAL, arm, take off, then position setpoints at `--setpoint-hz` and OFFBOARD;
all vehicles' setpoints at once, or with `--stagger` each at its own phase, as agents in
processes of their own send them);
after the climb it measures the simulator's own user+system CPU time over a window of wall
time. Prints % of one core in all and per vehicle, how often it was woken (voluntary context
switches a second: its ticks, and datagrams if it wakes for them), the datagrams it sent
per second, and the machine's load (1-minute load average, cores) beside them: on a shared
machine the figure moves with the load. By default the ground-station port is left unbound
and nobody trims the streams (`--gcs-listener` binds it, as a QGroundControl would);
`--as-fleet` plays what `cpf fleet --sim` asks: the agents' unread streams stopped, the
ground station's requests (agent.gcsstreams) on each GCS link.

    scripts/bench-sim [--vehicles 5,20] [--seconds 20] [--physics-rate 250] [--off NAMES]
                      [--as-fleet] [--stagger] [--in-process]
"""

from __future__ import annotations

import argparse
import json
import math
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


def _wakeups(pid: int) -> int:
    """The process's voluntary context switches: each time it slept and was woken."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("voluntary_ctxt_switches:"):
                return int(line.split()[1])
    return 0


def _load() -> str:
    with open("/proc/loadavg") as f:
        return f.read().split()[0]


def measure(n: int, seconds: float, physics_rate: float, setpoint_hz: float,
            gcs_listener: bool, off: list[str], as_fleet: bool = False,
            stagger: bool = False) -> dict:  # fmt: skip
    base = free_udp_block(n)
    gcs_port = free_port()
    socks = []
    for k in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, base + k))
        s.setblocking(False)
        socks.append(s)
    listen = list(socks)
    if gcs_listener:
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind((LOOPBACK, gcs_port))
        gcs.setblocking(False)
        listen.append(gcs)
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "sim", "--vehicles", str(n),
         "--offboard-base-port", str(base), "--gcs-port", str(gcs_port),
         "--physics-rate", str(physics_rate)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    out: dict = {"vehicles": n}
    try:
        assert proc.stdout is not None
        ready = [proc.stdout.readline() for _ in range(n + 1)]
        if not ready[-1].startswith("sim ready"):
            raise RuntimeError(f"simulator did not start: {ready}")
        client = mav.MAVLink(None, srcSystem=245, srcComponent=190)
        peers: dict[int, tuple[str, int]] = {}
        rx = {"offboard": 0}
        gcs_peers: dict[int, tuple[str, int]] = {}  # system id → its GCS link's address

        def drain(wait_s: float) -> None:
            r, _, _ = select.select(listen, [], [], wait_s)
            for s in r:
                while True:
                    try:
                        data, addr = s.recvfrom(65535)
                    except BlockingIOError:
                        break
                    if s in socks:
                        rx["offboard"] += 1
                        peers[socks.index(s)] = addr
                    elif data[:1] == b"\xfd" and len(data) > 5:
                        gcs_peers[data[5]] = addr  # MAVLink 2: the sender's system id

        def to_all(make) -> None:
            for k, s in enumerate(socks):
                if k in peers:
                    s.sendto(make(k + 1).pack(client), peers[k])

        t_end = time.monotonic() + 10.0
        while len(peers) < n and time.monotonic() < t_end:
            drain(0.1)

        def cmd(c, *p):
            return lambda sysid: client.command_long_encode(sysid, 1, c, 0, *p)

        nan = float("nan")
        to_all(cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                   20000, 0, 0, 0, 0, 0))  # fmt: skip
        for name in off:  # streams this client does not use: SET_MESSAGE_INTERVAL -1
            to_all(cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(mav, f"MAVLINK_MSG_ID_{name}"),
                       -1, 0, 0, 0, 0, 0))  # fmt: skip
        if as_fleet:  # and cpf fleet's ground station asks each GCS link what it asks
            from agent.gcsstreams import intervals

            t_end = time.monotonic() + 5.0
            while len(gcs_peers) < n and time.monotonic() < t_end:
                drain(0.1)
            for sysid, addr in gcs_peers.items():
                for msg_id, us in intervals(mav):
                    gcs.sendto(cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us, 0, 0, 0, 0,
                                   0)(sysid).pack(client), addr)  # fmt: skip
        to_all(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0))
        drain(0.2)
        to_all(cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan))

        def setpoint(sysid: int):
            return client.set_position_target_local_ned_encode(
                0, sysid, 1, 1, 0x9F8, 2.0, 1.0, -5.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0
            )

        period = 1.0 / setpoint_hz
        phase = [k * period / n if stagger else 0.0 for k in range(n)]

        def stream(secs: float) -> None:
            t0 = time.monotonic()
            next_sp = [t0 + ph for ph in phase]
            while (now := time.monotonic()) < t0 + secs:
                for k in range(n):
                    if now >= next_sp[k]:
                        if k in peers:
                            socks[k].sendto(setpoint(k + 1).pack(client), peers[k])
                        next_sp[k] += period
                drain(max(0.0, min(0.005, min(next_sp) - time.monotonic())))

        stream(4.0)
        to_all(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0, 0, 0, 0, 0))
        stream(2.0)
        load0 = _load()
        rx0 = rx["offboard"]
        cpu0, wall0, wake0 = _cpu_s(proc.pid), time.monotonic(), _wakeups(proc.pid)
        stream(seconds)
        cpu1, wall1, wake1 = _cpu_s(proc.pid), time.monotonic(), _wakeups(proc.pid)
        out["wakeups_per_s"] = (wake1 - wake0) / (wall1 - wall0)
        out["load"] = f"{load0}..{_load()}"
        out["offboard_rx_per_s"] = (rx["offboard"] - rx0) / (wall1 - wall0)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            err = ""
        for s in listen:
            s.close()
    out["window_s"] = wall1 - wall0
    out["cpu_frac"] = (cpu1 - cpu0) / (wall1 - wall0)
    out["exit"] = proc.returncode
    stopped = [line for line in err.splitlines() if line.startswith("sim stopped ")]
    stats = json.loads(stopped[0][len("sim stopped "):]) if stopped else {}
    out["overruns"] = stats.get("overruns", "?")  # the simulator fell behind and skipped ahead
    t_s = stats.get("t_s") or math.nan
    tx = sum(v.get("tx", 0) for v in stats.get("vehicles", {}).values())
    out["tx_per_s"] = tx / t_s / n  # both links, the whole run
    return out


def in_process(n: int, seconds: float, physics_rate: float) -> tuple[float, float, float]:
    """The same fleet hovering in this process, physics and streams timed apart in CPU time
    (little moved by the machine's load): (% of a core per vehicle for physics, for the
    streams, datagrams per second per vehicle). The links send to sockets bound here."""
    from protocol.frames import Geodetic
    from sim.config import FleetConfig, line_fleet
    from sim.fleet import Fleet

    origin = Geodetic(47.397742, 8.545594, 488.0)
    base, gcs_port = free_udp_block(n), free_port()
    sinks = []
    for port in [*range(base, base + n), gcs_port]:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, port))
        s.setblocking(False)
        sinks.append(s)
    fleet = Fleet(FleetConfig(vehicles=line_fleet(n, origin), origin=origin,
                              offboard_base_port=base, gcs_port=gcs_port,
                              physics_rate_hz=physics_rate))  # fmt: skip
    try:
        for ep in fleet.endpoints:
            ep.vehicle.arm(0.0, False)
            ep.vehicle.takeoff(0.0, 5.0)
        fleet.advance(8.0)
        fleet.send_due()
        tx0 = sum(ep.counters["tx"] for ep in fleet.endpoints)
        physics = streams = 0.0
        end = fleet.t_s + seconds
        while fleet.t_s < end:  # the simulator's loop: 10 ms ticks
            t0 = time.process_time()
            fleet.advance(fleet.t_s + 0.01)
            t1 = time.process_time()
            fleet.send_due()
            physics, streams = physics + t1 - t0, streams + time.process_time() - t1
            for s in sinks:
                while True:
                    try:
                        s.recv(65535)
                    except BlockingIOError:
                        break
        tx = sum(ep.counters["tx"] for ep in fleet.endpoints) - tx0
    finally:
        fleet.close()
        for s in sinks:
            s.close()
    per = seconds * n / 100
    return physics / per, streams / per, tx / seconds / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/bench-sim")
    ap.add_argument("--vehicles", default="5,20", help="fleet sizes, comma-separated")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--physics-rate", type=float, default=250.0)
    ap.add_argument("--setpoint-hz", type=float, default=50.0, help="the agents' tick rate")
    ap.add_argument("--gcs-listener", action="store_true")
    ap.add_argument("--as-fleet", action="store_true",
                    help="the clients ask what cpf fleet's agents and ground station ask: the "
                         "agents' unread streams stopped, the GCS link trimmed (agent.gcsstreams)")
    ap.add_argument("--stagger", action="store_true",
                    help="each vehicle's setpoints at its own phase of the period, as separate "
                         "agent processes send them (default: all vehicles' at once)")
    ap.add_argument("--in-process", action="store_true",
                    help="also time physics and streams apart in this process")
    ap.add_argument("--off", default="", metavar="NAMES",
                    help="streams the clients turn off, e.g. ATTITUDE,ATTITUDE_QUATERNION")
    args = ap.parse_args(argv)
    sizes = [int(v) for v in args.vehicles.split(",") if v.strip()]
    cores = os.cpu_count()
    failed = 0
    for n in sizes:
        off = [s.strip().upper() for s in args.off.split(",") if s.strip()]
        if args.as_fleet:
            from agent.runtime.mavsdk_telemetry import STOPPED_STREAMS

            off += sorted({name for _, name, _ in STOPPED_STREAMS} - set(off))
        r = measure(n, args.seconds, args.physics_rate, args.setpoint_hz,
                    args.gcs_listener or args.as_fleet, off, args.as_fleet,
                    args.stagger)  # fmt: skip
        print(f"vehicles={n} physics_hz={args.physics_rate:g} window_s={r['window_s']:.1f} "
              f"sim_cpu={100 * r['cpu_frac']:.1f}% of one core, "
              f"{100 * r['cpu_frac'] / n:.2f}% per vehicle, woken {r['wakeups_per_s']:.0f}/s; "
              f"sent {r['tx_per_s']:.0f} "
              f"datagrams/s per vehicle ({r['offboard_rx_per_s'] / n:.0f}/s received on "
              f"the offboard port); overruns={r['overruns']}; machine load {r['load']} "
              f"on {cores} cores; exit={r['exit']}", flush=True)  # fmt: skip
        failed += r["exit"] != 0
        if args.in_process:
            phys, streams, tx = in_process(n, args.seconds, args.physics_rate)
            print(f"  in process, CPU time: physics {phys:.2f}% + streams {streams:.2f}% of a "
                  f"core per vehicle, {tx:.0f} datagrams/s per vehicle", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
