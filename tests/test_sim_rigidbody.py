"""The rigid-body model behind the headless fleet's VehicleModel contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.commands.simulate import simulate
from agent.core.coordination import Setpoint
from protocol.frames import enu_to_ned
from protocol.mission import load_mission
from sim.rigidbody import RigidBodyModel

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


def test_starts_flying_and_tracks_a_moving_enu_setpoint():
    model = RigidBodyModel()
    s = model.initial_state(np.array([1.0, 2.0, 20.0]), np.array([0.0, 1.0, 0.0]))
    assert np.allclose(model.position_enu_m(s), [1.0, 2.0, 20.0])
    assert np.allclose(model.velocity_enu_m_s(s), [0.0, 1.0, 0.0])
    for k in range(250):  # 5 s at 50 Hz: north at 1 m/s with feed-forward
        t = (k + 1) * 0.02
        sp = Setpoint(np.array([1.0, 2.0 + t, 20.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
        s = model.step(s, sp, 0.02)
    # PX4's SIH quad trails a moving setpoint by ~0.2 s of travel (reference trajectories).
    assert np.linalg.norm(model.position_enu_m(s) - [1.0, 7.0, 20.0]) < 0.3
    assert np.linalg.norm(model.velocity_enu_m_s(s) - [0.0, 1.0, 0.0]) < 0.1


def test_paper_mission_flown_headless_with_the_rigid_body_arrives_together(
    tmp_path, monkeypatch
):
    """The bundled simulator's full quadrotor as the headless fleet's model, chosen by name
    (`cpf simulate --model rigidbody`): the same coordination outcome as the point mass."""
    steps = []
    step = RigidBodyModel.step
    monkeypatch.setattr(RigidBodyModel, "step", lambda self, *a: steps.append(1) or step(self, *a))
    s = simulate(load_mission(PAPER), tmp_path, model="rigidbody", figures=False)
    assert s["vehicle_model"] == "rigidbody" and len(steps) > 5000  # it flew every tick
    assert s["arrival_spread_s"] <= 0.1
    assert s["coordination_error_at_arrival_s"] <= 0.05
    assert 18.0 <= s["arrival_mean_s"] <= 18.8  # the paper flew 18.38 s
    assert s["message_ratio"] <= 0.03
    assert s["min_separation_m"] >= 8.0


def test_enu_in_and_out_agree_with_protocol_frames():
    model = RigidBodyModel()
    pos, vel = np.array([3.0, -7.0, 12.0]), np.array([0.5, 2.0, -1.0])
    s = model.initial_state(pos, vel)
    assert s.pos_ned_m == tuple(enu_to_ned(pos)) and s.vel_ned_m_s == tuple(enu_to_ned(vel))
    assert np.array_equal(model.position_enu_m(s), pos)
    assert np.array_equal(model.velocity_enu_m_s(s), vel)
