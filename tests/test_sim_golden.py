"""The simulated flight itself, held still: fixed flight profiles give the trajectory they gave
before the physics was rewritten for speed (issue 11), to 1e-9.

The PX4 conformance table rounds its figures and looks at a few of them; a change in what
the vehicle does while disarmed, in one airframe's rotor law, or in the attitude-setpoint
path can leave it untouched. Here every profile samples the whole state (position, velocity,
attitude, body rates, rotor speeds, velocity integrator, thrust setpoint, mode, arming, land
detector) every second. tests/sim_golden.json was recorded from sim/ at 7e4ee66,
before the rewrite (12 significant digits); a deliberate change of behaviour re-records it
(`python tests/test_sim_golden.py` writes it) and says why in its commit.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.model import CALM, Env, Setpoint, initial_state, step
from sim.params import quad_params_for
from sim.vehicle import Mode, Vehicle

DT = 1.0 / 250.0
GOLDEN_FILE = Path(__file__).with_name("sim_golden.json")


def _sample(v: Vehicle) -> list[float]:
    s = v.state
    return [*s.pos_ned_m, *s.vel_ned_m_s, *s.q, *s.omega_frd_rad_s, *s.rotor_rad_s,
            *s.vel_int_m_s2, s.thrust_sp_frac, float(v.armed), float(v.land_detector.landed),
            float(list(Mode).index(v.mode))]  # fmt: skip


def fly_vehicle(airframe: str | None) -> list[list[float]]:
    """Idle on the ground, arm, TAKEOFF, HOLD, OFFBOARD position step, a velocity setpoint
    with a yaw rate, an attitude setpoint, a rate setpoint, wind and a push, LAND."""
    v = Vehicle(airframe=airframe, yaw_rad=0.4)
    t, n, out = 0.0, 0, []
    phases: list[tuple[float, Setpoint | None, Env | None]] = [
        (2.0, None, None),  # disarmed: the motors stay off
        (9.0, None, None),  # after arm + takeoff
        (6.0, Setpoint(pos_ned_m=(12.0, -5.0, -6.0), yaw_rad=1.2), None),
        (5.0, Setpoint(vel_ned_m_s=(3.0, 2.0, -0.5), yaw_rate_rad_s=0.4), None),
        (2.0, Setpoint(att_q=(0.995, 0.05, -0.08, 0.02), thrust_frac=0.55), None),
        (1.0, Setpoint(body_rate_rad_s=(0.2, -0.1, 0.5), thrust_frac=0.5), None),
        (6.0, Setpoint(pos_ned_m=(10.0, 0.0, -5.0)),
         Env(wind_ned_m_s=(3.0, -1.0, 0.2), force_ned_n=(2.0, 1.0, 0.0))),
        (25.0, None, CALM),  # LAND in calm air, disarm, stand on the ground
    ]  # fmt: skip
    for k, (seconds, sp, env) in enumerate(phases):
        if k == 1:
            v.arm(t)
            v.takeoff(t, 4.0)
        elif k == 2:
            v.offboard_setpoint(t, sp)  # type: ignore[arg-type]
            v.request_mode(Mode.OFFBOARD, t)
        elif k == 7:
            v.land(t)
        for i in range(int(round(seconds / DT))):
            if sp is not None and i % 10 == 0:
                v.offboard_setpoint(t, sp)
            v.tick(t, DT, env)
            t, n = t + DT, n + 1
            if n % 250 == 0:
                out.append(_sample(v))
    return out


def fly_model(airframe: str | None) -> list[list[float]]:
    """The pure model: a position step with one rotor failing, then the motors off."""
    p = quad_params_for(airframe)
    s, out = initial_state(0.0, (0.0, 0.0, -10.0)), []
    sp = Setpoint(pos_ned_m=(5.0, 5.0, -12.0), yaw_rad=-1.0)
    for i in range(6 * 250):
        env = Env(rotor_health=(1.0, 1.0, 0.5 if i > 750 else 1.0, 1.0), motors_on=i < 1250)
        s = step(p, s, sp, DT, env)
        if i % 250 == 249:
            out.append([*s.pos_ned_m, *s.vel_ned_m_s, *s.q, *s.omega_frd_rad_s, *s.rotor_rad_s,
                        *s.vel_int_m_s2, float(s.on_ground)])  # fmt: skip
    return out


PROFILES = {
    f"{kind}-{af or 'default'}": (fly, af)
    for kind, fly in (("vehicle", fly_vehicle), ("model", fly_model))
    for af in (None, "lowdrag")
}


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_flight_profile_is_the_recorded_one(name):
    fly, af = PROFILES[name]
    got = fly(af)
    want = json.loads(GOLDEN_FILE.read_text())[name]
    assert len(got) == len(want)
    for k, (g_row, w_row) in enumerate(zip(got, want, strict=True)):
        assert g_row == pytest.approx(w_row, rel=1e-9, abs=1e-9), f"{name}: sample {k}"


if __name__ == "__main__":
    table = {name: [[float(f"{x:.12g}") for x in row] for row in fly(af)]
             for name, (fly, af) in sorted(PROFILES.items())}  # fmt: skip
    GOLDEN_FILE.write_text("{\n" + ",\n".join(
        f"{json.dumps(name)}: [\n" + ",\n".join(json.dumps(row) for row in rows) + "\n]"
        for name, rows in table.items()) + "\n}\n")  # one sample a line
