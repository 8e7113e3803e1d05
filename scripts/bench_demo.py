"""Where the demo's wall time goes: run `cpf fleet configs/missions/demo.toml --sim
--start-in-s 2` (what scripts/demo runs; `--paper`: the paper's mission, as `scripts/demo
--paper`) and print the breakdown from its run directory, or (`--dir DIR`) print the breakdown
of a run already made.

Phases come from the agents' event logs (`events-<id>.jsonl`: transitions with wall_s, the
`land_command` record) and the fleet's own log (`logs/fleet.jsonl`: the START line):

    start-up      process start → every vehicle READY (processes up, CONNECT, HEALTH, ARM,
                  TAKEOFF, STAGING: per vehicle, and the slowest)
    START lead    all READY → the START epoch (--start-in-s; the run-up flies inside it)
    coordinating  START epoch → the last vehicle ARRIVED
    landing       the last ARRIVED → the last DONE (arrival hold, offboard descent, PX4's LAND,
                  land detector, auto-disarm)
    shutdown      the last DONE → the command's exit (processes stopped, summary, figures)

Usage: scripts/bench-demo [--paper] [--dir DIR] [-- cpf fleet args]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import hostspeed  # scripts/hostspeed.py: this script runs from scripts/

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = {"demo": ROOT / "configs" / "missions" / "demo.toml",
            "paper": ROOT / "configs" / "missions" / "paper.toml"}
START_IN_S = "2"  # as scripts/demo
PHASES = ("CONNECT", "HEALTH", "ARM", "TAKEOFF", "STAGING", "READY", "COORDINATING",
          "ARRIVED", "LAND", "DONE")  # fmt: skip


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def vehicle_times(out: Path) -> dict[int, dict[str, float]]:
    """vehicle → {phase entered: wall_s, "land_command": wall_s}."""
    times: dict[int, dict[str, float]] = {}
    for path in sorted(out.glob("events-*.jsonl")):
        vid = int(path.stem.split("-")[1])
        t: dict[str, float] = {}
        for e in _lines(path):
            if e["event"] == "transition" and e["to"] not in t:
                t[e["to"]] = e["wall_s"]
            elif e["event"] in ("land_command", "leg") and e["event"] not in t:
                key = e["event"] if e["event"] == "land_command" else f"leg:{e.get('what')}"
                t.setdefault(key, e["wall_s"])
        times[vid] = t
    return times


def start_epoch(out: Path) -> float | None:
    for e in _lines(out / "logs" / "fleet.jsonl"):
        if e.get("message", "").startswith("all READY; START at epoch "):
            return float(e["message"].split()[5])
    return None


def breakdown(out: Path, t0: float, t_end: float) -> str:
    times = vehicle_times(out)
    epoch = start_epoch(out)
    wall = t_end - t0
    last = lambda phase: max(t[phase] for t in times.values())  # noqa: E731
    first = lambda phase: min(t[phase] for t in times.values())  # noqa: E731
    rows = [
        ("start-up: processes until the first agent's CONNECT", t0, first("CONNECT")),
        ("start-up: until every vehicle READY", t0, last("READY")),
        ("START lead (run-up inside)", last("READY"), epoch),
        ("coordinating: START epoch → last ARRIVED", epoch, last("ARRIVED")),
        ("landing: last ARRIVED → last DONE", last("ARRIVED"), last("DONE")),
        ("shutdown and report: last DONE → exit", last("DONE"), t_end),
    ]
    out_lines = [f"demo wall time {wall:.1f} s (process start → exit)", ""]
    for name, a, b in rows:
        if a is None or b is None:
            continue
        out_lines.append(f"  {name:<55} {b - a:6.1f} s  {100 * (b - a) / wall:5.1f} %")
    out_lines += ["", "per vehicle (s):"]
    steps = [("connect", "CONNECT", "HEALTH"), ("health", "HEALTH", "ARM"),
             ("arm", "ARM", "TAKEOFF"), ("takeoff", "TAKEOFF", "STAGING"),
             ("staging", "STAGING", "READY"), ("hold", "ARRIVED", "LAND"),
             ("descent", "LAND", "land_command"),
             ("LAND→disarm", "land_command", "DONE")]  # fmt: skip
    out_lines.append("  vehicle " + "".join(f"{n:>12}" for n, _, _ in steps))
    for vid, t in sorted(times.items()):
        cells = [f"{t[b] - t[a]:12.1f}" if a in t and b in t else f"{'-':>12}" for _, a, b in steps]
        out_lines.append(f"  {vid:>7} " + "".join(cells))
    return "\n".join(out_lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, help="a run directory already made (no new run)")
    parser.add_argument("--paper", action="store_true", help="fly the paper's mission instead")
    parser.add_argument("--out", type=Path, help="where the new run goes (default: "
                        "runs/bench-demo-<UTC time>)")  # fmt: skip
    parser.add_argument("fleet_args", nargs="*", help="after --: more cpf fleet arguments")
    args = parser.parse_args()
    if args.dir is not None:
        summary = json.loads((args.dir / "summary.json").read_text())
        times = vehicle_times(args.dir)
        t_end = max(t["DONE"] for t in times.values())
        t0 = t_end - float(summary["wall_time_s"])  # the flight's own clock: no imports, report
        print(f"(from {args.dir}: the fleet's wall_time_s, without the command's start-up and "
              "report)")  # fmt: skip
        print(breakdown(args.dir, t0, t0 + float(summary["wall_time_s"])))
        return 0
    out = args.out or ROOT / "runs" / time.strftime("bench-demo-%Y%m%dT%H%M%SZ", time.gmtime())
    mission = MISSIONS["paper" if args.paper else "demo"]
    argv = [sys.executable, "-m", "agent.cli", "fleet", str(mission), "--sim", "--out",
            str(out), "--quiet", "--start-in-s", START_IN_S, *args.fleet_args]  # fmt: skip
    with open("/proc/loadavg") as f:
        load0 = " ".join(f.read().split()[:3])
    speed0 = hostspeed.line()
    t0 = time.time()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    t_end = time.time()
    if proc.returncode != 0:
        print(proc.stdout[-2000:], proc.stderr[-4000:], sep="\n", file=sys.stderr)
        print(f"cpf fleet exited with {proc.returncode}; run in {out}", file=sys.stderr)
        return 1
    print(breakdown(out, t0, t_end))
    summary = json.loads((out / "summary.json").read_text())
    print(f"\nload average at the start {load0} (1, 5, 15 min; {os.cpu_count()} cores); "
          f"arrival spread {summary['arrival_spread_s']} s, min separation (every phase) "
          f"{summary.get('min_separation_all_phases_m')} m; run in {out}")
    print(f"before: {speed0}\nafter: {hostspeed.line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
