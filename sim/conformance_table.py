"""Side by side: each PX4 reference figure, what the bundled simulator makes of it, the
tolerance and whether it holds. Reference figures are read from ../shared/px4-reference at
run time; PX4 durations (wall clock in the recording) are turned into PX4 seconds with the
boot's `timebase` before comparing, velocities are per PX4 second already.

Tolerances (issue 7): top speeds and climb/descent clamps ±5 %; accelerations, rise, settle
and profile times ±15 %; failsafe timings ±0.3 s; altitudes ±0.3 m; tracking errors within
max(1 m, 50 % of PX4's); the land descent profile by altitude band ±25 % (PX4's EKF ground
drifted 0.45 m in that recording); mode sequences, ACK results and messages exactly.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from protocol.errors import ConfigError
from sim import conformance as c
from sim.conformance_rows import build


@dataclass(frozen=True)
class Row:
    scenario: str
    figure: str
    px4: object
    sim: object
    tolerance: str
    ok: bool


def _check(kind: str, px4, sim) -> tuple[str, bool]:
    if kind.startswith("rel"):
        tol = float(kind[3:]) / 100.0
        ok = sim is not None and px4 is not None and abs(sim - px4) <= tol * abs(px4)
        return f"±{kind[3:]} %", ok
    if kind.startswith("abs"):
        tol = float(kind[3:])
        ok = sim is not None and px4 is not None and abs(sim - px4) <= tol
        return f"±{kind[3:]}", ok
    if kind == "track":
        ok = sim is not None and abs(sim - px4) <= max(1.0, 0.5 * abs(px4))
        return "±max(1 m, 50 %)", ok
    if kind == "range":  # px4 = (lo, hi) of PX4 figures, ±5 % beyond
        lo, hi = px4
        return "in PX4 range ±5 %", sim is not None and 0.95 * lo <= sim <= 1.05 * hi
    return "same", px4 == sim


def _fmt(x) -> str:
    if isinstance(x, float):
        return "n/a" if math.isnan(x) else f"{x:.3f}"
    if isinstance(x, tuple) and len(x) == 2 and all(isinstance(v, float) for v in x):
        return f"{x[0]:.3f}..{x[1]:.3f}"
    if isinstance(x, list | tuple):
        return " → ".join(str(v) for v in x) if x else "(none)"
    return "n/a" if x is None else str(x)


def rows(ref: c.Reference, airframe: str | None = None, only: set[str] | None = None) -> list[Row]:
    """Fly every scenario (or those in `only`) and compare; one Row per figure."""
    out: list[Row] = []

    def add(scn, fig, kind, px4, sim):
        tol, ok = _check(kind, px4, sim)
        out.append(Row(scn, fig, px4, sim, tol, ok))

    build(ref, airframe, only, add)
    return out


def table(rs: list[Row]) -> str:
    head = ("scenario", "figure", "PX4", "cpf sim", "tolerance", "ok")
    body = [(r.scenario, r.figure, _fmt(r.px4), _fmt(r.sim), r.tolerance, "ok" if r.ok else "FAIL")
            for r in rs]  # fmt: skip
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(6)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)) for row in body]
    n_ok = sum(r.ok for r in rs)
    lines.append(f"{n_ok}/{len(rs)} figures within tolerance")
    return "\n".join(lines)


def default_reference() -> Path:
    """../shared/px4-reference beside the repository (where CI puts it)."""
    return Path(__file__).resolve().parents[2] / "shared" / "px4-reference"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="px4-conformance", description=__doc__.split("\n")[0])
    ap.add_argument("--reference", type=Path, default=None, help="the px4-reference folder")
    ap.add_argument("--airframe", default=None, help="airframe to fly (default px4-sih-quad)")
    ap.add_argument("--only", action="append", metavar="SCENARIO", help="repeatable")
    args = ap.parse_args(argv)
    try:
        ref = c.Reference(args.reference or default_reference())
        rs = rows(ref, args.airframe, set(args.only) if args.only else None)
    except (FileNotFoundError, ConfigError) as exc:
        print(f"px4-conformance: {exc}", file=sys.stderr)
        return 2
    print(table(rs))
    return 0 if all(r.ok for r in rs) else 1


if __name__ == "__main__":
    sys.exit(main())
