"""The rigid-body quadrotor (sim.model) behind the headless fleet's `VehicleModel` protocol.

`cpf simulate` flies `sim.pointmass.PointMass` by default; `RigidBodyModel` is the same
contract with the full model of `cpf sim` (attitude, rotors, motor lag, tilt limit) and its
default airframe (PX4's SIH quad, sim.airframe; `RigidBodyModel(airframe="lowdrag")`), so a
headless run shows what the MAVLink simulator would do. Frame: mission ENU in and out; inside,
a local NED frame with its origin at the mission origin (the ground is up = 0). The caller's
control step `dt_s` is split into physics steps of at most 1 / physics_rate_hz.

    model = RigidBodyModel()
    s = model.initial_state(np.array([0.0, 0.0, 20.0]), np.array([0.0, 1.0, 0.0]))
    s = model.step(s, setpoint, 0.02)      # setpoint: any sim.pointmass.EnuSetpoint
    model.position_enu_m(s), model.velocity_enu_m_s(s)

Pure: state in, new state out.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.frames import enu_to_ned, ned_to_enu
from sim.model import (
    CALM,
    GRAVITY_M_S2,
    Env,
    QuadParams,
    QuadState,
    Setpoint,
    quat_from_yaw,
    rotor_speed_for_thrust,
    step,
)


def _ned(vec_enu) -> tuple[float, float, float]:
    """Mission ENU → the model's NED, as the plain tuple sim.model takes (finite values only:
    the matrix form of protocol.frames mixes a NaN into every component)."""
    n, e, d = enu_to_ned(vec_enu)
    return (float(n), float(e), float(d))


class RigidBodyModel:
    """Implements sim.pointmass.VehicleModel with sim.model's quadrotor."""

    def __init__(
        self,
        params: QuadParams | None = None,
        physics_rate_hz: float = 250.0,
        env: Env = CALM,
        airframe: str | None = None,
    ) -> None:
        if params is None:
            from sim.params import quad_params_for

            params = quad_params_for(airframe)
        self.params = params
        self.max_dt_s = 1.0 / physics_rate_hz
        self.env = env

    def initial_state(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> QuadState:
        """Level, heading north, rotors at hover speed: flying if above the ground."""
        p = self.params
        pos = _ned(pos_enu_m)
        airborne = pos[2] < 0.0
        hover = rotor_speed_for_thrust(p, p.mass_kg * GRAVITY_M_S2 / 4.0)
        return QuadState(
            pos_ned_m=pos,
            vel_ned_m_s=_ned(vel_enu_m_s) if airborne else (0.0, 0.0, 0.0),
            q=quat_from_yaw(0.0),
            rotor_rad_s=(hover,) * 4 if airborne else (0.0,) * 4,
            on_ground=not airborne,
        )

    def step(self, state: QuadState, setpoint, dt_s: float) -> QuadState:
        sp = Setpoint(
            _ned(setpoint.pos_enu_m), _ned(setpoint.vel_enu_m_s), _ned(setpoint.acc_enu_m_s2)
        )
        n = max(1, math.ceil(dt_s / self.max_dt_s - 1e-9))
        h = dt_s / n
        for _ in range(n):
            state = step(self.params, state, sp, h, self.env)
        return state

    def position_enu_m(self, state: QuadState) -> np.ndarray:
        return ned_to_enu(state.pos_ned_m)

    def velocity_enu_m_s(self, state: QuadState) -> np.ndarray:
        return ned_to_enu(state.vel_ned_m_s)
