"""Side by side: each PX4 reference figure, what the bundled simulator makes of it, the
tolerance and whether it holds. Reference figures are read from ../shared/px4-reference at
run time; PX4 durations (wall clock in the recording) are turned into PX4 seconds with the
boot's `timebase` before comparing, velocities are per PX4 second already.

Tolerances (issue 7): top speeds and climb/descent clamps ±5 %; accelerations, rise, settle
and profile times ±15 %; failsafe timings ±0.3 s; altitudes ±0.3 m; tracking errors within
max(1 m, 50 % of PX4's); the land descent profile by altitude band ±25 % (PX4's EKF ground
drifted 0.45 m in that recording); mode sequences, ACK results and messages exactly.

KNOWN lists the figures where cpf sim is still outside the tolerance, each with what the
recording shows; the table marks them "known" (not "ok") and the test insists that they
still differ, so a fix has to remove them from the list.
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

KNOWN: dict[tuple[str, str], str] = {
    ("velocity_vertical", "climb_3 t to 90 % (s)"):
        "PX4 creeps from 87 % to 90 % of the command for 0.7 s; cpf sim's climb rate is within "
        "2 % of PX4's throughout (2.66 vs 2.62 m/s at 1 s), so it crosses 90 % 0.35 s sooner",
    ("velocity_vertical", "descend_1.5 t to 90 % (s)"):
        "PX4 descends slower in the first second (1.23 vs 1.29 m/s at 1 s) and creeps to 90 %; "
        "the settled rate agrees within 3 %",
    ("position_step", "settle_time_2pct_band_s"):
        "cpf sim overshoots 1.18 m where PX4 overshoots 0.98 m (within ±0.3 m) and needs 1.3 s "
        "longer to come back inside ±2 % of the step",
    ("land", "land() → landed (s)"):
        "PX4's EKF reported 0.3-0.5 m/s of descent for ~5 s while the vehicle sat on the "
        "ground (land.csv 18-25 s, down_m +0.1 → +0.6), holding off its land detector "
        "(|vz| < LNDMC_Z_VEL_MAX); it also crawled at ~0.2 m/s below 1 m where MPC_LAND_CRWL "
        "says 0.3; cpf sim's estimate is the truth",
    ("land", "land() → disarmed (s)"): "follows from land() → landed (same cause)",
}  # fmt: skip


@dataclass(frozen=True)
class Row:
    scenario: str
    figure: str
    px4: object
    sim: object
    tolerance: str
    ok: bool

    @property
    def known(self) -> str | None:
        """Why this figure is a known difference (None: it must be within tolerance)."""
        return KNOWN.get((self.scenario, self.figure))

    @property
    def verdict(self) -> str:
        return "ok" if self.ok else ("known" if self.known else "FAIL")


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
    def cell(x) -> str:  # long message lists stay readable; the test compares them whole
        text = _fmt(x)
        return text if len(text) <= 44 else text[:43] + "…"

    body = [(r.scenario, r.figure, cell(r.px4), cell(r.sim), r.tolerance, r.verdict)
            for r in rs]  # fmt: skip
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(6)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)) for row in body]
    n_ok = sum(r.ok for r in rs)
    lines.append(f"{n_ok}/{len(rs)} figures within tolerance")
    known = [r for r in rs if not r.ok and r.known]
    if known:
        lines.append("known differences:")
        lines += [f"  {r.scenario} · {r.figure}: {r.known}" for r in known]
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
    return 0 if all(r.ok or r.known for r in rs) else 1


if __name__ == "__main__":
    sys.exit(main())
