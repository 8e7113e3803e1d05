"""`cpf check MISSION`: validate a mission and print what its graph and gains imply.

Prints the Laplacian spectrum (L = Δ − A, A_ij = 1 for edge [i, j] = i receives from j), the
slowest disagreement rate (smallest nonzero Re λ), the spectrum of Q L Qᵀ, whether the digraph
is strongly connected, the spanning-tree roots, the fault policy (`[faults]`: and which single
vehicle's loss would leave no spanning tree), and warnings about the gains:
  - a·λ vs b²/4: the pair (γ, γ̇) of disagreement mode λ has characteristic polynomial
    s² + b s + a λ; if b² < 4 a Re λ the mode is under-damped and coordination oscillates;
  - Remark 2 of the paper: the convergence rate grows with a/b, so a tiny a/b is slow;
  - the proof asks b > a·n/b (i.e. b² > a n) for its bound; warn when that fails;
  - η should exceed v_max − v_min of the desired speeds (the proof's condition), else ᾱ can
    saturate the pace;
  - trigger: periodic is the continuous-communication baseline; h ≥ 0.2 s is coarse.
Then what the plan asks of the airframe: each vehicle's peak horizontal, climb and descent speed
and horizontal/vertical acceleration at the schedule's highest pace (agent.core.envelope), and
the closest approach of the planned curves and of the whole flight as the agents fly it
(agent.core.flown: hover, run-up before t = 0, coordinated flight, braking after arrival).
Exit 0 when the mission loads (warnings included); 2 on a bad file, on a plan that exceeds the
mission's [envelope] (one line per figure naming the file, vehicle, figure and limit), or on a
flown closest approach below --min-separation-m.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agent.core import graph
from agent.core.coordination import vehicle_trajectory
from agent.core.envelope import describe, exceeded, plan_peaks
from agent.core.flown import flown
from agent.core.pace import PaceSchedule
from agent.core.planner import min_pairwise_distance
from agent.runtime.policy import describe as describe_policy
from protocol.errors import ConfigError
from protocol.homes import closest_homes, homes_warning
from protocol.mission import Mission, load_mission

RUN_UP_ACCEL_M_S2 = 3.0  # the agent's default run_up_accel_m_s2


def _fmt(z: complex) -> str:
    return f"{z.real:.4g}" if abs(z.imag) < 1e-9 else f"{z.real:.4g}{z.imag:+.4g}j"


def speed_range_m_s(mission: Mission, samples: int = 400) -> tuple[float, float]:
    t = np.linspace(0.0, mission.duration_s, samples)
    speeds = [
        np.linalg.norm(vehicle_trajectory(mission, i).velocity(t), axis=1) for i in mission.ids
    ]
    s = np.concatenate(speeds)
    return float(s.min()), float(s.max())


def warnings_for(mission: Mission) -> list[str]:
    n, g = len(mission.vehicles), mission.gains
    out = []
    lam = graph.spectrum(graph.laplacian(n, mission.edges))
    nonzero = [z for z in lam if abs(z) > 1e-9]
    for z in nonzero:
        if g.b**2 < 4 * g.a * z.real:
            out.append(
                f"gains: b² = {g.b**2:.3g} < 4·a·Re λ = {4 * g.a * z.real:.3g} for λ = {_fmt(z)}: "
                "that disagreement mode is under-damped (oscillating coordination); raise b or "
                "lower a"
            )
            break
    if any(abs(z.imag) > 1e-9 for z in nonzero):
        out.append("graph: complex Laplacian eigenvalues: disagreement decays with oscillation")
    if g.b**2 <= g.a * n:
        out.append(
            f"gains: b² = {g.b**2:.3g} ≤ a·n = {g.a * n:.3g}: the paper's stability bound "
            "(b − a n / b > 0) does not hold; convergence is not guaranteed by the theorem"
        )
    if g.a / g.b < 0.05:
        out.append(f"gains: a/b = {g.a / g.b:.3g} is small: coordination will be slow (Remark 2)")
    v_min, v_max = speed_range_m_s(mission)
    if g.eta <= v_max - v_min:
        out.append(
            f"gains: eta = {g.eta:.3g} ≤ v_max − v_min = {v_max - v_min:.3g} m/s of the desired "
            "speeds: the theorem asks for a larger eta"
        )
    if (home := homes_warning(mission)) is not None:
        out.append(home)
    if mission.trigger.kind == "event" and mission.trigger.c1 + mission.trigger.c2 >= 0.2:
        out.append(
            f"trigger: h up to {mission.trigger.c1 + mission.trigger.c2:.3g} s is coarse: "
            "coordination error will be at least of that order"
        )
    return out


def faults_report(mission: Mission) -> str:
    """The fault policy (`[faults]`) in words, and which single vehicle's loss alone would
    leave no directed spanning tree (the run-time test of `agent.runtime.policy`)."""
    f = mission.faults
    line = (f"faults: on_vehicle_lost = {f.on_vehicle_lost}, fallback = {f.fallback}, "
            f"silent_after_s = {f.silent_after_s:g}, bus_lost_s = {f.bus_lost_s:g}: "
            f"{describe_policy(f)}")  # fmt: skip
    if f.on_vehicle_lost == "continue" and len(mission.ids) > 1:
        ids, edges = mission.ids, mission.edges
        cut = [v for v in ids if not graph.remaining_has_spanning_tree(ids, edges, [v])]
        line += (f"\nfaults: losing any one of vehicles {cut} leaves no directed spanning tree "
                 f"({f.fallback})" if cut else "\nfaults: the fleet can coordinate on without any "
                 "one vehicle")  # fmt: skip
    return line


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")
    parser.add_argument(
        "--run-up-accel-m-s2",
        type=float,
        default=RUN_UP_ACCEL_M_S2,
        help="the agents' run_up_accel_m_s2 (default %(default)s; 0 = start from the hover)",
    )
    parser.add_argument(
        "--min-separation-m",
        type=float,
        help="exit 2 when the flown closest approach (run-up and braking included) is below",
    )


def envelope_report(mission: Mission, source: str) -> tuple[list[str], list[str]]:
    """(lines to print, problem lines) of every vehicle's peaks against the envelope."""
    pace = PaceSchedule.from_spec(mission.pace)
    env = mission.envelope
    lines = [
        f"envelope: horizontal {env.max_speed_h_m_s:g} m/s, climb {env.max_speed_up_m_s:g} m/s, "
        f"descent {env.max_speed_down_m_s:g} m/s, acceleration {env.max_accel_h_m_s2:g} m/s² "
        f"horizontal / {env.max_accel_v_m_s2:g} m/s² vertical"
    ]
    problems = []
    for i in mission.ids:
        pk = plan_peaks(vehicle_trajectory(mission, i), pace)
        bad = exceeded(pk, env)
        lines.append(
            f"vehicle {i} at pace {pk.pace:g}: {describe(pk)}{'  EXCEEDS' if bad else ''}"
        )
        problems += [f"{source}: vehicle {i}: {what}" for what in bad]
    return lines, problems


def separation_report(
    mission: Mission, run_up_accel_m_s2: float
) -> tuple[list[str], float, str]:
    """(lines to print, flown closest approach in metres, where and when it is)."""
    t = np.linspace(0.0, mission.duration_s, 4001)
    curves = [vehicle_trajectory(mission, i) for i in mission.ids]
    if len(curves) < 2:
        return ["closest approach: none, a single vehicle"], float("inf"), ""
    c = min_pairwise_distance(curves, t)
    a, b = (mission.ids[k] for k in c.pair)
    fl = flown(mission, run_up_accel_m_s2)
    cf = fl.closest()
    lines = [
        f"closest approach of the planned p_d on [0, t_f]: {c.distance_m:.2f} m, vehicles {a} "
        f"and {b} at t = {c.t_s:.2f} s",
        f"closest approach flown (run-up at {run_up_accel_m_s2:g} m/s², coordination, braking): "
        f"{cf.distance_m:.2f} m, {fl.where(cf)}",
    ]
    for what, lo, hi in fl.windows():
        cw = fl.closest(lo, hi)
        lines.append(f"  {what}: {cw.distance_m:.2f} m, {fl.where(cw)}")
    return lines, cf.distance_m, fl.where(cf)


def run(args: argparse.Namespace) -> int:
    accel, limit = args.run_up_accel_m_s2, args.min_separation_m
    if not (np.isfinite(accel) and 0.0 <= accel <= 10.0):
        raise ConfigError(f"--run-up-accel-m-s2: must be within [0, 10] m/s², got {accel!r}")
    if limit is not None and not (np.isfinite(limit) and limit > 0):
        raise ConfigError(f"--min-separation-m: must be a positive number of metres, got {limit!r}")
    mission = load_mission(args.mission)
    n = len(mission.vehicles)
    lap = graph.laplacian(n, mission.edges)
    lam = graph.spectrum(lap)
    red = graph.spectrum(graph.reduced_laplacian(lap)) if n > 1 else np.zeros(0)
    roots = graph.spanning_tree_roots(n, mission.edges)
    v_min, v_max = speed_range_m_s(mission)
    t = mission.trigger
    print(f"mission {mission.name!r} (id {mission.mission_id:#018x}): {n} vehicles, "
          f"t_f = {mission.duration_s:g} s, {mission.rate_hz:g} Hz")
    print(f"edges (i receives from j): {[list(e) for e in mission.edges]}")
    print(f"Laplacian spectrum: {', '.join(_fmt(z) for z in lam)}")
    print(f"spectrum of Q L Qᵀ: {', '.join(_fmt(z) for z in red)}")
    print(f"slowest disagreement rate: {graph.disagreement_rate(n, mission.edges):.4g} 1/s "
          f"(times a/b = {mission.gains.a / mission.gains.b:.3g}: "
          f"{graph.disagreement_rate(n, mission.edges) * mission.gains.a / mission.gains.b:.3g}"
          " 1/s)")
    print(f"strongly connected: {'yes' if graph.strongly_connected(n, mission.edges) else 'no'}; "
          f"spanning-tree roots: {roots}")
    print(f"desired speeds at pace 1: {v_min:.2f} .. {v_max:.2f} m/s; eta = {mission.gains.eta:g}")
    if t.kind == "event":
        print(f"trigger: event, h(t) = {t.c1:g} + {t.c2:g}·exp(−{t.c3:g}·t) s")
    else:
        print(f"trigger: periodic at {mission.rate_hz:g} Hz")
    if (homes := closest_homes(mission)) is not None:
        print(f"homes: under each staging point, closest vehicles {homes[0]} and {homes[1]} "
              f"{homes[2]:.1f} m apart (PX4_HOME_* per vehicle: cpf fleet MISSION --print-homes)")
    warns = warnings_for(mission)
    for w in warns:
        print(f"warning: {w}")
    if not warns:
        print("no warnings")
    print(faults_report(mission))
    source = args.mission.name
    env_lines, problems = envelope_report(mission, source)
    print("\n".join(env_lines))
    sep_lines, closest, where = separation_report(mission, accel)
    print("\n".join(sep_lines))
    if limit is not None and closest < limit:
        problems.append(
            f"{source}: flown closest approach {closest:.2f} m is below --min-separation-m "
            f"{limit:g}: {where}"
        )
    if problems:
        raise ConfigError("\n".join(problems))
    return 0
