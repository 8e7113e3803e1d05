"""The agent's one safety monitor: pure checks of a snapshot against the safety limits.

Before arming, `preflight` refuses a plan that leaves the limits (`preflight.plan_refusal`).
In flight, `check(snapshot, limits, latched)` returns the first reason the nominal flight
must end now, in this order, or None:

1. a stop request (SIGINT/SIGTERM: kind shutdown), an operator ABORT (operator);
2. the watchdog fired: the control loop stalled and the vehicle was held (stall);
3. the vehicle link: no position sample for `link_loss_timeout_s` (link), judged only once a
   first sample arrived;
4. the geofence: the measured position more than `geofence_radius_m` from the mission origin
   horizontally (safety);
5. min altitude, with ONE latch rule (safety): the limit applies once the vehicle has been at
   or above `min_altitude_m` above home (the takeoff climb passes it; below it, before, is
   the takeoff itself), and always while COORDINATING and ARRIVED (the staging point is above
   it, checked before arming, so the latch is set by then; if not, the limit holds anyway).
   It does not apply while landing (the descent goes below it on purpose);
6. the path-following error e_PF above `max_e_pf_m`, while coordinating (safety).

The latch is state the caller keeps: `check` returns it updated. No clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agent.core.records import direct_init
from agent.runtime.preflight import plan_refusal, planned_points
from protocol.errors import CpfError
from protocol.lifecycle import AbortKind, Phase


class Abort(CpfError):
    """Ends the nominal flight, for a reason of `kind` (`protocol.lifecycle.AbortKind`)."""

    def __init__(self, kind: AbortKind | str, why: str, **details: float) -> None:
        super().__init__(why)
        self.kind = AbortKind(kind)
        self.why = why
        self.details = details


class Limits(Protocol):
    """The limits the monitor reads (`agent.runtime.config.SafetyLimits` has them)."""

    @property
    def geofence_radius_m(self) -> float: ...
    @property
    def min_altitude_m(self) -> float: ...
    @property
    def max_e_pf_m(self) -> float: ...
    @property
    def link_loss_timeout_s(self) -> float: ...


# The abort request of an ABORT the operator sent (`agent.runtime.intake`); one a vehicle sent
# ("ABORT from vehicle 3": its fault policy, abort_all) is judged a FLEET abort.
OPERATOR_ABORT = "ABORT from operator"

# Phases in which min altitude applies whatever the latch says, and in which it never does.
ALTITUDE_ALWAYS = frozenset({Phase.COORDINATING, Phase.ARRIVED})
ALTITUDE_NEVER = frozenset({Phase.LAND, Phase.ABORT, Phase.DONE})


@direct_init  # made every tick: agent.core.records
@dataclass(frozen=True)
class Snapshot:
    """What the monitor judges, read once per tick."""

    phase: Phase
    stop_request: str | None = None  # the signal's name
    abort_request: str | None = None  # OPERATOR_ABORT, "ABORT from vehicle 3"
    stalled_s: float | None = None  # the watchdog fired after this long
    telemetry_age_s: float | None = None  # None: the link is not judged (no sample yet)
    pos_enu_m: np.ndarray | None = None  # the measured position, mission ENU
    height_m: float = -math.inf  # above home
    e_pf_m: float | None = None  # while coordinating


def check_requests(snap: Snapshot) -> Abort | None:
    if snap.stop_request is not None:
        return Abort(AbortKind.SHUTDOWN, f"{snap.stop_request} received")
    if snap.abort_request is not None:  # the operator's, or a vehicle's fault policy's
        kind = AbortKind.OPERATOR if snap.abort_request == OPERATOR_ABORT else AbortKind.FLEET
        return Abort(kind, snap.abort_request)
    if snap.stalled_s is not None:
        return Abort(
            AbortKind.STALL,
            f"control loop stalled for {snap.stalled_s:.2f} s; vehicle held",
            stalled_s=snap.stalled_s,
        )
    return None


def check_link(age_s: float | None, limits: Limits) -> Abort | None:
    if age_s is not None and age_s > limits.link_loss_timeout_s:
        return Abort(
            AbortKind.LINK, f"vehicle link lost: no telemetry for {age_s:.2f} s", silent_s=age_s
        )
    return None


def check_geofence(pos_enu_m: np.ndarray, limits: Limits) -> Abort | None:
    radius = math.hypot(pos_enu_m[0], pos_enu_m[1])  # (np.hypot of two scalars: 3 µs a tick)
    if radius > limits.geofence_radius_m:
        return Abort(
            AbortKind.SAFETY,
            f"{radius:.0f} m from the mission origin, outside the "
            f"geofence_radius_m = {limits.geofence_radius_m:g}",
        )
    return None


def check_altitude(
    phase: Phase, height_m: float, limits: Limits, latched: bool
) -> tuple[Abort | None, bool]:
    """(the abort or None, the latch after this sample): see rule 5 of the module."""
    latched = latched or height_m >= limits.min_altitude_m
    applies = phase not in ALTITUDE_NEVER and (latched or phase in ALTITUDE_ALWAYS)
    if applies and height_m < limits.min_altitude_m:
        why = f"{height_m:.1f} m above home, below min_altitude_m = {limits.min_altitude_m:g}"
        return Abort(AbortKind.SAFETY, why), latched
    return None, latched


def check_e_pf(e_pf_m: float | None, limits: Limits) -> Abort | None:
    if e_pf_m is not None and e_pf_m > limits.max_e_pf_m:
        return Abort(
            AbortKind.SAFETY,
            f"path-following error {e_pf_m:.1f} m exceeds max_e_pf_m = {limits.max_e_pf_m:g}",
            e_pf_m=e_pf_m,
        )
    return None


def check(snap: Snapshot, limits: Limits, latched: bool) -> tuple[Abort | None, bool]:
    """The first reason to abort now (module docstring, in order) and the updated latch."""
    abort = check_requests(snap) or check_link(snap.telemetry_age_s, limits)
    if abort is not None:
        return abort, latched
    if snap.pos_enu_m is not None:
        abort = check_geofence(snap.pos_enu_m, limits)
        if abort is not None:
            return abort, latched
        abort, latched = check_altitude(snap.phase, snap.height_m, limits, latched)
        if abort is not None:
            return abort, latched
    return check_e_pf(snap.e_pf_m, limits), latched


def preflight(
    mission, vehicle_id: int, trajectory, run_up_start_enu_m, home_enu_m, limits
) -> Abort | None:
    """Refuse to arm a plan that leaves the geofence or goes below min altitude."""
    flown = planned_points(mission, vehicle_id, trajectory)
    why = plan_refusal(flown, run_up_start_enu_m, home_enu_m, limits)
    return None if why is None else Abort(AbortKind.PREFLIGHT, why)
