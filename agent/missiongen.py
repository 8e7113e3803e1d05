"""N-vehicle missions for scale tests: parallel straight paths and a ring digraph.

`parallel_mission(base, n)` keeps the base mission's timing, gains, trigger, pace and envelope
(and its control rate unless `rate_hz` is given) and gives it n vehicles flying parallel
straight lines north (degree-3 Beziers, uniform speed, `spacing_m` apart east, so no two come
closer than the spacing), seeded along-track initial offsets within ±`max_offset_m` (the
mid-mission disturbance the law must absorb), and the digraph "i receives from i − 1 and from
i + 2" around the ring (a directed cycle through every vehicle, so every vehicle is the root of
a spanning tree; in-degree 2 whatever n).

Public API:
    parallel_mission(base, n, *, spacing_m=10.0, length_m=90.0, max_offset_m=6.0, seed=0,
                     rate_hz=None) -> Mission
"""

from __future__ import annotations

import dataclasses

import numpy as np

from protocol.mission import Mission, VehicleSpec


def parallel_mission(
    base: Mission,
    n: int,
    *,
    spacing_m: float = 10.0,
    length_m: float = 90.0,
    max_offset_m: float = 6.0,
    seed: int = 0,
    rate_hz: float | None = None,
) -> Mission:
    if n < 1:
        raise ValueError("a mission needs at least one vehicle")
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-max_offset_m, max_offset_m, n)
    vehicles = []
    for k in range(n):
        east = (k - (n - 1) / 2) * spacing_m
        pts = tuple((east, length_m * s / 3, 25.0) for s in range(4))
        vehicles.append(VehicleSpec(k + 1, pts, (0.0, float(round(offsets[k], 2)), 0.0)))
    edges: set[tuple[int, int]] = set()
    for i in range(1, n + 1):
        for step in (-1, 2):
            j = (i - 1 + step) % n + 1
            if j != i:
                edges.add((i, j))
    return dataclasses.replace(
        base,
        name=f"parallel-{n}",
        vehicles=tuple(vehicles),
        edges=tuple(sorted(edges)),
        rate_hz=base.rate_hz if rate_hz is None else float(rate_hz),
    )
