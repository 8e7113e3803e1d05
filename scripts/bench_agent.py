"""Measure one agent process: CPU time per wall time while it coordinates at the mission's
rate (target: at most 3 % of one core) and the share of late control ticks (target: under 1 %).

Starts a `cpf router`, the bundled simulator with one vehicle and one `cpf agent` (by default the
mission's vehicle with the most in-neighbours) with a pre-shared key, so every message it sends
and receives is HMAC-tagged and checked, as in a real authenticated fleet. Its in-neighbours are
played by this script: each publishes authenticated state messages (γ on the desired pace,
γ̇ = γ̇_d) at `--neighbour-rate-hz` (default 5 Hz each, twice the paper's event budget of 5 % of
50 Hz) from START to arrival, so the agent's receive path (Zenoh callback, tag check, estimator
updates) is part of what is measured. Sends START and samples the agent's CPU time from /proc at
the start epoch and at arrival: the headline figure covers coordinating only (START epoch to
ARRIVED, the run-up before the epoch excluded). It also prints the whole flight (CONNECT to the
process's exit) and each phase, split by thread: the event loop, MAVSDK's native threads (its
threads keep the name "python"), MAVSDK's callback thread, and the rest (Zenoh, ours).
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

import hostspeed  # scripts/hostspeed.py: this script runs from scripts/

from agent.core.pace import PaceSchedule
from agent.fleet import CPF, Processes, agent_file, start_router, start_sim
from agent.netutil import free_udp_block
from agent.runtime.bus import ZenohBus, ZenohSettings
from agent.runtime.events import read_events
from agent.supervise import tail
from protocol import keys
from protocol.mission import load_mission
from protocol.wire import OPERATOR_ID, Kind, Sender

KEY = bytes.fromhex("c3" * 32)  # fixed, so runs are comparable; only ever on loopback

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S  # utime + stime


def thread_cpu_s(pid: int) -> dict[int, tuple[str, float]]:
    """Per-thread (name, user + system CPU seconds) of process `pid`, from /proc."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except (FileNotFoundError, ProcessLookupError):
            continue
        name = text[text.index("(") + 1 : text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        out[int(task.name)] = (name, (int(fields[11]) + int(fields[12])) / TICKS_PER_S)
    return out


def thread_split(pid: int, before: dict, after: dict) -> dict[str, float]:
    """CPU seconds per thread group between two `thread_cpu_s` samples: the main (event loop)
    thread, and the others grouped by their OS thread name."""
    split: dict[str, float] = {}
    for tid, (name, cpu) in after.items():
        label = "main (event loop)" if tid == pid else name
        split[label] = split.get(label, 0.0) + cpu - before.get(tid, (name, 0.0))[1]
    return split


def thread_groups(split: dict[str, float], wall_s: float) -> tuple[float, float, float, float]:
    """% of a core over `wall_s` of a `thread_split`, in four groups: the main thread, MAVSDK's
    native threads (they keep the name "python"), MAVSDK's callback thread (named
    "mavsdk-callback" at its first position sample) and the rest."""
    pct = {k: 100.0 * v / max(wall_s, 1e-9) for k, v in split.items()}
    main, native = pct.pop("main (event loop)", 0.0), pct.pop("python", 0.0)
    callback = pct.pop("mavsdk-callback", 0.0)
    return main, native, callback, sum(pct.values())


def bench_vehicle(mission) -> int:
    """The vehicle a bench flies unless told: the one with the most in-neighbours (the most
    to decode and estimate), the lowest id among those."""
    return max(mission.ids, key=lambda v: (len(mission.in_neighbours(v)), -v))


def events(path: Path) -> list[dict]:
    """The agent's event log so far (none yet: empty), as `read_events` reads it."""
    return read_events(path) if path.exists() else []


class Phases:
    """The agent's transitions as its event log says them, each with the agent's CPU time per
    thread and the wall time when this bench saw it (polled every `POLL_S`: a phase's figures
    are off by at most that much at each end)."""

    POLL_S = 0.05

    def __init__(self, path: Path, pid: int) -> None:
        self.path, self.pid = path, pid
        self.seen: list[tuple[str, dict, float]] = []  # (phase entered, threads, monotonic s)
        self._offset = 0
        self._partial = ""
        self.known: dict[int, tuple[str, float]] = {}  # every thread's last sample, dead too

    def threads(self) -> dict[int, tuple[str, float]]:
        """`thread_cpu_s` merged into every earlier sample: a thread that ended (MAVSDK's,
        destroyed before exit) keeps its last figure."""
        if Path(f"/proc/{self.pid}").exists():
            self.known.update(thread_cpu_s(self.pid))
        return dict(self.known)

    def poll(self) -> None:
        if not self.path.exists():
            return
        with self.path.open(encoding="utf-8") as f:
            f.seek(self._offset)
            text = f.read()
            self._offset = f.tell()
        lines = (self._partial + text).split("\n")
        self._partial = lines.pop()
        stamp = None
        for line in lines:
            record = json.loads(line)
            if record["event"] == "transition":
                if stamp is None:
                    stamp = (self.threads(), time.monotonic())
                self.seen.append((record["to"], *stamp))

    def entered(self) -> list[str]:
        self.poll()
        return [name for name, _, _ in self.seen]

    async def follow(self) -> None:
        """Poll; sample the threads every 5th poll too (1.7 ms of this bench's CPU each)."""
        polls = 0
        while True:
            self.poll()
            polls += 1
            if polls % 5 == 0:
                self.threads()
            await asyncio.sleep(self.POLL_S)

    def split(self, end: dict, end_s: float) -> list[tuple[str, float, dict[str, float]]]:
        """(phase, wall s, CPU s per thread group) of each phase in order; the last ends at
        (`end` threads, `end_s`). The same phase entered twice is summed."""
        out: dict[str, tuple[float, dict[str, float]]] = {}
        marks = [*self.seen, ("", end, end_s)]
        for (name, th0, t0), (_, th1, t1) in zip(marks, marks[1:], strict=False):
            wall, acc = out.get(name, (0.0, {}))
            for label, cpu in thread_split(self.pid, th0, th1).items():
                acc[label] = acc.get(label, 0.0) + cpu
            out[name] = (wall + t1 - t0, acc)
        return [(name, wall, acc) for name, (wall, acc) in out.items()]


async def neighbours(bus, mission, senders: dict[int, Sender], epoch: float, rate_hz: float):
    """In-neighbours on the desired pace: authenticated state messages at `rate_hz` each, on
    absolute deadlines; returns how many were sent once cancelled."""
    pace = PaceSchedule.from_spec(mission.pace)
    sent = 0
    period = 1.0 / rate_hz
    next_s = max(0.0, time.time() - epoch)
    try:
        while True:
            for nid, sender in senders.items():
                t_s = time.time() - epoch
                gamma = min(pace.integral(0.0, t_s), mission.duration_s)
                payload = sender.encode(Kind.EVENT, t_s, gamma, pace.rate(t_s))
                bus.publish(keys.state(mission.mission_id, nid), payload)
                sent += 1
            next_s += period
            await asyncio.sleep(max(0.0, epoch + next_s - time.time()))
    except asyncio.CancelledError:
        return sent


async def bench(
    mission_path: Path, vid: int, out: Path, rate_hz: float, profile: Path | None = None
) -> dict:
    mission = load_mission(mission_path)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    procs = Processes(out / "logs")
    key_path = out / "mission.key"
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(KEY.hex() + "\n")
    in_ids = mission.in_neighbours(vid)
    bus = None
    feeder = None
    follower = None
    try:
        _, router = await start_router(procs)
        _, base = await start_sim(procs, mission, out / "fleet.toml", free_udp_block(1), 0, (vid,))
        (out / "agent.toml").write_text(agent_file(mission_path, vid, base, router, key_path, out))
        cpf = CPF if profile is None else [CPF[0], "-m", "cProfile", "-o", str(profile), *CPF[1:]]
        agent = procs.start("agent", [*cpf, "agent", "--config", str(out / "agent.toml")])
        log = out / f"events-{vid}.jsonl"
        phases = Phases(log, agent.proc.pid)
        transitions = phases.entered
        follower = asyncio.create_task(phases.follow())
        deadline = time.monotonic() + 180
        while "READY" not in transitions():
            if agent.proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"agent did not get READY:\n{tail(agent.log_path, 15)}")
            await asyncio.sleep(0.1)
        bus = ZenohBus(ZenohSettings(mode="client", connect=(router,)))
        epoch = time.time() + 3.0
        sender = Sender(mission.mission_id, OPERATOR_ID, key=KEY)
        for _ in range(10):
            bus.publish(keys.cmd(mission.mission_id), sender.encode(Kind.START, epoch))
            await asyncio.sleep(0.1)
        await asyncio.sleep(max(0.0, epoch - time.time()))
        senders = {n: Sender(mission.mission_id, n, key=KEY) for n in in_ids}
        if senders:
            feeder = asyncio.create_task(neighbours(bus, mission, senders, epoch, rate_hz))
        threads0 = thread_cpu_s(agent.proc.pid)
        cpu0, wall0 = cpu_s(agent.proc.pid), time.monotonic()
        load0 = os.getloadavg()[0]
        while "ARRIVED" not in transitions():
            if agent.proc.poll() is not None:
                raise SystemExit(f"agent exited early ({agent.proc.returncode}):\n"
                                 f"{tail(agent.log_path, 15)}")
            await asyncio.sleep(0.05)
        cpu1, wall1 = cpu_s(agent.proc.pid), time.monotonic()
        threads1 = thread_cpu_s(agent.proc.pid)
        load1 = os.getloadavg()[0]
        fed = 0
        if feeder is not None:
            feeder.cancel()
            fed = await feeder
            feeder = None
        lifetime_cpu, lifetime_end = cpu1, time.monotonic()
        while agent.proc.poll() is None:
            try:
                lifetime_cpu, lifetime_end = cpu_s(agent.proc.pid), time.monotonic()
            except (FileNotFoundError, ProcessLookupError):
                break
            await asyncio.sleep(0.05)
        follower.cancel()
        phases.poll()
        finished = [e for e in events(log) if e["event"] == "agent_finished"]
    finally:
        if follower is not None:
            follower.cancel()
        if feeder is not None:
            feeder.cancel()
        if bus is not None:
            bus.close()
        procs.stop_all(agent_timeout_s=60)
    if not finished:  # `out` is a temporary directory, gone once the bench exits: its tail here
        raise SystemExit(f"agent did not finish cleanly:\n{tail(agent.log_path, 15)}")
    return {
        "coordinating_wall_s": wall1 - wall0,
        "coordinating_cpu_s": cpu1 - cpu0,
        "lifetime_cpu_s": lifetime_cpu,
        "ticks": finished[-1]["ticks"],
        "late_ticks": finished[-1]["late_ticks"],
        "rate_hz": mission.rate_hz,
        "vehicle": vid,
        "in_neighbours": in_ids,
        "neighbour_messages": fed,
        "finished": finished[-1],
        "threads_cpu_s": thread_split(agent.proc.pid, threads0, threads1),
        "load": (load0, load1),
        "phases": phases.split(dict(phases.known), lifetime_end),
        "startup_cpu_s": sum(cpu for _, cpu in phases.seen[0][1].values()),  # before CONNECT
        "lifetime_wall_s": lifetime_end - phases.seen[0][2],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=Path("configs/missions/paper.toml"))
    ap.add_argument("--vehicle", type=int, help="default: the one with most in-neighbours")
    ap.add_argument("--neighbour-rate-hz", type=float, default=5.0, help="per in-neighbour")
    ap.add_argument(
        "--profile", type=Path, help="run the agent under cProfile, write its stats here"
    )
    ap.add_argument(
        "--floor",
        action="store_true",
        help="then measure MAVSDK's own floor over as long a window (scripts/bench-mavsdk-floor, "
        "mode full) and print the agent's cost above it",
    )
    args = ap.parse_args()
    if not args.neighbour_rate_hz > 0:
        raise SystemExit("--neighbour-rate-hz must be positive")
    mission = load_mission(args.mission)
    vid = args.vehicle or bench_vehicle(mission)
    if vid not in mission.ids:
        raise SystemExit(f"--vehicle {vid}: not in {args.mission} (ids {list(mission.ids)})")
    before = hostspeed.line()  # not while the agent runs: it would take a core
    with tempfile.TemporaryDirectory(prefix="cpf-bench-agent-") as tmp:
        r = asyncio.run(
            bench(
                args.mission.resolve(),
                vid,
                Path(tmp),
                args.neighbour_rate_hz,
                args.profile and args.profile.resolve(),
            )
        )
    print(f"before: {before}")
    rx_rate = r["neighbour_messages"] / max(1e-9, r["coordinating_wall_s"])
    print(
        f"vehicle {vid}, authenticated (HMAC-SHA256 tags on every message), in-neighbours "
        f"{list(r['in_neighbours']) or 'none'} publishing {r['neighbour_messages']} state "
        f"messages ({rx_rate:.1f} /s in all) while it coordinated"
    )
    f = r["finished"]
    dropped = {
        f"{topic}.{why}": n
        for topic, drops in f.get("rx_dropped", {}).items()
        for why, n in drops.items()
        if n
    }
    print(
        f"agent counted: {f.get('rx_messages')} messages received, dropped {dropped or 'none'}; "
        f"{f.get('tx_total')} sent ({f.get('tx_events')} events)"
    )
    cpu_pct = 100.0 * r["coordinating_cpu_s"] / r["coordinating_wall_s"]
    late_pct = 100.0 * r["late_ticks"] / max(1, r["ticks"])
    print(
        f"agent CPU while coordinating at {r['rate_hz']:g} Hz: {cpu_pct:.2f} % of one core "
        f"({r['coordinating_cpu_s']:.2f} s CPU over {r['coordinating_wall_s']:.1f} s; "
        f"target ≤ 3 %)"
    )
    split = sorted(r["threads_cpu_s"].items(), key=lambda kv: -kv[1])
    print(
        "  by thread: "
        + ", ".join(
            f"{name} {100.0 * cpu / r['coordinating_wall_s']:.2f} %" for name, cpu in split if cpu
        )
    )
    print(f"  load average (1 min) at start / arrival: {r['load'][0]:.2f} / {r['load'][1]:.2f}")
    print(f"late ticks: {r['late_ticks']} of {r['ticks']} ({late_pct:.2f} %; target < 1 %)")
    flight_cpu = r["lifetime_cpu_s"] - r["startup_cpu_s"]
    print(
        f"whole agent process: {r['lifetime_cpu_s']:.2f} s CPU; start-up before CONNECT "
        f"{r['startup_cpu_s']:.2f} s, then the whole flight (CONNECT to exit) {flight_cpu:.2f} s "
        f"over {r['lifetime_wall_s']:.1f} s: {100.0 * flight_cpu / r['lifetime_wall_s']:.2f} %"
    )
    print(
        "  by phase (wall s, % of a core; the main thread, MAVSDK's native threads and its "
        "callback thread, the rest):"
    )
    for name, wall, cpu in r["phases"]:
        if wall < 0.1:  # (DONE: the exit's teardown) a CPU time with no wall time to speak of
            print(f"    {name:<12} {wall:5.1f} s {sum(cpu.values()):.2f} s CPU")
            continue
        main_pct, native, callback, other = thread_groups(cpu, wall)
        print(
            f"    {name:<12} {wall:5.1f} s {main_pct + native + callback + other:5.1f} % = main "
            f"{main_pct:.1f} + MAVSDK {native:.1f} + callback {callback:.1f} + other {other:.1f}"
        )
    if args.floor:
        print_floor(args.mission.resolve(), vid, r)
    print(f"after: {hostspeed.line()}")
    return 0 if cpu_pct <= 3.0 and late_pct < 1.0 else 1


def print_floor(mission_path: Path, vid: int, r: dict) -> None:
    """MAVSDK's floor (`bench_mavsdk_floor`, mode full) over the agent's coordinating window,
    and the agent's cost above it, by thread group."""
    from bench_mavsdk_floor import describe, measure_all

    wall = r["coordinating_wall_s"]
    (floor,) = asyncio.run(measure_all(mission_path, vid, ["full"], wall))
    print(describe(floor))
    agent = thread_groups(r["threads_cpu_s"], wall)
    above = [a - f for a, f in zip(agent, floor["groups_pct"], strict=True)]
    total = 100.0 * r["coordinating_cpu_s"] / wall - 100.0 * floor["cpu_s"] / floor["wall_s"]
    print(
        f"agent above the MAVSDK floor: {total:.2f} % of one core = main {above[0]:.2f} + "
        f"MAVSDK {above[1]:.2f} + callback {above[2]:.2f} + other {above[3]:.2f}"
    )


if __name__ == "__main__":
    sys.exit(main())
