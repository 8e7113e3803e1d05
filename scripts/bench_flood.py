"""Measure one agent process under a junk flood: how late a genuine ABORT is taken and how many
control ticks run late (targets: ABORT within 100 ms, late ticks under 1 %).

Starts a `cpf router`, the bundled simulator with one vehicle and one authenticated `cpf agent`
(as `scripts/bench-agent` does, its in-neighbours played by this script at 5 Hz each), sends
START, and from `--flood-after-s` into the flight a hostile client (`scripts/flooder.py`)
publishes `--rate` junk records per second at the router: on every vehicle's state and status
key, the command key and 500 made-up keys, with replays of a captured genuine record. After
`--abort-after-s` it publishes one genuine ABORT and reads, from the agent's event log, when
the agent took it (its transition to ABORT; the wall clocks are the same machine's). Prints the
figures; `--rate 0` gives the same run without a flood.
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

from bench_agent import KEY, cpu_s, events, neighbours

from agent.fleet import CPF, Processes, agent_file, start_router, start_sim
from agent.netutil import free_udp_block
from agent.runtime.bus import ZenohBus, ZenohSettings
from protocol import keys
from protocol.mission import load_mission
from protocol.wire import OPERATOR_ID, Kind, Sender

FLOODER = Path(__file__).resolve().parent / "flooder.py"


async def bench(mission_path: Path, vid: int, out: Path, args: argparse.Namespace) -> dict:
    mission = load_mission(mission_path)
    mid = mission.mission_id
    (out / "logs").mkdir(parents=True, exist_ok=True)
    procs = Processes(out / "logs")
    key_path = out / "mission.key"
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(KEY.hex() + "\n")
    bus = feeder = flooder = None
    try:
        _, router = await start_router(procs)
        _, base = await start_sim(procs, mission, out / "fleet.toml", free_udp_block(1), 0, (vid,))
        (out / "agent.toml").write_text(agent_file(mission_path, vid, base, router, key_path, out))
        agent = procs.start("agent", [*CPF, "agent", "--config", str(out / "agent.toml")])
        log = out / f"events-{vid}.jsonl"
        transitions = lambda: [e for e in events(log) if e["event"] == "transition"]  # noqa: E731
        deadline = time.monotonic() + 180
        while "READY" not in [e["to"] for e in transitions()]:
            if agent.proc.poll() is not None or time.monotonic() > deadline:
                tail = "\n".join(agent.log_path.read_text().splitlines()[-15:])
                raise SystemExit(f"agent did not get READY:\n{tail}")
            await asyncio.sleep(0.1)
        bus = ZenohBus(ZenohSettings(mode="client", connect=(router,)))
        epoch = time.time() + 3.0
        operator = Sender(mid, OPERATOR_ID, key=KEY)
        for _ in range(10):
            bus.publish(keys.cmd(mid), operator.encode(Kind.START, epoch))
            await asyncio.sleep(0.1)
        await asyncio.sleep(max(0.0, epoch - time.time()))
        senders = {n: Sender(mid, n, key=KEY) for n in mission.in_neighbours(vid)}
        feeder = asyncio.create_task(neighbours(bus, mission, senders, epoch, 5.0))
        await asyncio.sleep(max(0.0, epoch + args.flood_after_s - time.time()))
        cpu0, wall0 = cpu_s(agent.proc.pid), time.monotonic()
        if args.rate > 0:
            flood_s = args.abort_after_s - args.flood_after_s + 1.0
            flooder = procs.start("flooder", [
                sys.executable, str(FLOODER), "--connect", router, "--mission-id",
                keys.mission_segment(mid), "--vehicles", ",".join(map(str, mission.ids)),
                "--rate", str(args.rate), "--seconds", str(flood_s), "--replay-key-hex",
                KEY.hex(),
            ])  # fmt: skip
        await asyncio.sleep(max(0.0, epoch + args.abort_after_s - time.time()))
        sent_at = time.time()
        bus.publish(keys.cmd(mid), operator.encode(Kind.ABORT, sent_at))
        taken = None
        while taken is None and time.time() - sent_at < 10.0:
            taken = next((e for e in transitions() if e["to"] == "ABORT"), None)
            await asyncio.sleep(0.02)
        cpu1, wall1 = cpu_s(agent.proc.pid), time.monotonic()
        feeder.cancel()
        await asyncio.gather(feeder, return_exceptions=True)
        feeder = None
        flood = None
        if flooder is not None:
            await asyncio.to_thread(flooder.proc.wait, 60)
            flood = json.loads(flooder.log_path.read_text().strip().splitlines()[-1])
        await asyncio.to_thread(agent.proc.wait, 120)
        finished = [e for e in events(log) if e["event"] == "agent_finished"]
    finally:
        if feeder is not None:
            feeder.cancel()
        if bus is not None:
            bus.close()
        procs.stop_all(agent_timeout_s=60)
    if not finished:
        raise SystemExit(f"agent did not finish cleanly; see {out}")
    return {"abort_latency_s": None if taken is None else taken["wall_s"] - sent_at,
            "abort_why": None if taken is None else taken.get("why"),
            "cpu_pct": 100.0 * (cpu1 - cpu0) / max(1e-9, wall1 - wall0),
            "flood": flood, "finished": finished[-1]}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=Path("configs/missions/paper.toml"))
    ap.add_argument("--vehicle", type=int, help="default: the one with most in-neighbours")
    ap.add_argument("--rate", type=float, default=20_000.0, help="junk records per second")
    ap.add_argument("--flood-after-s", type=float, default=1.0, help="after START")
    ap.add_argument("--abort-after-s", type=float, default=8.0, help="after START")
    args = ap.parse_args()
    if not 0 <= args.flood_after_s < args.abort_after_s:
        raise SystemExit("--flood-after-s must be at least 0 and below --abort-after-s")
    mission = load_mission(args.mission)
    vid = args.vehicle or max(mission.ids, key=lambda v: (len(mission.in_neighbours(v)), -v))
    if vid not in mission.ids:
        raise SystemExit(f"--vehicle {vid}: not in {args.mission} (ids {list(mission.ids)})")
    with tempfile.TemporaryDirectory(prefix="cpf-bench-flood-") as tmp:
        r = asyncio.run(bench(args.mission.resolve(), vid, Path(tmp), args))
    f, flood = r["finished"], r["flood"]
    if flood:
        print(f"flood: {flood['published']} junk records in {flood['seconds']} s "
              f"({flood['rate']} /s) at the router, on state, status, cmd and 500 made-up keys")
    else:
        print("no flood (--rate 0)")
    latency = r["abort_latency_s"]
    if latency is None:
        print("ABORT: NOT taken within 10 s")
    else:
        print(f"ABORT taken by vehicle {vid} {1000 * latency:.1f} ms after it was published "
              f"(target ≤ 100 ms): {r['abort_why']}")
    late_pct = 100.0 * f["late_ticks"] / max(1, f["ticks"])
    print(f"late ticks: {f['late_ticks']} of {f['ticks']} ({late_pct:.2f} %; target < 1 %)")
    print(f"agent CPU from the flood's start to the ABORT: {r['cpu_pct']:.1f} % of one core")
    dropped = {f"{topic}.{why}": n for topic, drops in f.get("rx_dropped", {}).items()
               for why, n in drops.items() if n}  # fmt: skip
    print(f"agent counted: {f.get('rx_messages')} messages received, dropped {dropped or 'none'}")
    ok = latency is not None and latency <= 0.1 and late_pct < 1.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
