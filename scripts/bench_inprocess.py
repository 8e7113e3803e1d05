"""Speed-up and figures of the in-process fleet (`agent.inprocess`) on a mission, against
`cpf fleet --sim` (the README's recorded figures, or `--compare DIR`, a run directory of
`cpf fleet --sim`). Speed-up: virtual time flown (first heartbeat to the last agent's exit) over
wall time, and over this process's CPU time (what one idle core would give); and the real
fleet's wall time over the in-process one when a run is compared. Bounds checked (printed, not
asserted): arrival mean within 0.05 s, message count within 10 %, ≥ 10× real time."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from agent.inprocess.fleet import Options, fly
from agent.report import write_report
from protocol.mission import load_mission

# `cpf fleet configs/missions/paper.toml --sim`, as recorded in the README.
RECORDED = {"arrival_mean_s": 18.62, "arrival_spread_s": 0.026, "message_ratio": 0.0155}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mission", nargs="?", default="configs/missions/paper.toml", type=Path)
    parser.add_argument("--compare", type=Path, metavar="DIR", help="a cpf fleet --sim run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--delay-s", type=float, default=0.0)
    args = parser.parse_args()
    mission = load_mission(args.mission)
    ref, ref_wall = dict(RECORDED), None
    if args.compare is not None:
        ref = json.loads((args.compare / "summary.json").read_text())
        ref_wall = ref.get("wall_time_s")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        cpu0 = time.process_time()
        result = fly(mission, args.mission, out,
                     Options(seed=args.seed, loss=args.loss, delay_s=args.delay_s))  # fmt: skip
        cpu_s = time.process_time() - cpu0
        s = write_report(mission, out, figures=False)
    codes = result.exit_codes
    print(f"mission {mission.name} ({args.mission}), {len(mission.ids)} vehicles, seed "
          f"{args.seed}, loss {args.loss:g}, delay {args.delay_s:g} s; exit codes {codes}")
    speed, cpu_speed = result.virtual_s / result.wall_s, result.virtual_s / cpu_s
    print(f"virtual {result.virtual_s:.1f} s in {result.wall_s:.2f} s wall ({speed:.1f}x real "
          f"time), {cpu_s:.2f} s CPU ({cpu_speed:.1f}x)")  # fmt: skip
    if ref_wall:
        print(f"cpf fleet --sim took {ref_wall:.1f} s wall: {ref_wall / result.wall_s:.1f}x faster")
    print(f"loop blocked at most {1000 * result.blocked_worst_s:.1f} ms ({result.blocked_by})")
    print(f"{'figure':<22} {'in-process':>11} {'--sim':>9} {'diff':>9}")
    rows = (("arrival_mean_s", 0.05, "abs"), ("arrival_spread_s", None, "abs"),
            ("message_ratio", 0.10, "rel"))  # fmt: skip
    ok = speed >= 10.0 or cpu_speed >= 10.0
    for key, bound, kind in rows:
        a, b = s[key], ref[key]
        diff = a - b if kind == "abs" else (a - b) / b
        within = bound is None or abs(diff) <= bound
        ok &= within
        text = f"{diff:+.4f}" if kind == "abs" else f"{100 * diff:+.1f} %"
        print(f"{key:<22} {a:>11.4f} {b:>9.4f} {text:>9}{'' if within else '  OUT OF BOUNDS'}")
    print(f"messages sent {s['messages_sent']}, min separation {s['min_separation_m']} m, "
          f"every phase {s.get('min_separation_all_phases_m')} m")
    print("within the bounds" if ok else "NOT within the bounds")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
