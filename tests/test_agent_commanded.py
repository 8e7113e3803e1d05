"""The agent's belief about its vehicle: commands sent and acknowledged, combined with telemetry
that may confirm them at any time but contradict them only once newer than the command."""

from __future__ import annotations

import math

import pytest

from agent.runtime.commanded import (
    FRESH_AFTER_S,
    CommandedState,
    TelemetryFlags,
    armed,
    on_ground,
    takeoff_done,
)

T_ARM = 100.0
LATE = FRESH_AFTER_S + 0.05  # a sample this long after a command is newer than it


def _armed_then(takeoff: bool = False) -> CommandedState:
    cmd = CommandedState().sent("arm", T_ARM).acked("arm", T_ARM + 0.01)
    if takeoff:
        cmd = cmd.sent("takeoff", T_ARM + 0.1).acked("takeoff", T_ARM + 0.2)
    return cmd


def test_never_armed_and_disarmed_is_on_the_ground():
    belief = armed(CommandedState(), TelemetryFlags(armed=False, armed_at_s=50.0))
    assert not belief.holds and "never armed" in belief.why


def test_arm_acked_is_armed_while_the_heartbeat_is_older_than_the_ack():
    # PX4's 1 Hz heartbeat: the last one before the ARM says disarmed.
    tel = TelemetryFlags(armed=False, armed_at_s=T_ARM - 0.5)
    assert armed(_armed_then(), tel).holds


def test_a_heartbeat_that_crossed_the_ack_does_not_contradict_it():
    tel = TelemetryFlags(armed=False, armed_at_s=T_ARM + 0.01 + FRESH_AFTER_S / 2)
    assert armed(_armed_then(), tel).holds


def test_an_arm_sent_but_never_acknowledged_counts_as_armed():
    cmd = CommandedState().sent("arm", T_ARM)  # the abort cancelled the wait for its ACK
    assert armed(cmd, TelemetryFlags(armed=False, armed_at_s=T_ARM - 0.2)).holds


def test_an_arm_the_autopilot_denied_is_not_armed():
    cmd = CommandedState().sent("arm", T_ARM).denied("arm")
    assert not armed(cmd, TelemetryFlags(armed=False, armed_at_s=T_ARM - 0.2)).holds
    # A denied takeoff leaves the arm that was acknowledged before it.
    cmd = _armed_then().sent("takeoff", T_ARM + 0.1).denied("takeoff")
    assert cmd.takeoff_sent_s is None and armed(cmd, TelemetryFlags()).holds


def test_a_fresh_disarmed_heartbeat_contradicts_an_arm():
    tel = TelemetryFlags(armed=False, armed_at_s=T_ARM + 0.01 + LATE)
    belief = armed(_armed_then(), tel)
    assert not belief.holds and "disarmed per a heartbeat" in belief.why


def test_takeoff_commanded_is_judged_against_the_takeoff_not_the_arm():
    # Newer than the ARM but not than the TAKEOFF: still flying.
    tel = TelemetryFlags(armed=False, armed_at_s=T_ARM + 0.15)
    assert armed(_armed_then(takeoff=True), tel).holds
    tel = TelemetryFlags(armed=False, armed_at_s=T_ARM + 0.2 + LATE)
    assert not armed(_armed_then(takeoff=True), tel).holds


def test_telemetry_armed_is_believed_without_any_command():
    # A vehicle armed by someone else (or before the agent started).
    assert armed(CommandedState(), TelemetryFlags(armed=True, armed_at_s=1.0)).holds


def _landing(t_land: float = 200.0) -> CommandedState:
    return _armed_then(takeoff=True).sent("land", t_land).acked("land", t_land + 0.02)


def test_on_ground_needs_a_land_command():
    tel = TelemetryFlags(armed=False, armed_at_s=999.0, landed="on_ground", landed_at_s=999.0)
    assert not on_ground(_armed_then(takeoff=True), tel).holds


def test_on_ground_is_not_believed_from_samples_older_than_the_land():
    # Disarmed and on the ground, but both samples predate the LAND (e.g. a stale flag).
    tel = TelemetryFlags(armed=False, armed_at_s=199.0, landed="on_ground", landed_at_s=199.5)
    belief = on_ground(_landing(), tel)
    assert not belief.holds and "no telemetry since the LAND" in belief.why
    # A fresh landed state alone is not enough either: the armed flag must be fresh too.
    tel = TelemetryFlags(armed=False, armed_at_s=199.0, landed="on_ground", landed_at_s=210.0)
    assert not on_ground(_landing(), tel).holds


@pytest.mark.parametrize(
    ("is_armed", "landed", "why"),
    [(True, "on_ground", "still armed"), (False, "landing", "landed state is landing")],
)
def test_on_ground_needs_landed_and_disarmed(is_armed, landed, why):
    tel = TelemetryFlags(armed=is_armed, armed_at_s=210.0, landed=landed, landed_at_s=210.0)
    belief = on_ground(_landing(), tel)
    assert not belief.holds and why in belief.why


def test_on_ground_from_fresh_landed_and_disarmed():
    tel = TelemetryFlags(armed=False, armed_at_s=210.0, landed="on_ground", landed_at_s=210.0)
    assert on_ground(_landing(), tel).holds


def _taking_off(**tel) -> tuple[CommandedState, TelemetryFlags]:
    cmd = _armed_then(takeoff=True)
    fields = dict(flight_mode="HOLD", mode_at_s=110.0, landed="in_air", landed_at_s=110.0,
                  climb_m_s=0.05)  # fmt: skip
    fields.update(tel)
    return cmd, TelemetryFlags(armed=True, armed_at_s=110.0, **fields)


def test_takeoff_done_within_the_height_band():
    cmd, tel = _taking_off(flight_mode="TAKEOFF", climb_m_s=1.0)
    assert takeoff_done(cmd, tel, height_m=4.1, altitude_m=5.0).holds
    assert not takeoff_done(cmd, tel, height_m=3.9, altitude_m=5.0).holds


def test_takeoff_done_when_the_autopilot_left_takeoff_in_the_air_and_stopped_climbing():
    # PX4's home moved up at arming: the height above home stays short of the band.
    cmd, tel = _taking_off()
    belief = takeoff_done(cmd, tel, height_m=3.3, altitude_m=5.0)
    assert belief.holds and "left TAKEOFF" in belief.why


@pytest.mark.parametrize(
    ("tel", "why"),
    [
        ({"flight_mode": "TAKEOFF"}, "mode TAKEOFF"),
        ({"landed": "on_ground"}, "landed state on_ground"),  # HOLD before the climb starts
        ({"climb_m_s": 0.9}, "climbing"),
        ({"climb_m_s": math.nan}, "climbing"),
        ({"mode_at_s": 100.25}, "no telemetry since the TAKEOFF"),  # the mode before it
        ({"landed_at_s": 100.0}, "no telemetry since the TAKEOFF"),
    ],
)
def test_takeoff_not_done(tel, why):
    cmd, flags = _taking_off(**tel)
    belief = takeoff_done(cmd, flags, height_m=1.0, altitude_m=5.0)
    assert not belief.holds and why in belief.why


def test_unknown_command_is_a_programming_error():
    with pytest.raises(ValueError, match="unknown command"):
        CommandedState().sent("fly", 0.0)
