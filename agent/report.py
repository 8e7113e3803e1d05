"""Flight report: summary.json and PNG figures computed from flight logs plus the mission.

Works on any set of `flight-<id>.csv` files (from `cpf simulate` or from real agent processes,
whose ticks need not be aligned): cross-vehicle quantities are taken on a common grid at the
mission's control rate, with each log linearly interpolated onto it.

summary.json keys (times in mission seconds):
    mission, mission_id, trigger, vehicles, arrival_s (first time γ_i reaches t_f, interpolated
    within the tick; null if never), arrival_mean_s, arrival_spread_s (max − min),
    coordination_error_at_arrival_s (max_ij |γ_i − γ_j| at the first arrival),
    settle_band_s, settle_s (first time after which max_ij |γ_i − γ_j| stays below the band),
    events (sent rows after each log's first row, which is the initial transmission),
    events_first_5s, min_inter_event_s (null if fewer than two events), messages_sent (all sent
    rows), periodic_messages (ticks logged: what a broadcast at the control rate would send),
    message_ratio (events and the initial transmission: messages_sent / periodic_messages),
    keepalives (per vehicle: repeats of the last event sample, the `tx_keepalives` column's
    last value; 0 where a log has no such column), keepalives_sent, keepalive_ratio,
    messages_total (messages_sent + keepalives_sent), messages_total_ratio,
    max_path_following_error_m (per vehicle and overall, until each vehicle's
    arrival; the hold at the final point is max_path_following_error_after_arrival_m),
    min_separation_m (flown, and when/which pair), sim_time_s, wall_time_s, plus caller extras
    (seed, loss, delay_s, h, ...). `write_report(..., vehicles=[...])` computes all of them over
    those vehicles only (`cpf fleet`: the ones that completed) and adds figures_over and lost.

Public API:
    load_logs(out_dir, mission, paths=None) -> dict[int, FlightLog]
    summarize(mission, logs, *, trigger=None, settle_band_s=0.1, sim_time_s=None,
              wall_time_s=None, extra=None) -> dict
    draw_figures(mission, logs, out_dir) -> list[Path]
    write_report(mission, out_dir, *, settle_band_s=0.1, wall_time_s=None, extra=None,
                 figures=True, paths=None) -> dict   (reads the logs, writes summary.json + PNGs)
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np

from agent.core.planner import closest_approach
from agent.flightlog import FlightLog, log_path, read_flight_log
from protocol.errors import ConfigError
from protocol.mission import Mission


def load_logs(
    out_dir: str | Path, mission: Mission, paths: dict[int, Path] | None = None,
    vehicles: list[int] | None = None,
) -> dict[int, FlightLog]:
    """Every vehicle's flight log (or of `vehicles` only): `paths[id]` where given, else
    flight-<id>.csv in out_dir."""
    logs = {}
    for i in mission.ids if vehicles is None else [i for i in mission.ids if i in vehicles]:
        path = paths[i] if paths and i in paths else log_path(out_dir, i)
        if not path.exists():
            raise ConfigError(f"{path}: missing flight log of vehicle {i}")
        log = read_flight_log(path)
        if len(log) == 0:
            raise ConfigError(f"{path}: flight log of vehicle {i} has no rows")
        logs[i] = log
    return logs


def _arrival(log: FlightLog, t_f: float) -> float | None:
    t, g = log["t_s"], log["gamma"]
    hit = np.flatnonzero(g >= t_f - 1e-9)
    if hit.size == 0:
        return None
    k = int(hit[0])
    if k == 0:
        return float(t[k])
    # γ is clamped at t_f on the arrival row, so extrapolate from the row before at its rate.
    dt, rate = t[k] - t[k - 1], log["gamma_dot"][k - 1]
    frac = (t_f - g[k - 1]) / (rate * dt) if rate > 0 else 1.0
    return float(t[k - 1] + min(max(frac, 0.0), 1.0) * dt)


def _grid(logs: dict[int, FlightLog], rate_hz: float) -> np.ndarray:
    t0 = max(float(log["t_s"][0]) for log in logs.values())
    t1 = min(float(log["t_s"][-1]) for log in logs.values())
    n = max(int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1, 1)
    return t0 + np.arange(n) / rate_hz


def _on_grid(log: FlightLog, name: str, grid: np.ndarray) -> np.ndarray:
    return np.interp(grid, log["t_s"], log[name])


def _event_times(log: FlightLog) -> np.ndarray:
    t, s = log["t_s"], log["sent"]
    return t[1:][s[1:] > 0.5]


def _keepalive_times(log: FlightLog) -> np.ndarray:
    if "tx_keepalives" not in log.columns or len(log) < 2:
        return np.zeros(0)
    return log["t_s"][1:][np.diff(log["tx_keepalives"]) > 0.5]


def _keepalives(log: FlightLog) -> int:
    """Keepalives the log's vehicle sent (its cumulative `tx_keepalives`; 0 without one)."""
    if "tx_keepalives" not in log.columns or not len(log):
        return 0
    last = float(log["tx_keepalives"][-1])
    return int(last) if math.isfinite(last) else 0


def _r(x: float | None, nd: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


TRUTH_FILE = "sim-truth.csv"  # the simulator's ground truth, written by `cpf fleet --sim`


def truth_separation(path: Path, mission: Mission) -> dict:
    """Closest approach of any two airborne vehicles over the simulator's ground truth (every
    phase: takeoff, staging, run-up, coordination, braking, landing), from `cpf sim --log`."""
    import csv

    from protocol.frames import Geodetic, geodetic_to_enu_m

    rows: dict[float, dict[int, np.ndarray]] = {}
    with path.open(newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            try:
                if int(r["landed_state"]) == 1:  # on the ground
                    continue
                point = Geodetic(float(r["lat_deg"]), float(r["lon_deg"]), float(r["alt_m"]))
                t, sysid = float(r["t_s"]), int(r["sysid"])
            except (KeyError, TypeError, ValueError):
                break  # a truncated last row
            rows.setdefault(t, {})[sysid] = geodetic_to_enu_m(point, mission.origin)
    best: tuple[float, list[int] | None, float | None] = (math.inf, None, None)
    for t, at in rows.items():
        ids = sorted(at)
        for a, b in itertools.combinations(ids, 2):
            d = float(np.linalg.norm(at[a] - at[b]))
            if d < best[0]:
                best = (d, [a, b], t)
    return {
        "min_separation_all_phases_m": _r(best[0], 3) if best[1] else None,
        "min_separation_all_phases_pair": best[1],
        "min_separation_all_phases_sim_t_s": _r(best[2], 2),
    }


def summarize(
    mission: Mission,
    logs: dict[int, FlightLog],
    *,
    trigger: str | None = None,
    settle_band_s: float = 0.1,
    sim_time_s: float | None = None,
    wall_time_s: float | None = None,
    extra: dict | None = None,
) -> dict:
    ids = [i for i in mission.ids if i in logs]
    t_f = mission.duration_s
    arrivals = [_arrival(logs[i], t_f) for i in ids]
    arrived = [a for a in arrivals if a is not None]
    grid = _grid({i: logs[i] for i in ids}, mission.rate_hz)
    gam = np.vstack([_on_grid(logs[i], "gamma", grid) for i in ids])
    spread = gam.max(axis=0) - gam.min(axis=0)

    coord_at_arrival = None
    if arrived:
        first = min(arrived)
        at = np.array([np.interp(first, logs[i]["t_s"], logs[i]["gamma"]) for i in ids])
        coord_at_arrival = float(at.max() - at.min())
    above = np.flatnonzero(spread >= settle_band_s)
    if above.size == 0:
        settle = float(grid[0])
    elif above[-1] + 1 < grid.size:
        settle = float(grid[above[-1] + 1])
    else:
        settle = None

    events, first5, min_gap, sent = [], [], [], []
    for i in ids:
        ev = _event_times(logs[i])
        events.append(int(ev.size))
        first5.append(int((ev < float(logs[i]["t_s"][0]) + 5.0).sum()))
        min_gap.append(_r(float(np.diff(ev).min())) if ev.size >= 2 else None)
        sent.append(int((logs[i]["sent"] > 0.5).sum()))
    periodic = sum(len(logs[i]) for i in ids)
    keepalives = [_keepalives(logs[i]) for i in ids]
    total = sum(sent) + sum(keepalives)

    pos = np.stack([np.column_stack([_on_grid(logs[i], c, grid) for c in
                                     ("pos_e_m", "pos_n_m", "pos_u_m")]) for i in ids])
    closest = closest_approach(pos, grid)
    best = (
        (closest.distance_m, (ids[closest.pair[0]], ids[closest.pair[1]]), closest.t_s)
        if math.isfinite(closest.distance_m)
        else (math.inf, None, None)
    )
    epf, epf_hold = [], []
    for i in ids:
        e, done = logs[i]["e_pf_m"], logs[i]["arrived"] > 0.5
        epf.append(float(np.nanmax(e[~done])) if (~done).any() else math.nan)
        epf_hold.append(float(np.nanmax(e[done])) if done.any() else math.nan)

    kind = trigger or mission.trigger.kind
    if sim_time_s is None:
        sim_time_s = max(float(logs[i]["t_s"][-1] - logs[i]["t_s"][0]) for i in ids)
    summary = {
        "mission": mission.name,
        "mission_id": mission.mission_id,
        "trigger": kind,
        "vehicles": ids,
        "arrival_s": [_r(a) for a in arrivals],
        "arrival_mean_s": _r(float(np.mean(arrived))) if arrived else None,
        "arrival_spread_s": _r(max(arrived) - min(arrived)) if len(arrived) == len(ids)
        else None,
        "coordination_error_at_arrival_s": _r(coord_at_arrival, 5),
        "settle_band_s": settle_band_s,
        "settle_s": _r(settle),
        "max_coordination_error_s": _r(float(spread.max()), 5),
        "events": events,
        "events_first_5s": first5,
        "min_inter_event_s": min_gap,
        "messages_sent": int(sum(sent)),
        "messages_sent_per_vehicle": sent,
        "periodic_messages": int(periodic),
        "message_ratio": _r(sum(sent) / periodic, 5) if periodic else None,
        "keepalives": keepalives,
        "keepalives_sent": int(sum(keepalives)),
        "keepalive_ratio": _r(sum(keepalives) / periodic, 5) if periodic else None,
        "messages_total": int(total),
        "messages_total_ratio": _r(total / periodic, 5) if periodic else None,
        "max_path_following_error_m": _r(float(np.nanmax(epf)), 3)
        if not all(math.isnan(e) for e in epf) else None,
        "max_path_following_error_per_vehicle_m": [_r(e, 3) for e in epf],
        "max_path_following_error_after_arrival_m": _r(float(np.nanmax(epf_hold)), 3)
        if not all(math.isnan(e) for e in epf_hold) else None,
        "min_separation_m": _r(best[0], 3) if best[1] else None,
        "min_separation_pair": list(best[1]) if best[1] else None,
        "min_separation_t_s": _r(best[2], 3),
        "sim_time_s": _r(sim_time_s),
        "wall_time_s": _r(wall_time_s),
        "realtime_factor": _r(sim_time_s / wall_time_s, 1) if wall_time_s else None,
    }
    summary.update(extra or {})
    return summary


def draw_figures(mission: Mission, logs: dict[int, FlightLog], out_dir: str | Path) -> list[Path]:
    """The PNG figures into `out_dir` (`agent.figures`, which imports matplotlib); their paths."""
    from agent.figures import draw_figures as draw

    return draw(mission, logs, out_dir)


def write_report(
    mission: Mission,
    out_dir: str | Path,
    *,
    trigger: str | None = None,
    settle_band_s: float = 0.1,
    sim_time_s: float | None = None,
    wall_time_s: float | None = None,
    extra: dict | None = None,
    figures: bool = True,
    paths: dict[int, Path] | None = None,
    vehicles: list[int] | None = None,
) -> dict:
    """Read flight-<id>.csv from `out_dir` (or `paths`), write summary.json (and figures) into
    `out_dir`, return the dict. With the simulator's ground truth beside the logs
    (`TRUTH_FILE`), the closest approach over every phase is added. `vehicles`: the figures
    over these only (a fleet's vehicles that completed; the others are named in `lost`)."""
    logs = load_logs(out_dir, mission, paths, vehicles)
    if vehicles is not None:
        lost = [i for i in mission.ids if i not in vehicles]
        extra = {**(extra or {}), "figures_over": list(logs), "lost": lost}
    truth = Path(out_dir) / TRUTH_FILE
    if truth.is_file():
        extra = {**truth_separation(truth, mission), **(extra or {})}
    summary = summarize(
        mission,
        logs,
        trigger=trigger,
        settle_band_s=settle_band_s,
        sim_time_s=sim_time_s,
        wall_time_s=wall_time_s,
        extra=extra,
    )
    if figures:
        summary["figures"] = [p.name for p in draw_figures(mission, logs, out_dir)]
    (Path(out_dir) / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
