"""Progress of a fleet run as the operator sees it: each vehicle's phase from its STATUS, and
γ, γ̇ − γ̇_d, e_PF and events sent from the tail of its growing flight log."""

from __future__ import annotations

import math
import os
from pathlib import Path


def phase_name(code: int | None) -> str:
    """The agent's lifecycle phase for the state code its STATUS carries ("-" if unknown)."""
    from protocol.lifecycle import Phase

    try:
        return Phase(code).name
    except ValueError:
        return "-"


class LogTail:
    """The last complete row of a growing flight-<id>.csv, read without blocking the writer."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: list[str] | None = None

    def last(self) -> dict[str, float] | None:
        try:
            with self.path.open("rb") as f:
                if self.header is None:
                    self.header = f.readline().decode().strip().split(",")
                f.seek(0, os.SEEK_END)
                size = f.tell()
                f.seek(max(0, size - 8192))
                chunk = f.read().decode(errors="replace")
        except OSError:
            return None
        rows = [r for r in chunk.split("\n")[:-1] if r and not r.startswith("t_s")]
        if not rows or self.header is None:
            return None
        cells = rows[-1].split(",")
        if len(cells) != len(self.header):
            return None
        try:
            return {k: float(v) for k, v in zip(self.header, cells, strict=True)}
        except ValueError:
            return None


def progress_line(mission, phases: dict[int, int], tails: dict[int, LogTail]) -> str:
    from agent.core.pace import PaceSchedule

    pace = PaceSchedule.from_spec(mission.pace)
    parts = []
    for vid in mission.ids:
        phase = phase_name(phases.get(vid))
        row = tails[vid].last()
        if row is None or phase not in ("COORDINATING", "ARRIVED"):
            parts.append(f"{vid}:{phase}")
            continue
        if row.get("arrived", 0.0) > 0.5:
            parts.append(f"{vid}:{phase} γ=t_f (arrived) tx={int(row.get('tx_messages', 0))}")
            continue
        d_rate = row["gamma_dot"] - pace.rate(row["t_s"])
        parts.append(
            f"{vid}:{phase} γ={row['gamma']:.2f} γ̇−γ̇d={d_rate:+.3f} "
            f"ePF={row['e_pf_m']:.2f}m tx={int(row.get('tx_messages', math.nan))}"
        )
    return " | ".join(parts)


class Progress:
    """When to print a progress line: whenever a vehicle's phase changes, and every
    `every_s` seconds while some vehicle is COORDINATING; never just because time passed
    while everyone sits in one phase (a plain terminal and a CI log stay readable)."""

    def __init__(self, every_s: float = 3.0) -> None:
        self.every_s = every_s
        self.last_phases: dict[int, int] | None = None
        self.last_t_s = -math.inf

    def due(self, phases: dict[int, int], now_s: float) -> bool:
        from protocol.lifecycle import Phase

        changed = phases != self.last_phases
        coordinating = any(code == Phase.COORDINATING for code in phases.values())
        if changed or (coordinating and now_s - self.last_t_s >= self.every_s):
            self.last_phases = dict(phases)
            self.last_t_s = now_s
            return True
        return False
