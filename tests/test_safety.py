"""The safety monitor: each limit, the order of checks, and the one min-altitude latch."""

from __future__ import annotations

import numpy as np
import pytest

from agent.runtime.config import SafetyLimits
from agent.runtime.safety import Abort, Snapshot, check, check_altitude, preflight
from protocol.lifecycle import AbortKind, Phase

LIMITS = SafetyLimits(geofence_radius_m=100.0, min_altitude_m=2.0, max_e_pf_m=5.0,
                      link_loss_timeout_s=1.5)  # fmt: skip
HERE = np.array([10.0, 10.0, 20.0])


def judge(latched: bool = True, **fields) -> tuple[Abort | None, bool]:
    base = dict(phase=Phase.STAGING, telemetry_age_s=0.02, pos_enu_m=HERE, height_m=20.0)
    return check(Snapshot(**{**base, **fields}), LIMITS, latched)


def test_nothing_wrong_is_no_abort():
    assert judge() == (None, True)


@pytest.mark.parametrize(
    ("fields", "kind", "needle"),
    [
        ({"stop_request": "SIGTERM"}, AbortKind.SHUTDOWN, "SIGTERM received"),
        ({"abort_request": "ABORT from operator"}, AbortKind.OPERATOR, "ABORT from operator"),
        ({"abort_request": "ABORT from vehicle 2"}, AbortKind.FLEET, "ABORT from vehicle 2"),
        ({"stalled_s": 1.3}, AbortKind.STALL, "stalled for 1.30 s"),
        ({"telemetry_age_s": 1.6}, AbortKind.LINK, "no telemetry for 1.60 s"),
        ({"pos_enu_m": np.array([80.0, 61.0, 20.0])}, AbortKind.SAFETY, "geofence_radius_m = 100"),
        ({"height_m": 1.9}, AbortKind.SAFETY, "1.9 m above home, below min_altitude_m = 2"),
        ({"phase": Phase.COORDINATING, "e_pf_m": 5.2}, AbortKind.SAFETY, "max_e_pf_m = 5"),
    ],
)
def test_each_limit_aborts_with_its_kind_and_a_line_saying_why(fields, kind, needle):
    abort, _ = judge(**fields)
    assert abort is not None and abort.kind is kind and needle in abort.why


def test_limits_are_not_crossed_at_their_values():
    assert judge(telemetry_age_s=1.5, e_pf_m=5.0, height_m=2.0,
                 pos_enu_m=np.array([60.0, 80.0, 2.0]))[0] is None  # fmt: skip


def test_requests_come_first_then_the_link_then_the_position():
    abort, _ = judge(stop_request="SIGINT", abort_request="ABORT from vehicle 2",
                     telemetry_age_s=9.0)  # fmt: skip
    assert abort is not None and abort.kind is AbortKind.SHUTDOWN
    abort, _ = judge(telemetry_age_s=9.0, height_m=0.0)
    assert abort is not None and abort.kind is AbortKind.LINK and abort.details["silent_s"] == 9.0


def test_no_link_or_position_judged_when_not_given():
    assert judge(telemetry_age_s=None, pos_enu_m=None, height_m=-5.0) == (None, True)


def test_min_altitude_latches_once_the_climb_passed_it():
    # Below the limit on the way up: the takeoff itself, not an abort, and no latch.
    assert check_altitude(Phase.STAGING, 1.0, LIMITS, False) == (None, False)
    abort, latched = check_altitude(Phase.STAGING, 2.5, LIMITS, False)
    assert abort is None and latched
    abort, latched = check_altitude(Phase.READY, 1.5, LIMITS, latched)
    assert abort is not None and abort.kind is AbortKind.SAFETY and latched


@pytest.mark.parametrize("phase", [Phase.COORDINATING, Phase.ARRIVED])
def test_min_altitude_applies_while_coordinating_even_unlatched(phase):
    abort, _ = check_altitude(phase, 1.5, LIMITS, False)
    assert abort is not None and "below min_altitude_m" in abort.why


def test_min_altitude_never_applies_while_landing():
    assert check_altitude(Phase.LAND, 0.2, LIMITS, True) == (None, True)


def test_the_latch_is_kept_by_the_caller_through_check():
    _, latched = judge(latched=False, height_m=3.0)
    assert latched
    abort, _ = judge(latched=latched, height_m=1.0)
    assert abort is not None and abort.kind is AbortKind.SAFETY


class _Vehicle:
    initial_offset_enu_m = (0.0, 0.0, 0.0)


class _Mission:
    duration_s = 10.0
    rate_hz = 10.0

    def vehicle(self, _vid):
        return _Vehicle()


class _Line:
    """A straight path from (0, 0, 10) to (`reach_m`, 0, 10) over 10 s."""

    def __init__(self, reach_m: float, up_m: float = 10.0) -> None:
        self.reach_m, self.up_m = reach_m, up_m

    def position(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack([self.reach_m * t / 10.0, 0 * t, self.up_m + 0 * t], axis=-1)


def test_preflight_refuses_a_plan_outside_the_geofence_and_below_min_altitude():
    home = np.zeros(3)
    start = np.array([0.0, 0.0, 10.0])
    assert preflight(_Mission(), 1, _Line(50.0), start, home, LIMITS) is None
    far = preflight(_Mission(), 1, _Line(150.0), start, home, LIMITS)
    assert far is not None and far.kind is AbortKind.PREFLIGHT and "geofence" in far.why
    low = preflight(_Mission(), 1, _Line(50.0, up_m=1.0), start, home, LIMITS)
    assert low is not None and "min_altitude_m" in low.why
