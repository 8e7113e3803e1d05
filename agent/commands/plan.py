"""`cpf plan SPEC --out MISSION`: plan collision-free trajectories and write the mission file.

A planning spec is a mission file whose vehicles give `start_enu_m` and `end_enu_m` instead of
control points, plus a `[plan]` table:

    [plan]
    min_separation_m = 10.0     # required: of the planned curves p_d,i on [0, t_f]
    min_flown_separation_m = 9.0  # of the whole flight (run-up, coordination, braking);
                                  # default 0.9 × min_separation_m
    run_up_accel_m_s2 = 3.0     # the agents' flying start, as in their agent files
    max_speed_m_s = 8.0         # optional extra limit: 3-D speed at pace 1 (default none)
    max_accel_m_s2 = 6.0        # optional extra limit: 3-D acceleration at pace 1 (default none)
    degree = 7                  # Bezier degree of every trajectory
    seed = 0                    # initial-guess perturbation; recorded in the mission header
    start_at_rest = false       # zero velocity at t = 0 (vehicles start from hover)
    end_at_rest = false
    margin_m = 0.5              # extra separation asked of the optimiser's samples

Every other table is checked exactly as in a mission file, `[envelope]` included: the planner
keeps every vehicle inside the envelope at the schedule's highest pace (max γ̇_d × path speed;
horizontal and vertical speeds and accelerations separately, agent.core.envelope), and the
[plan] limits, if given, apply at pace 1 on top of it. The mission is written only if the dense
re-check keeps every pair of planned curves at least `min_separation_m` apart, the whole flight
as the agents fly it (agent.core.flown) at least `min_flown_separation_m` apart, and every
vehicle within the envelope and the limits; otherwise the command says which vehicles, which
figure, where and when.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agent.core.envelope import describe, exceeded, highest_pace
from agent.core.flown import flown
from agent.core.pace import PaceSchedule
from agent.core.planner import PlanRequest, PlanResult, plan
from protocol.errors import ConfigError
from protocol.mission import Mission, format_mission, load_mission, load_toml, mission_from_doc
from protocol.validate import Problems, check_keys, integer, number, vec3, within

_PLAN_KEYS = {
    "min_separation_m": True,
    "min_flown_separation_m": False,
    "run_up_accel_m_s2": False,
    "max_speed_m_s": False,
    "max_accel_m_s2": False,
    "degree": False,
    "seed": False,
    "start_at_rest": False,
    "end_at_rest": False,
    "margin_m": False,
}
_VEHICLE_KEYS = {"id": True, "start_enu_m": True, "end_enu_m": True, "initial_offset_enu_m": False}
MAX_DEGREE = 20  # beyond this Bernstein bases lose precision and SLSQP slows to a crawl
_SPEED_TOLERANCE = 1.01  # the optimiser meets limits on samples; allow 1 % between them
_NONE = float("inf")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", type=Path, help="planning spec, e.g. configs/plans/paper.toml")
    parser.add_argument("--out", type=Path, required=True, help="mission file to write")
    parser.add_argument("--seed", type=int, help="override [plan].seed")
    parser.add_argument("--force", action="store_true", help="overwrite an existing mission file")


def _bool(p: Problems, key: str, x: Any) -> bool | None:
    if not isinstance(x, bool):
        p.add(key, f"expected true or false, got {x!r}")
        return None
    return x


@dataclass(frozen=True)
class FlightCheck:
    """What the whole flight (run-up, coordination, braking) must keep: agent.core.flown."""

    min_separation_m: float
    run_up_accel_m_s2: float


def parse_spec(data: bytes, source: str) -> tuple[Mission, PlanRequest, FlightCheck]:
    """The spec's mission (straight-line placeholder trajectories), the planner request and
    what the flown re-check asks."""
    doc = load_toml(data, source)
    p = Problems(source)
    raw_plan = doc.pop("plan", None)
    if not isinstance(raw_plan, dict):
        p.add("[plan]", "missing table: a planning spec needs at least min_separation_m")
        raw_plan = {}
    check_keys(p, "plan", raw_plan, _PLAN_KEYS, hint_optional=True)
    sep = number(p, "plan.min_separation_m", raw_plan.get("min_separation_m", 0), positive=True)
    flown_sep = None
    if "min_flown_separation_m" in raw_plan:
        flown_sep = number(
            p, "plan.min_flown_separation_m", raw_plan["min_flown_separation_m"], positive=True
        )
    run_up = within(p, "plan.run_up_accel_m_s2", raw_plan.get("run_up_accel_m_s2", 3.0), 0, 10)
    speed, accel = (
        number(p, f"plan.{k}", raw_plan[k], positive=True) if k in raw_plan else _NONE
        for k in ("max_speed_m_s", "max_accel_m_s2")
    )
    margin = number(p, "plan.margin_m", raw_plan.get("margin_m", 0.5), nonneg=True)
    degree = integer(p, "plan.degree", raw_plan.get("degree", 7), 3, MAX_DEGREE)
    seed = integer(p, "plan.seed", raw_plan.get("seed", 0), 0, 2**32 - 1)
    at_rest = [
        _bool(p, f"plan.{k}", raw_plan.get(k, False)) for k in ("start_at_rest", "end_at_rest")
    ]

    starts, ends = [], []
    raw_vehicles = doc.get("vehicles")
    if isinstance(raw_vehicles, list) and all(isinstance(v, dict) for v in raw_vehicles):
        for k, v in enumerate(raw_vehicles):
            check_keys(p, f"vehicles[{k}]", v, _VEHICLE_KEYS)
            start = vec3(p, f"vehicles[{k}].start_enu_m", v.pop("start_enu_m", None))
            end = vec3(p, f"vehicles[{k}].end_enu_m", v.pop("end_enu_m", None))
            starts.append(start)
            ends.append(end)
            if start is not None and end is not None:
                v["control_points_enu_m"] = [list(start), list(end)]
    p.raise_if_any()
    # The mission part is checked exactly like a mission file (ids, edges, gains, ...).
    mission = mission_from_doc(doc, source)
    # Mission.vehicles is id-sorted; doc["vehicles"] is a list of tables (mission_from_doc said so)
    order = np.argsort([int(v["id"]) for v in doc["vehicles"]])
    assert sep is not None and speed is not None and accel is not None and margin is not None
    assert degree is not None and seed is not None and None not in at_rest and run_up is not None
    pace = PaceSchedule.from_spec(mission.pace)
    request = PlanRequest(
        starts_enu_m=np.array(starts)[order],
        ends_enu_m=np.array(ends)[order],
        t_f_s=mission.duration_s,
        min_separation_m=sep,
        max_speed_m_s=speed,
        max_accel_m_s2=accel,
        envelope=mission.envelope,
        pace=highest_pace(pace),
        pace_ramp_per_s2=pace.ramp_per_s2 or 0.0,
        degree=degree,
        start_at_rest=bool(at_rest[0]),
        end_at_rest=bool(at_rest[1]),
        margin_m=margin,
        seed=seed,
    )
    check = FlightCheck(flown_sep if flown_sep is not None else 0.9 * sep, run_up)
    return mission, request, check


def _limit(x: float) -> str:
    return "none" if x == _NONE else f"{x:g}"


def _describe(mission: Mission, req: PlanRequest, result: PlanResult) -> list[str]:
    c = result.closest
    if len(mission.vehicles) < 2:
        closest = "closest approach: none, a single vehicle"
    else:
        a, b = (mission.vehicles[k].id for k in c.pair)
        where = result.curves(req.t_f_s)[c.pair[0]].position(c.t_s)
        closest = (
            f"closest approach: {c.distance_m:.2f} m between vehicles {a} and {b} at t = "
            f"{c.t_s:.2f} s, near ({where[0]:.1f}, {where[1]:.1f}, {where[2]:.1f}) m ENU "
            f"(required {req.min_separation_m:g} m)"
        )
    lines = [
        f"optimiser: {'converged' if result.converged else 'did not converge'} after "
        f"{result.iterations} iterations ({result.message})",
        closest,
        f"at pace 1: peak speed {result.max_speed_m_s:.2f} m/s (limit "
        f"{_limit(req.max_speed_m_s)}), peak acceleration {result.max_accel_m_s2:.2f} m/s² "
        f"(limit {_limit(req.max_accel_m_s2)})",
    ]
    lines += [
        f"vehicle {v.id} at pace {pk.pace:g}: {describe(pk)}"
        for v, pk in zip(mission.vehicles, result.peaks, strict=True)
    ]
    return lines


def run(args: argparse.Namespace) -> int:
    spec_path: Path = args.spec
    try:
        data = spec_path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{spec_path}: cannot read planning spec: {exc.strerror}") from None
    mission, req, check = parse_spec(data, spec_path.name)
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError(f"--seed: must be a non-negative integer, got {args.seed}")
        req = replace(req, seed=args.seed)
    out: Path = args.out
    if out.exists() and not args.force:
        raise ConfigError(f"{out}: exists; pass --force to overwrite it")

    result = plan(req)
    report = _describe(mission, req, result)
    print("\n".join(report))
    if result.min_separation_m < req.min_separation_m:
        raise ConfigError(
            f"{spec_path.name}: plan violates the separation ({report[1]}); nothing written. "
            "Move start/end points apart, lengthen duration_s, or try another plan.seed"
        )
    if result.max_speed_m_s > req.max_speed_m_s * _SPEED_TOLERANCE:
        raise ConfigError(
            f"{spec_path.name}: plan exceeds plan.max_speed_m_s ({report[2]}); nothing written. "
            "Lengthen mission.duration_s or raise the limit"
        )
    excess = [
        f"{spec_path.name}: vehicle {v.id}: {what}; nothing written. Shorten the path or "
        "lengthen mission.duration_s"
        for v, pk in zip(mission.vehicles, result.peaks, strict=True)
        for what in exceeded(pk, mission.envelope, _SPEED_TOLERANCE)
    ]
    if excess:
        raise ConfigError("\n".join(excess))

    planned = replace(
        mission,
        vehicles=tuple(
            replace(v, control_points_enu_m=tuple((float(q[0]), float(q[1]), float(q[2]))
                                                  for q in pts))
            for v, pts in zip(mission.vehicles, result.control_points_enu_m, strict=True)
        ),
    )
    if len(mission.vehicles) > 1:  # the flight as the agents fly it (agent.core.flown)
        fl = flown(planned, check.run_up_accel_m_s2)
        cf = fl.closest()
        report.append(
            f"flown (run-up at {check.run_up_accel_m_s2:g} m/s², coordination, braking): "
            f"closest approach {cf.distance_m:.2f} m, {fl.where(cf)} "
            f"(required {check.min_separation_m:g} m)"
        )
        print(report[-1])
        if cf.distance_m < check.min_separation_m:
            raise ConfigError(
                f"{spec_path.name}: the flight violates plan.min_flown_separation_m "
                f"({report[-1]}); nothing written. Move the start points or the staging offsets "
                "apart"
            )
    header = "\n".join(
        [f"Generated by `cpf plan {spec_path.as_posix()}` with plan.seed = {req.seed}.", *report]
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(format_mission(planned, header=header), encoding="utf-8")
    os.replace(tmp, out)
    written = load_mission(out)
    print(f"wrote {out} (mission {written.name!r}, id {written.mission_id:016x})")
    return 0
