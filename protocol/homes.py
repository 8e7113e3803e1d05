"""The one home layout of cpf: where each vehicle of a mission stands before it takes off.

Rule: the home of vehicle i is on the ground under its staging point, the start of its
trajectory plus its initial offset, p_d,i(0) + offset_i (a Bezier starts at its first control
point), at the mission origin's altitude (flat ground). `cpf fleet --sim`, `cpf sim --mission`,
fleet files with `[sim] mission = ...`, `cpf fleet --print-homes` and the home check of
`cpf fleet --sitl` all take it from here, so every world agrees.

Why this rule and not a line: PX4 SITL's own multi-instance layouts fit no mission (SIH starts
every instance at the same PX4_HOME_LAT/LON/ALT, Gazebo Classic's sitl_multiple_run.sh spawns
instance N at y = 3N m), so a PX4 user sets each instance's home anyway (PX4_HOME_* per instance
for SIH, PX4_GZ_MODEL_POSE for gz, `-s model:1:x:y` for Gazebo Classic). Given that freedom, the
mission decides: under the staging point, take-off and staging are one vertical climb, there is
no lateral transit that could cross another vehicle's climb (the planner keeps the trajectory
starts apart by the mission's separation), and it is where a field crew puts each drone down.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from protocol.frames import Geodetic, enu_to_geodetic, geodetic_to_enu_m

if TYPE_CHECKING:
    from protocol.mission import Mission

HOME_TOLERANCE_M = 2.0  # how far (horizontally) a reported home may be from the layout's


def staging_enu_m(mission: Mission, vehicle_id: int) -> np.ndarray:
    """p_d,i(0) + initial offset of vehicle `vehicle_id`, mission ENU metres."""
    v = mission.vehicle(vehicle_id)
    return np.asarray(v.control_points_enu_m[0], float) + np.asarray(v.initial_offset_enu_m)


def home_enu_m(mission: Mission, vehicle_id: int) -> np.ndarray:
    """The home of vehicle `vehicle_id` in the mission frame: under its staging point, at up 0."""
    e, n, _ = staging_enu_m(mission, vehicle_id)
    return np.array([e, n, 0.0])


def home_of(mission: Mission, vehicle_id: int) -> Geodetic:
    """The geodetic home of vehicle `vehicle_id` (what PX4_HOME_LAT/LON/ALT should say)."""
    return enu_to_geodetic(home_enu_m(mission, vehicle_id), mission.origin)


def layout(mission: Mission) -> dict[int, Geodetic]:
    """Vehicle id → home, for every vehicle of `mission`."""
    return {vid: home_of(mission, vid) for vid in mission.ids}


def home_error_m(reported: Geodetic, expected: Geodetic) -> tuple[float, float]:
    """(horizontal, vertical) distance of `reported` from `expected`, metres."""
    e, n, u = geodetic_to_enu_m(reported, expected)
    return float(math.hypot(e, n)), float(u)


def format_home(home: Geodetic) -> str:
    """LAT,LON,ALT as `cpf sim` prints a home (7 decimals: about 1 cm)."""
    return f"{home.lat_deg:.7f},{home.lon_deg:.7f},{home.alt_m:.2f}"


def px4_env(home: Geodetic) -> str:
    """The environment that gives a PX4 SITL (SIH) instance this home."""
    return (
        f"PX4_HOME_LAT={home.lat_deg:.7f} PX4_HOME_LON={home.lon_deg:.7f} "
        f"PX4_HOME_ALT={home.alt_m:.2f}"
    )


HOME_MIN_SEPARATION_M = 3.0  # closer than this, two quadrotors on the ground would touch


def closest_homes(mission: Mission) -> tuple[int, int, float] | None:
    """(i, j, horizontal distance m) of the two closest homes; None for a single vehicle.
    Staging points stacked above each other give homes in the same place."""
    points = {vid: home_enu_m(mission, vid)[:2] for vid in mission.ids}
    best = None
    ids = list(points)
    for a, i in enumerate(ids):
        for j in ids[a + 1 :]:
            d = float(np.hypot(*(points[i] - points[j])))
            if best is None or d < best[2]:
                best = (i, j, d)
    return best


def homes_warning(mission: Mission) -> str | None:
    """A warning when two homes are closer than HOME_MIN_SEPARATION_M, else None."""
    closest = closest_homes(mission)
    if closest is None or closest[2] >= HOME_MIN_SEPARATION_M:
        return None
    i, j, d = closest
    return (
        f"homes: vehicles {i} and {j} would stand {d:.1f} m apart (their staging points are "
        f"above each other); move one with initial_offset_enu_m to at least "
        f"{HOME_MIN_SEPARATION_M:g} m"
    )
