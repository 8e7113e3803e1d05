"""3-vectors as tuples of plain floats: the per-tick arithmetic of one vehicle.

For one vehicle a numpy operation on a (3,) array costs about a microsecond of overhead, far
more than its three multiplications; the per-tick path (`coordination.coordinator_step`,
`bezier.Bezier.at`) therefore computes on tuples, and builds arrays only where its results
leave it. The vectorised fleet (`agent.core.fleetcore`) runs the same law on arrays and is
held to the per-vehicle form to 1e-12.

Public API: Vec3, xyz(v) (from a (3,) array or any 3 numbers), add, sub, scaled, dot, norm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from protocol.frames import xyz

__all__ = ["Vec3", "add", "dot", "norm", "scaled", "sub", "xyz"]

Vec3 = tuple[float, float, float]


def add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scaled(a: Vec3, k: float) -> Vec3:
    return (a[0] * k, a[1] * k, a[2] * k)


def dot(a: Sequence[float], b: Sequence[float]) -> float:
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def norm(a: Sequence[float]) -> float:
    return math.sqrt(dot(a, a))
