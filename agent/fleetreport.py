"""How `cpf fleet` ends: the report over the vehicles that completed, one line per vehicle from
what telemetry showed (`agent.outcomes`), and a summary.json that says a failed run failed."""

from __future__ import annotations

import argparse
import asyncio
import threading
from pathlib import Path

from agent import logs
from agent.fleetdir import Plan
from agent.outcomes import outcome_lines, run_facts, vehicle_outcomes, write_failure_summary
from protocol.errors import ConfigError, CpfError

log = logs.get("fleet")


def fly_and_report(args: argparse.Namespace, mission, out: Path, plan: Plan, fly) -> int:
    """The flight (`fly`: `agent.fleet.fly_fleet`), then the report from its logs; the exit
    code."""
    from agent.homecheck import HomeMismatch
    from agent.report import write_report

    record: dict = {}
    if not args.no_figures:  # matplotlib imported while the vehicles fly, not after they land
        threading.Thread(target=_prepare_figures, name="figures import", daemon=True).start()
    try:
        result = asyncio.run(fly(args, mission, out, plan, record))
    except ConfigError:
        raise
    except HomeMismatch as exc:
        log.error(f"refused before arming: {exc}")
        return 1
    except CpfError as exc:
        log.error(f"failed: {exc}")
        return _failed(args, mission, out, record, str(exc))
    codes = result["exit_codes"]
    outcomes = vehicle_outcomes(mission, out, result)
    missing = [v for v in mission.ids if not (out / f"flight-{v}.csv").is_file()]
    if missing:
        why = f"no flight log from vehicles {missing}; see {out / 'logs'}"
        log.error(why)
        return _failed(args, mission, out, result, why)
    completed = [v for v, o in outcomes.items() if o["completed"]]
    if not completed:
        return _failed(args, mission, out, result, "no vehicle completed the mission")
    try:  # the coordination figures over the vehicles that completed, the others named
        summary = write_report(
            mission, out, wall_time_s=result["wall_time_s"], figures=not args.no_figures,
            extra={**run_facts(args, mission, result, outcomes),
                   "ok": len(completed) == len(mission.ids)},
            vehicles=None if len(completed) == len(mission.ids) else completed,
        )  # fmt: skip
    except ConfigError as exc:  # a flight log the report cannot use (e.g. stopped before a row)
        log.error(f"no report: {exc}")
        return _failed(args, mission, out, result, f"no report: {exc}")
    over = "" if "lost" not in summary else (
        f"over vehicles {completed} (not completed: {summary['lost']}): ")
    log.info(
        f"{over}arrival mean {summary['arrival_mean_s']} s, spread "
        f"{summary['arrival_spread_s']} s, message ratio {summary['message_ratio']}, "
        f"min separation {summary['min_separation_m']} m"
        + (f" (every phase, simulator truth: {summary['min_separation_all_phases_m']} m)"
           if "min_separation_all_phases_m" in summary else ""),
    )
    for vid, line in zip(outcomes, outcome_lines(outcomes), strict=True):
        (log.info if outcomes[vid]["completed"] else log.error)(line)
    log.info(f"report in {out}")
    ok = all(codes.get(v) == 0 for v in mission.ids) and not result["interrupted"]
    return 0 if ok and all(o["completed"] for o in outcomes.values()) else 1


def _prepare_figures() -> None:
    try:
        from agent.figures import prepare

        prepare()
    except ImportError:  # no matplotlib: the report says so when it draws
        pass


def _failed(args: argparse.Namespace, mission, out: Path, record: dict, why: str) -> int:
    """A run that failed: the line per vehicle, and a summary.json that says it failed (no
    coordination figures), so a failed run never looks finished; exit code 1."""
    outcomes = vehicle_outcomes(mission, out, record)
    if record.get("exit_codes"):
        for line in outcome_lines(outcomes):
            log.error(line)
    facts = run_facts(args, mission, record, outcomes)
    write_failure_summary(out, mission, why, {**facts, "wall_time_s": record.get("wall_time_s")})
    log.error(f"every process it started is stopped; logs in {out / 'logs'}")
    return 1
