"""`cpf report MISSION DIR [DIR ...]`: summary.json and figures from the agents' logs alone.

After a flight of PX4 SITL or real vehicles each companion computer holds its own
`flight-<id>.csv` and `events-<id>.jsonl`; copy them anywhere (one directory for all, or one
per vehicle) and this command makes the same report `cpf fleet` and `cpf simulate` write,
with the same code (`agent.report.write_report`). DIRs are searched recursively.

Refused, one line each: no log of a vehicle of the mission, two logs of the same vehicle, or
an event log whose `agent_started` names another mission id (a different mission file).
The report goes into `--out` (default: the single DIR given); existing logs are never moved or
rewritten, only summary.json and the PNGs are (re)written there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from protocol import keys
from protocol.errors import ConfigError
from protocol.mission import Mission, load_mission


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="the mission file the vehicles flew")
    parser.add_argument("dirs", type=Path, nargs="+", metavar="DIR",
                        help="directories holding flight-<id>.csv / events-<id>.jsonl")
    parser.add_argument("--out", type=Path, default=None,
                        help="where summary.json and the figures go (default: the one DIR)")
    parser.add_argument("--no-figures", action="store_true", help="write summary.json only")


def find_logs(mission: Mission, dirs: list[Path]) -> dict[int, Path]:
    """flight-<id>.csv of every vehicle of the mission, searched recursively in `dirs`."""
    found: dict[int, Path] = {}
    for d in dirs:
        if not d.is_dir():
            raise ConfigError(f"{d}: not a directory")
        for vid in mission.ids:
            for path in sorted(d.rglob(f"flight-{vid}.csv")):
                if vid in found and found[vid].resolve() != path.resolve():
                    raise ConfigError(
                        f"two flight logs of vehicle {vid}: {found[vid]} and {path}; "
                        "give directories that hold one flight each"
                    )
                found[vid] = path
    missing = [v for v in mission.ids if v not in found]
    if missing:
        where = ", ".join(str(d) for d in dirs)
        raise ConfigError(f"no flight-<id>.csv of vehicles {missing} under {where}")
    return found


def check_mission_ids(mission: Mission, logs: dict[int, Path]) -> None:
    from agent.runtime.events import read_events

    want = keys.mission_segment(mission.mission_id)
    for vid, path in logs.items():
        events = path.with_name(f"events-{vid}.jsonl")
        if not events.is_file():
            continue
        for record in read_events(events):
            got = record.get("mission_id")
            if record.get("event") == "agent_started" and got not in (None, want):
                raise ConfigError(
                    f"{events}: vehicle {vid} flew mission id {got}, not {want} of "
                    f"{mission.name!r}: give the mission file it flew"
                )


def run(args: argparse.Namespace) -> int:
    from agent.report import write_report

    mission = load_mission(args.mission)
    logs = find_logs(mission, args.dirs)
    check_mission_ids(mission, logs)
    out = args.out
    if out is None:
        if len(args.dirs) != 1:
            raise ConfigError("--out: give the directory for the report (several DIRs given)")
        out = args.dirs[0]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror})") from None
    summary = write_report(
        mission, out, figures=not args.no_figures, paths=logs, extra={"runner": "cpf report"}
    )
    print(
        f"cpf report: arrival mean {summary['arrival_mean_s']} s, spread "
        f"{summary['arrival_spread_s']} s, messages {summary['messages_sent']} "
        f"(ratio {summary['message_ratio']}); report in {out}"
    )
    return 0
