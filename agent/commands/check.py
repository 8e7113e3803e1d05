"""`cpf check MISSION`: validate a mission and print what its graph and gains imply.

Prints the Laplacian spectrum (L = Δ − A, A_ij = 1 for edge [i, j] = i receives from j), the
slowest disagreement rate (smallest nonzero Re λ), the spectrum of Q L Qᵀ, whether the digraph
is strongly connected, the spanning-tree roots, and warnings about the gains:
  - a·λ vs b²/4: the pair (γ, γ̇) of disagreement mode λ has characteristic polynomial
    s² + b s + a λ; if b² < 4 a Re λ the mode is under-damped and coordination oscillates;
  - Remark 2 of the paper: the convergence rate grows with a/b, so a tiny a/b is slow;
  - the proof asks b > a·n/b (i.e. b² > a n) for its bound; warn when that fails;
  - η should exceed v_max − v_min of the desired speeds (the proof's condition), else ᾱ can
    saturate the pace;
  - trigger: periodic is the continuous-communication baseline; h ≥ 0.2 s is coarse.
Exit 0 when the mission loads (warnings included), 2 on a bad file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agent.core import graph
from agent.core.coordination import vehicle_trajectory
from protocol.homes import closest_homes, homes_warning
from protocol.mission import Mission, load_mission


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


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")


def run(args: argparse.Namespace) -> int:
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
    print(f"desired speeds: {v_min:.2f} .. {v_max:.2f} m/s; eta = {mission.gains.eta:g}")
    if t.kind == "event":
        print(f"trigger: event, h(t) = {t.c1:g} + {t.c2:g}·exp(−{t.c3:g}·t) s")
    else:
        print(f"trigger: periodic at {mission.rate_hz:g} Hz")
    if (closest := closest_homes(mission)) is not None:
        print(f"homes: under each staging point, closest vehicles {closest[0]} and {closest[1]} "
              f"{closest[2]:.1f} m apart (PX4_HOME_* per vehicle: cpf fleet MISSION --print-homes)")
    warns = warnings_for(mission)
    for w in warns:
        print(f"warning: {w}")
    if not warns:
        print("no warnings")
    return 0
