"""Wire figures of `cpf sim` beside PX4 SITL's (../shared/px4-reference/summary.json when
given): HEARTBEAT intervals across arm/disarm cycles, COMMAND_ACK → first HEARTBEAT showing
the new armed state, sequence-number loss as MAVProxy counts it, the time for a full
parameter list and for the answer to a MAVLink FTP request. Real time (speed 1), one
vehicle on free loopback ports; prints a table.

    python scripts/sim_wire_figures.py [--cycles 6] [--reference PATH/summary.json]
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import statistics
import subprocess
import sys
import time

from pymavlink.dialects.v20 import common as mav


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Client:
    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mav.MAVLink(None, srcSystem=245, srcComponent=190)
        self.parser = mav.MAVLink(None)
        self.addr = None
        self.beats: list[tuple[float, int]] = []  # (receive time, base_mode)
        self.last_seq: int | None = None
        self.count = self.lost = 0

    def pump(self, seconds: float, want=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, self.addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                seq = m.get_seq()
                if self.last_seq is not None:
                    self.lost += (seq - self.last_seq - 1) % 256
                self.last_seq, self.count = seq, self.count + 1
                if m.get_type() == "HEARTBEAT":
                    self.beats.append((now, m.base_mode))
                if want is not None and want(m):
                    return now, m
        return None

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def command(self, cmd: int, *p: float) -> float:
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p, *[0.0] * (7 - len(p))))
        got = self.pump(3, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        if got is None:
            raise SystemExit(f"no COMMAND_ACK for {cmd}")
        return got[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/sim_wire_figures.py")
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--reference", default="../shared/px4-reference/summary.json")
    args = ap.parse_args(argv)
    port, gcs, control = _free_port(), _free_port(), _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "sim", "--vehicles", "1", "--offboard-base-port",
         str(port), "--gcs-port", str(gcs), "--control-port", str(control)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        while not proc.stdout.readline().startswith("sim ready"):
            pass
        c = Client(port)
        c.pump(3.0)
        latencies = []
        for _ in range(args.cycles):
            for arm in (1, 0):
                t_ack = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, arm)
                got = c.pump(3, lambda m, a=arm: m.get_type() == "HEARTBEAT"
                             and bool(m.base_mode & 128) == bool(a))  # fmt: skip
                latencies.append(got[0] - t_ack)
                c.pump(1.7)
        t0 = time.monotonic()
        c.send(c.mav.param_request_list_encode(1, 1))
        seen: set[int] = set()
        total = None
        while time.monotonic() - t0 < 20 and (total is None or len(seen) < total):
            got = c.pump(1, lambda m: m.get_type() == "PARAM_VALUE")
            if got:
                seen.add(got[1].param_index)
                total = got[1].param_count
        t_params = time.monotonic() - t0
        t0 = time.monotonic()
        c.send(c.mav.file_transfer_protocol_encode(0, 1, 1, [0, 0, 0, 4] + [0] * 247))
        got = c.pump(2, lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL")
        t_ftp = (got[0] - t0) if got else float("nan")
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    gaps = [b[0] - a[0] for a, b in zip(c.beats, c.beats[1:], strict=False)]
    ref = {}
    try:
        with open(args.reference) as f:
            ref = json.load(f)
    except OSError:
        pass
    hb = ref.get("heartbeat", {}).get("offboard_link", {})
    arm = ref.get("arm_heartbeat_samples", {}).get("offboard_link", {})
    rows = [
        ("heartbeat interval mean s", statistics.mean(gaps), hb.get("mean_interval_s")),
        ("heartbeat interval min s", min(gaps), hb.get("min_s")),
        ("heartbeat interval max s", max(gaps), hb.get("max_s")),
        ("heartbeat intervals < 0.9 s", sum(g < 0.9 for g in gaps),
         hb.get("n_intervals_below_0_9s")),
        ("ACK → armed/disarmed heartbeat min s", min(latencies), arm.get("min_s")),
        ("ACK → armed/disarmed heartbeat mean s", statistics.mean(latencies), arm.get("mean_s")),
        ("ACK → armed/disarmed heartbeat max s", max(latencies), arm.get("max_s")),
        ("sequence loss % (MAVProxy)", 100.0 * c.lost / max(1, c.lost + c.count), 0.0),
        (f"full parameter list ({total}) s", t_params, None),
        ("FTP request → NAK s", t_ftp, None),
    ]  # fmt: skip
    print(f"{'figure':42s} {'cpf sim':>10s} {'PX4 SITL':>10s}")
    for name, ours, theirs in rows:
        other = "" if theirs is None else f"{theirs:10.3f}"
        print(f"{name:42s} {ours:10.3f} {other}")
    print(f"({len(gaps)} heartbeat intervals, {len(latencies)} arm/disarm changes, "
          f"{c.count} messages)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
