"""Measure a real-process fleet: `cpf fleet MISSION --sim` with per-process CPU while the fleet
coordinates (sampled from /proc), late ticks per agent, records each agent decoded and dropped
(by reason: `non_neighbour` counts state records of vehicles it does not listen to), and the
arrival spread from summary.json.

Usage: python scripts/bench_fleet.py MISSION [--loss P --seed S --delay-s D] [-- more fleet args]
(`scripts/make-mission N OUT.toml` writes N-vehicle missions; set `[trigger] kind = "periodic"`
for the periodic baseline.)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import hostspeed  # scripts/hostspeed.py: this script runs from scripts/

from agent.runtime.events import read_events
from protocol.errors import ConfigError
from protocol.mission import load_mission

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def descendants(root: int) -> dict[int, str]:
    """pid → short name of every process below `root` (agent-<id>, router, sim)."""
    parent: dict[int, int] = {}
    cmd: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out: dict[int, str] = {}
    frontier = [root]
    while frontier:
        p = frontier.pop()
        for child, ppid in parent.items():
            if ppid == p and child not in out:
                out[child] = name_of(cmd.get(child, ""))
                frontier.append(child)
    return out


def name_of(cmdline: str) -> str:
    words = cmdline.split()
    for w in words:
        if w.endswith(".toml") and "/agent-" in w:
            return "agent-" + w.rsplit("/agent-", 1)[1].removesuffix(".toml")
    for role in ("router", "sim"):
        if role in words:
            return role
    return words[0] if words else "?"


def cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def events(path: Path) -> list[dict]:
    """The agent's event log so far (none yet: empty), as `read_events` reads it."""
    return read_events(path) if path.exists() else []


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", type=Path)
    ap.add_argument("--out", type=Path, help="run directory (default: a temporary one)")
    # Everything else goes on to cpf fleet. (A REMAINDER positional here also swallowed a
    # --out given after MISSION: the fleet wrote there, the bench read its temporary folder
    # and said the fleet never coordinated.)
    args, rest = ap.parse_known_args()
    try:
        mission = load_mission(args.mission)
    except ConfigError as exc:
        print(f"bench_fleet: {exc}", file=sys.stderr)
        return 2
    print(f"{args.mission}: {len(mission.ids)} vehicles, control at {mission.rate_hz:g} Hz, "
          f"trigger {mission.trigger.kind}; {os.cpu_count()} cores, load "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} before")  # fmt: skip
    print(f"before: {hostspeed.line()}")
    with tempfile.TemporaryDirectory(prefix="cpf-bench-fleet-") as tmp:
        out = args.out or Path(tmp) / "run"
        argv = [sys.executable, "-m", "agent.cli", "fleet", str(args.mission), "--sim", "--out",
                str(out), "--no-figures", "--quiet", *[a for a in rest if a != "--"]]
        fleet = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        samples: list[tuple[float, dict[int, float]]] = []
        names: dict[int, str] = {}
        while fleet.poll() is None:
            names.update(descendants(fleet.pid))
            sample = {p: c for p in names if (c := cpu_s(p)) is not None}
            samples.append((time.time(), sample))
            time.sleep(0.5)
        err = fleet.stderr.read().decode() if fleet.stderr else ""
        lines = err.strip().splitlines()
        # the last lines, and the one that says why a run failed (40 "landed" lines after it
        # hid it): the whole log is the run's logs/fleet.jsonl (--out DIR keeps it)
        why = [ln for ln in lines[:-4] if "failed:" in ln][-1:]
        print("\n".join(why + lines[-4:]))
        if fleet.returncode != 0 and args.out is None and out.is_dir():
            # the fleet's "logs in" names the temporary folder, gone when the bench returns
            kept = Path(tempfile.mkdtemp(prefix="cpf-bench-fleet-failed-")) / "run"
            shutil.copytree(out, kept)
            print(f"the failed run is kept in {kept} (its logs in {kept / 'logs'})")
        ids = sorted(int(p.stem.split("-")[1]) for p in out.glob("events-*.jsonl"))
        logs = {v: events(out / f"events-{v}.jsonl") for v in ids}
        starts = [e["wall_s"] for v in ids for e in logs[v]
                  if e["event"] == "transition" and e["to"] == "COORDINATING"]  # fmt: skip
        ends = [e["wall_s"] for v in ids for e in logs[v]
                if e["event"] == "transition" and e["to"] == "ARRIVED"]  # fmt: skip
        if not starts or not ends:
            print("the fleet did not coordinate to arrival; no CPU window")
            return 1
        t0, t1 = max(starts), min(ends)
        first = next(s for t, s in samples if t >= t0)
        last = [s for t, s in samples if t <= t1][-1]
        span = [t for t, _ in samples if t0 <= t <= t1]
        window_s = span[-1] - span[0] if len(span) > 1 else float("nan")
        print(f"CPU while every vehicle coordinated ({window_s:.1f} s):")
        for pid, name in sorted(names.items(), key=lambda kv: kv[1]):
            if pid in first and pid in last and name != "?":
                pct = 100.0 * (last[pid] - first[pid]) / window_s
                print(f"  {name:10s} {pct:6.2f} % of one core")
        late: dict[int, tuple[int, int]] = {}  # vehicle → (late ticks, ticks)
        for v in ids:
            fin = [e for e in logs[v] if e["event"] == "agent_finished"]
            if not fin:
                print(f"  vehicle {v}: no agent_finished")
                continue
            f = fin[-1]
            late[v] = (f["late_ticks"], f["ticks"])
            drops = {f"{t}.{w}": n for t, d in f.get("rx_dropped", {}).items()
                     for w, n in d.items() if n}  # fmt: skip
            print(f"  vehicle {v}: late ticks {f['late_ticks']} of {f['ticks']}, decoded "
                  f"{f['rx_messages']} neighbour records, dropped {drops or 'none'}")
        if late:
            worst = max(late, key=lambda v: late[v][0] / max(1, late[v][1]))
            (n, of), total = late[worst], [sum(x) for x in zip(*late.values(), strict=True)]
            print(f"late ticks: worst agent vehicle {worst}, {n} of {of} "
                  f"({100.0 * n / max(1, of):.2f} %); the fleet {total[0]} of {total[1]}; "
                  f"{len(late)} of {len(ids)} agents finished")
        print(f"after: {hostspeed.line()}")
        summary = json.loads((out / "summary.json").read_text())
        print(f"arrival spread {summary.get('arrival_spread_s')} s, loss {summary.get('loss')}, "
              f"ok {summary.get('ok')}")
    return fleet.returncode


if __name__ == "__main__":
    sys.exit(main())
