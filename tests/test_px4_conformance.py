"""The bundled simulator flies each recorded PX4 SITL scenario as PX4 did.

PX4's figures are read at test time from ../shared/px4-reference (beside the repository, as
in CI); nothing here restates them. The pure Vehicle flies in simulation time (= PX4 time),
driven the way the reference was recorded (sim.conformance). Tolerances: sim.conformance_table.
"""

from __future__ import annotations

import pytest

from sim.conformance import BOOT, Reference
from sim.conformance_flights import fly_offboard_loss
from sim.conformance_table import default_reference, rows, table

SCENARIOS = sorted(BOOT)


@pytest.fixture(scope="module")
def ref() -> Reference:
    path = default_reference()
    if not (path / "summary.json").is_file():
        pytest.fail(f"PX4 reference recordings missing: expected {path}/summary.json "
                    "(shared/px4-reference must sit beside the repository clone)")  # fmt: skip
    return Reference(path)


@pytest.fixture(scope="module")
def flown(ref):
    """The rows of one scenario, flown once per module (the flights are deterministic, and
    the top-speed and climb tests read figures of scenarios the table already flew)."""
    cache: dict[str, list] = {}

    def rows_of(scenario: str) -> list:
        if scenario not in cache:
            cache[scenario] = rows(ref, only={scenario})
        return cache[scenario]

    return rows_of


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_scenario_matches_px4(flown, scenario):
    rs = flown(scenario)
    assert rs, f"no figures compared for {scenario}"
    bad = [r for r in rs if not r.ok and not r.known]
    assert not bad, "differs from PX4:\n" + table(bad)
    fixed = [r.figure for r in rs if r.ok and r.known]
    assert not fixed, f"now within tolerance, take them off sim.conformance_table.KNOWN: {fixed}"


def _row(rs, figure):
    return next(r for r in rs if r.figure == figure)


def test_commanded_12_m_s_north_reaches_px4s_top_speed(flown):
    r = _row(flown("velocity_horizontal"), "north_12 top speed (m/s)")
    assert abs(r.sim - r.px4) <= 0.05 * r.px4, (r.px4, r.sim)
    assert r.sim < 10.5  # not the 12 m/s MPC_XY_VEL_MAX allows: drag against 45° of tilt


def test_3_m_s_climb_reaches_px4s_climb_rate(flown):
    r = _row(flown("velocity_vertical"), "climb_3 speed (m/s)")
    assert abs(r.sim - r.px4) <= 0.05 * abs(r.px4), (r.px4, r.sim)


def test_offboard_loss_with_default_params_descends_lands_and_disarms(ref):
    s = fly_offboard_loss(ref)
    assert s["mode_entered"] == "POSCTL"
    assert s["descent_rate_mean_while_descending_m_s"] > 0.5
    assert s["t_land_detected_from_loss_s"] is not None
    assert s["loss_to_disarm_s"] is not None  # disarmed by itself


def test_missing_reference_is_one_clear_line(tmp_path, capsys):
    from sim.conformance_table import main

    assert main(["--reference", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("px4-conformance: PX4 reference not found") and "\n" not in err
