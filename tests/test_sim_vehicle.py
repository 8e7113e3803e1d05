"""PX4-like modes, arming and failsafes of one vehicle, driven in simulation time only."""

from __future__ import annotations

import math

import pytest

from sim.model import Setpoint
from sim.vehicle import (
    LANDED_ON_GROUND,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    Mode,
    Vehicle,
)

DT = 1.0 / 250.0


class Clock:
    def __init__(self, v: Vehicle) -> None:
        self.v, self.t = v, 0.0

    def run(self, seconds: float, setpoint: Setpoint | None = None, sp_rate_hz: float = 20.0):
        next_sp = self.t
        for _ in range(int(round(seconds / DT))):
            if setpoint is not None and self.t >= next_sp:
                self.v.offboard_setpoint(self.t, setpoint)
                next_sp += 1.0 / sp_rate_hz
            self.v.tick(self.t, DT)
            self.t += DT


def flying(alt: float = 3.0) -> tuple[Vehicle, Clock]:
    v = Vehicle()
    c = Clock(v)
    v.set_param("MIS_TAKEOFF_ALT", alt)
    assert v.arm(c.t) == MAV_RESULT_ACCEPTED
    assert v.takeoff(c.t) == MAV_RESULT_ACCEPTED
    c.run(6.0 + 2.0 * alt)  # PX4: ~3.3 s of ramp, then at most ~1 m/s
    return v, c


def test_px4_custom_mode_encoding():
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.HOLD.custom_mode == (4 << 16) | (3 << 24)
    assert Mode.TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    assert Mode.from_main_sub(4, 6) is Mode.LAND and Mode.from_main_sub(3, 0) is Mode.POSCTL


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds():
    v, c = flying(4.0)
    assert v.mode is Mode.HOLD
    assert v.state.pos_ned_m[2] == pytest.approx(-4.0, abs=0.15)
    assert any("Takeoff" in s.text for s in v.status)


def test_offboard_needs_a_setpoint_younger_than_com_of_loss_t():
    v, c = flying()
    assert v.request_mode(Mode.OFFBOARD, c.t) == MAV_RESULT_TEMPORARILY_REJECTED  # none yet
    c.run(1.0, Setpoint(pos_ned_m=(2.0, 0.0, -3.0)))
    assert v.request_mode(Mode.OFFBOARD, c.t) == MAV_RESULT_ACCEPTED
    v.request_mode(Mode.HOLD, c.t)
    c.run(1.1)  # the newest setpoint is now older than COM_OF_LOSS_T = 1 s
    assert v.request_mode(Mode.OFFBOARD, c.t) == MAV_RESULT_TEMPORARILY_REJECTED
    assert v.status[-1].text == "Switching to Offboard is currently not available"


def test_offboard_needs_a_fresh_setpoint_and_one_is_enough():
    """The reference's case (a): one set_position_ned, then offboard.start() at once."""
    v, c = flying()
    assert v.request_mode(Mode.OFFBOARD, c.t) == MAV_RESULT_TEMPORARILY_REJECTED
    assert v.status[-1].text == "Switching to Offboard is currently not available"
    v.offboard_setpoint(c.t, Setpoint(pos_ned_m=(2.0, 0.0, -3.0)))  # MAVSDK: one, then start
    assert v.request_mode(Mode.OFFBOARD, c.t) == MAV_RESULT_ACCEPTED
    assert v.mode is Mode.OFFBOARD


@pytest.mark.parametrize(
    ("rate_hz", "seconds", "accepted"),
    # the reference's case (c): raw setpoints at 1 Hz, the switch 0.1 s after the last one
    [(1.0, 2.1, True), (3.5, 1.2, True), (20.0, 0.05, True)],
)
def test_offboard_entry_does_not_depend_on_the_stream_rate(rate_hz, seconds, accepted):
    v, c = flying()
    c.run(seconds, Setpoint(pos_ned_m=(2.0, 0.0, -3.0)), sp_rate_hz=rate_hz)
    result = v.request_mode(Mode.OFFBOARD, c.t)
    assert result == (MAV_RESULT_ACCEPTED if accepted else MAV_RESULT_TEMPORARILY_REJECTED)


@pytest.mark.parametrize(("age_s", "accepted"), [(0.0, True), (0.9, True), (1.1, False)])
def test_offboard_entry_follows_the_age_of_the_last_setpoint(age_s, accepted):
    v, c = flying()
    c.run(0.5, Setpoint(pos_ned_m=(0.0, 0.0, -3.0)))
    c.run(age_s)  # PX4 offboardCheck: younger than COM_OF_LOSS_T (1 s)
    result = v.request_mode(Mode.OFFBOARD, c.t)
    assert result == (MAV_RESULT_ACCEPTED if accepted else MAV_RESULT_TEMPORARILY_REJECTED)


def test_modes_that_need_rc_are_refused_without_rc():
    v, c = flying()
    assert v.request_mode(Mode.POSCTL, c.t) == MAV_RESULT_TEMPORARILY_REJECTED
    assert v.status[-1].text == "Switching to Position is currently not available"
    assert v.mode is Mode.HOLD


def test_offboard_loss_with_default_params_descends_lands_and_disarms():
    v, c = flying(5.0)
    c.run(1.0, Setpoint(pos_ned_m=(0.0, 0.0, -5.0)))
    assert v.request_mode(Mode.OFFBOARD, c.t) == MAV_RESULT_ACCEPTED
    c.run(2.0, Setpoint(pos_ned_m=(0.0, 0.0, -5.0)))
    c.run(1.2)  # the stream stops: lost after COM_OF_LOSS_T
    assert v.mode is Mode.POSCTL and v.failsafe and v.armed
    assert any(s.text == "Failsafe activated" for s in v.status)
    c.run(4.0)
    assert -v.state.pos_ned_m[2] < 3.0  # descending at MPC_LAND_SPEED
    c.run(12.0)
    assert not v.armed and v.landed_state == LANDED_ON_GROUND
    assert v.mode is Mode.OFFBOARD  # PX4 reports the user's mode again once disarmed


def test_offboard_loss_holds_then_applies_com_obl_rc_act():
    v, c = flying()
    v.set_param("COM_OBL_RC_ACT", 4)  # land
    c.run(1.0, Setpoint(pos_ned_m=(2.0, 0.0, -3.0)))
    v.request_mode(Mode.OFFBOARD, c.t)
    c.run(5.0, Setpoint(pos_ned_m=(2.0, 0.0, -3.0)))
    assert v.mode is Mode.OFFBOARD
    c.run(v.params["COM_OF_LOSS_T"] + 0.1)
    assert v.mode is Mode.HOLD
    assert any(s.text == "Failsafe activated" for s in v.status)
    c.run(v.params["COM_FAIL_ACT_T"])
    assert v.mode is Mode.LAND
    c.run(20.0)
    assert v.landed_state == LANDED_ON_GROUND and not v.armed


def test_disarm_in_air_is_refused_and_arming_while_flying_changes_nothing():
    v, c = flying()
    assert v.disarm(c.t) == MAV_RESULT_TEMPORARILY_REJECTED and v.armed
    assert v.arm(c.t) == MAV_RESULT_ACCEPTED and v.armed  # PX4: already armed, no change
    assert v.takeoff(c.t) == MAV_RESULT_TEMPORARILY_REJECTED


def test_land_touches_down_and_disarms():
    v, c = flying()
    v.land(c.t)
    c.run(15.0)  # 3 m at MPC_LAND_SPEED, the last metre at MPC_LAND_CRWL, ~3 s to detect, 2 s
    assert v.state.on_ground and not v.armed
    assert v.mode is Mode.HOLD


def test_unused_arming_times_out():
    v = Vehicle()
    c = Clock(v)
    v.arm(c.t)
    c.run(v.params["COM_DISARM_PRFLT"] + 0.5)
    assert not v.armed


def test_rtl_returns_home_and_lands():
    v, c = flying()
    v.set_param("RTL_RETURN_ALT", 6.0)
    c.run(1.0, Setpoint(pos_ned_m=(12.0, -5.0, -3.0)))
    v.request_mode(Mode.OFFBOARD, c.t)
    c.run(10.0, Setpoint(pos_ned_m=(12.0, -5.0, -3.0)))
    v.return_to_launch(c.t)
    c.run(30.0)
    assert v.state.on_ground and math.hypot(*v.state.pos_ned_m[:2]) < 0.7


def test_body_frame_velocity_is_rotated_by_heading():
    v, c = flying()
    v.offboard_local(c.t, 0x5C7, 8, (0, 0, 0), (1.0, 0.0, 0.0), (0, 0, 0), 0.0, 0.0)
    sp = v._sp
    assert sp is not None and sp.vel_ned_m_s[0] == pytest.approx(math.cos(v.state.yaw_rad))
    assert not v.offboard_local(c.t, 0x9F8, 1, (math.inf, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0)


def test_a_failed_rotor_is_the_one_named_and_a_bad_number_is_refused():
    v, c = flying()
    with pytest.raises(ValueError, match="motor"):
        v.fail_motor(-1)  # would have been rotor 3 by Python indexing
    assert v.env.rotor_health == (1.0, 1.0, 1.0, 1.0)
    v.fail_motor(3)
    assert v.env.rotor_health == (1.0, 1.0, 0.0, 1.0) and v.armed
    c.run(3.0)
    assert -v.state.pos_ned_m[2] < 0.5  # three rotors do not hold a quadrotor up: it fell


def test_rtl_from_above_home_descends_without_climbing_first():
    v, c = flying(5.0)  # PX4's cone (RTL_CONE_ANG) needs no climb right above home
    v.return_to_launch(c.t)
    top = 0.0
    for _ in range(60):
        c.run(0.5)
        top = max(top, -v.state.pos_ned_m[2])
    assert top < 5.3 and v.state.on_ground and not v.armed


def test_a_vehicle_at_rest_on_the_ground_is_the_same_without_the_steps_left_out(monkeypatch):
    """Disarmed on the ground, tick leaves out the physics steps that would give the same
    state again (issue 11: an idle simulator's cost); every state, bit for bit, is what the
    steps give: before arming, after landing and disarming (rotors spinning down), in a
    changing wind, after a parameter change, under a sideways push it stands against and one
    that presses it down, after a motor fails while it stands."""
    import sim.vehicle as vehicle_mod
    from sim.model import Env

    def fly(v: Vehicle) -> list[str]:
        t, out = 0.0, []
        plan = [(2.0, None), (12.0, "takeoff"), (14.0, "land"), (40.0, "wind"), (3.0, "param"),
                (2.0, "push"), (2.0, None), (1.0, "press"), (2.0, None), (1.0, "motor"),
                (2.0, None)]  # fmt: skip
        force = {"push": (20.0, 0.0, 0.0), "press": (0.0, 0.0, 20.0)}
        for seconds, what in plan:
            if what == "takeoff":
                v.arm(t)
                v.takeoff(t, 3.0)
            elif what == "land":
                v.land(t)
            elif what == "param":
                v.set_param("SIH_MASS", 1.2)
            elif what == "motor":
                v.fail_motor(2)
            for k in range(int(round(seconds / DT))):
                env = Env(wind_ned_m_s=(0.5 * (k // 25 % 3), 0.0, 0.1)) if what == "wind" else (
                    Env(force_ned_n=force[what]) if what in force else None)
                v.tick(t, DT, env)
                t += DT
                out.append(repr(v.state.__dict__))
        assert not v.armed and v.landed
        return out

    skipped = []
    real_replaced = vehicle_mod.replaced
    monkeypatch.setattr(vehicle_mod, "replaced", lambda *a, **k: skipped.append(1) or
                        real_replaced(*a, **k))  # fmt: skip
    with_rest = fly(Vehicle())
    assert len(skipped) > 2000  # the test does leave steps out
    monkeypatch.setattr(vehicle_mod, "rests", lambda s, new: False)
    assert fly(Vehicle()) == with_rest
