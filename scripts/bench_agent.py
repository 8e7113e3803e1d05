"""Measure one agent process: CPU time per wall time while it coordinates at the mission's
rate (target: under 5 % of one core) and the share of late control ticks (target: under 1 %).

Starts a `cpf router`, the bundled simulator with one vehicle and one `cpf agent` (vehicle 1 of
the mission; its neighbours stay silent, so it flies on its estimates of them), sends START,
and samples the agent's CPU time from /proc at the start epoch and at arrival.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from agent.fleet import CPF, Processes, agent_file, start_router, start_sim
from agent.netutil import free_udp_block
from agent.runtime.bus import ZenohBus, ZenohSettings
from protocol import keys
from protocol.mission import load_mission
from protocol.wire import OPERATOR_ID, Kind, Sender

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S  # utime + stime


def events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


async def bench(mission_path: Path, vid: int, out: Path) -> dict:
    mission = load_mission(mission_path)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    procs = Processes(out / "logs")
    try:
        _, router = await start_router(procs)
        _, base = await start_sim(procs, mission, out / "fleet.toml", free_udp_block(1), 0, (vid,))
        (out / "agent.toml").write_text(agent_file(mission_path, vid, base, router, None, out))
        agent = procs.start("agent", [*CPF, "agent", "--config", str(out / "agent.toml")])
        log = out / f"events-{vid}.jsonl"
        transitions = lambda: [e["to"] for e in events(log) if e["event"] == "transition"]  # noqa: E731
        deadline = time.monotonic() + 180
        while "READY" not in transitions():
            if agent.proc.poll() is not None or time.monotonic() > deadline:
                tail = "\n".join(agent.log_path.read_text().splitlines()[-15:])
                raise SystemExit(f"agent did not get READY:\n{tail}")
            await asyncio.sleep(0.1)
        bus = ZenohBus(ZenohSettings(mode="client", connect=(router,)))
        epoch = time.time() + 3.0
        sender = Sender(mission.mission_id, OPERATOR_ID)
        for _ in range(10):
            bus.publish(keys.cmd(mission.mission_id), sender.encode(Kind.START, epoch))
            await asyncio.sleep(0.1)
        bus.close()
        await asyncio.sleep(max(0.0, epoch - time.time()))
        cpu0, wall0 = cpu_s(agent.proc.pid), time.monotonic()
        while "ARRIVED" not in transitions():
            if agent.proc.poll() is not None:
                tail = "\n".join(agent.log_path.read_text().splitlines()[-15:])
                raise SystemExit(f"agent exited early ({agent.proc.returncode}):\n{tail}")
            await asyncio.sleep(0.05)
        cpu1, wall1 = cpu_s(agent.proc.pid), time.monotonic()
        lifetime_cpu = cpu1
        while agent.proc.poll() is None:
            try:
                lifetime_cpu = cpu_s(agent.proc.pid)
            except (FileNotFoundError, ProcessLookupError):
                break
            await asyncio.sleep(0.2)
        finished = [e for e in events(log) if e["event"] == "agent_finished"]
    finally:
        procs.stop_all(agent_timeout_s=60)
    if not finished:
        raise SystemExit(f"agent did not finish cleanly; see {out}")
    return {
        "coordinating_wall_s": wall1 - wall0,
        "coordinating_cpu_s": cpu1 - cpu0,
        "lifetime_cpu_s": lifetime_cpu,
        "ticks": finished[-1]["ticks"],
        "late_ticks": finished[-1]["late_ticks"],
        "rate_hz": mission.rate_hz,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=Path("configs/missions/paper.toml"))
    ap.add_argument("--vehicle", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="cpf-bench-agent-") as tmp:
        r = asyncio.run(bench(args.mission.resolve(), args.vehicle, Path(tmp)))
    cpu_pct = 100.0 * r["coordinating_cpu_s"] / r["coordinating_wall_s"]
    late_pct = 100.0 * r["late_ticks"] / max(1, r["ticks"])
    print(
        f"agent CPU while coordinating at {r['rate_hz']:g} Hz: {cpu_pct:.2f} % of one core "
        f"({r['coordinating_cpu_s']:.2f} s CPU over {r['coordinating_wall_s']:.1f} s; "
        f"target < 5 %)"
    )
    print(f"late ticks: {r['late_ticks']} of {r['ticks']} ({late_pct:.2f} %; target < 1 %)")
    print(
        f"whole agent process (start-up, staging, landing included): "
        f"{r['lifetime_cpu_s']:.2f} s CPU"
    )
    return 0 if cpu_pct < 5.0 and late_pct < 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
