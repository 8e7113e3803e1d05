"""`cpf sweep MISSION SPEC --out DIR`: many headless flights over every core, one table.

Flies every run of the sweep spec (agent.sweep: axes over seeds, h, gains, loss, delay, the
periodic baseline and random offsets) in `--workers` processes (default: every core), each run
exactly `cpf simulate` with its parameters but in memory, and writes DIR/sweep.csv (one row per
run: its parameters, its seed, the summary's figures), DIR/sweep.json (the spec, the run count,
the wall time and runs per minute) and, unless --no-figures, DIR/tradeoff.png (messages sent
against the coordination error at arrival and the arrival spread, the periodic baseline on the
same axes).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from protocol.errors import ConfigError
from protocol.mission import load_mission


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")
    parser.add_argument("spec", type=Path, help="sweep spec (TOML, a [sweep] table)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="processes (default: every core)")  # fmt: skip
    parser.add_argument("--no-figures", action="store_true", help="skip tradeoff.png")


def run(args: argparse.Namespace) -> int:
    from agent import sweep

    if args.workers < 1:
        raise ConfigError(f"--workers: must be at least 1, got {args.workers}")
    mission = load_mission(args.mission)
    spec = sweep.load_spec(args.spec)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot create directory: {exc.strerror}") from None
    t0 = time.perf_counter()
    rows = sweep.sweep(mission, spec, args.workers)
    wall = time.perf_counter() - t0
    sweep.write_csv(args.out / "sweep.csv", rows)
    meta = {
        "mission": mission.name,
        "spec": str(args.spec),
        "runs": len(rows),
        "workers": args.workers,
        "seeds": list(spec.seeds),
        "wall_time_s": round(wall, 3),
        "runs_per_60_s": round(60.0 * len(rows) / wall, 1) if wall > 0 else None,
        "load_average": list(os.getloadavg()),
    }
    (args.out / "sweep.json").write_text(json.dumps(meta, indent=2) + "\n")
    if not args.no_figures:
        sweep.draw_tradeoff(rows, args.out / "tradeoff.png")
    print(f"{len(rows)} runs in {wall:.1f} s on {args.workers} workers "
          f"({meta['runs_per_60_s']} per 60 s); wrote {args.out}/sweep.csv")  # fmt: skip
    return 0
