"""N-vehicle missions for scale tests: parallel straight paths and an in-degree-2 digraph.

`parallel_mission(base, n)` keeps the base mission's timing, gains, trigger, pace and envelope
(and its control rate unless `rate_hz` is given) and gives it n vehicles flying parallel
straight lines north (degree-3 Beziers, uniform speed, `spacing_m` apart east, so no two come
closer than the spacing), seeded along-track initial offsets within ±`max_offset_m` (the
mid-mission disturbance the law must absorb), and one of two digraphs, each with in-degree 2
whatever n (so the same messages per vehicle), every vehicle the root of a spanning tree:

- `"shift"` (the default): counting vehicles from 0, k receives from 2k and 2k + 1 (mod n;
  a de Bruijn-like digraph: every vehicle is within about log2 n hops of every other; the two
  vehicles whose list holds themselves receive from one other);
- `"ring"`: i receives from i − 1 and from i + 2 around the ring (a directed cycle through
  every vehicle). Its consensus slows as n grows, and with it the arrival spread: flown by
  `cpf simulate` at 20 Hz (seed 0) the ring's spread is 0.046 s at 20 vehicles, 0.086 s at 40
  and 0.111 s at 50, against the shift digraph's 0.015, 0.016 and 0.022 s; the messages sent
  are the same (2.7-2.8 % of periodic).

Public API:
    parallel_mission(base, n, *, spacing_m=10.0, length_m=90.0, max_offset_m=6.0, seed=0,
                     rate_hz=None, topology="shift") -> Mission
    TOPOLOGIES: the topology names
"""

from __future__ import annotations

import dataclasses

import numpy as np

from protocol.mission import Mission, VehicleSpec

# Whom vehicle k (counted from 0) receives from, given n (itself, if listed, is left out).
TOPOLOGIES = {
    "shift": lambda k, n: ((2 * k) % n, (2 * k + 1) % n),
    "ring": lambda k, n: ((k - 1) % n, (k + 2) % n),
}


def parallel_mission(
    base: Mission,
    n: int,
    *,
    spacing_m: float = 10.0,
    length_m: float = 90.0,
    max_offset_m: float = 6.0,
    seed: int = 0,
    rate_hz: float | None = None,
    topology: str = "shift",
) -> Mission:
    if n < 1:
        raise ValueError("a mission needs at least one vehicle")
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology {topology!r}: give one of {', '.join(TOPOLOGIES)}")
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-max_offset_m, max_offset_m, n)
    vehicles = []
    for k in range(n):
        east = (k - (n - 1) / 2) * spacing_m
        pts = tuple((east, length_m * s / 3, 25.0) for s in range(4))
        vehicles.append(VehicleSpec(k + 1, pts, (0.0, float(round(offsets[k], 2)), 0.0)))
    edges = {(k + 1, j + 1) for k in range(n) for j in TOPOLOGIES[topology](k, n) if j != k}
    return dataclasses.replace(
        base,
        name=f"parallel-{n}",
        vehicles=tuple(vehicles),
        edges=tuple(sorted(edges)),
        rate_hz=base.rate_hz if rate_hz is None else float(rate_hz),
    )
