"""PX4's parameters, with PX4's names, types and defaults, and what the model takes from them.

The table (sim/px4_params.json) is every parameter PX4 752ecd3 reported for the SIH quad in
the reference recording (../shared/px4-reference/params.json: `params` and `related`), plus
MAV_SYS_ID and SYS_FAILURE_EN. An airframe (sim.airframe) overrides some of them, as a PX4
airframe file does. `quad_params` turns a parameter set into the model's QuadParams, so a
PARAM_SET of SIH_KDV, MPC_XY_VEL_MAX, MC_ROLL_P, ... changes the physics or the controller
at once, as on PX4.

    params = default_params("px4-sih-quad", sysid=1)     # name → value
    is_int("COM_OBL_RC_ACT")                              # True: INT32 on the wire
    qp = quad_params(params, airframe("px4-sih-quad").model_extras)
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from importlib import resources
from typing import Any

from sim.airframe import airframe
from sim.model import QuadParams


def _load() -> tuple[dict[str, float], frozenset[str]]:
    doc = json.loads(resources.files("sim").joinpath("px4_params.json").read_text())
    values = {name: v for name, (v, _) in doc["params"].items()}
    ints = frozenset(name for name, (_, kind) in doc["params"].items() if kind == "INT32")
    return values, ints


PX4_DEFAULTS, _INT_PARAMS = _load()

# PX4 name → (QuadParams field, conversion). Each one changes the model when set.
_FIELDS: dict[str, tuple[str, Callable[[float], Any]]] = {
    "SIH_MASS": ("mass_kg", float),
    "SIH_T_MAX": ("rotor_thrust_max_n", float),
    "SIH_Q_MAX": ("rotor_torque_max_nm", float),
    "SIH_T_TAU": ("motor_tau_s", float),
    "SIH_KDV": ("drag_linear_n_s_m", float),
    "SIH_KDW": ("angular_damping", float),
    "MPC_XY_P": ("mpc_xy_p", float),
    "MPC_Z_P": ("mpc_z_p", float),
    "MPC_XY_VEL_P_ACC": ("mpc_xy_vel_p_acc", float),
    "MPC_XY_VEL_I_ACC": ("mpc_xy_vel_i_acc", float),
    "MPC_XY_VEL_D_ACC": ("mpc_xy_vel_d_acc", float),
    "MPC_Z_VEL_P_ACC": ("mpc_z_vel_p_acc", float),
    "MPC_Z_VEL_I_ACC": ("mpc_z_vel_i_acc", float),
    "MPC_Z_VEL_D_ACC": ("mpc_z_vel_d_acc", float),
    "MPC_XY_VEL_MAX": ("mpc_xy_vel_max_m_s", float),
    "MPC_Z_VEL_MAX_UP": ("mpc_z_vel_max_up_m_s", float),
    "MPC_Z_VEL_MAX_DN": ("mpc_z_vel_max_dn_m_s", float),
    "MPC_TILTMAX_AIR": ("mpc_tiltmax_air_deg", float),
    "MPC_THR_HOVER": ("mpc_thr_hover", float),
    "MPC_USE_HTE": ("mpc_use_hte", bool),
    "MPC_THR_MIN": ("mpc_thr_min", float),
    "MPC_THR_MAX": ("mpc_thr_max", float),
    "MPC_THR_XY_MARG": ("mpc_thr_xy_marg", float),
    "MC_ROLL_P": ("mc_roll_p", float),
    "MC_PITCH_P": ("mc_pitch_p", float),
    "MC_YAW_P": ("mc_yaw_p", float),
}
_VECTORS = {  # PX4 names that make up one tuple-valued field
    "inertia_kg_m2": (("SIH_IXX", "SIH_IYY", "SIH_IZZ"), 1.0),
    "moment_arm_m": (("SIH_L_ROLL", "SIH_L_PITCH"), 1.0),
    "mc_rate_max_rad_s": (("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX"),
                          math.pi / 180.0),  # fmt: skip
}
MODEL_PARAMS: frozenset[str] = frozenset(_FIELDS) | frozenset(
    n for names, _ in _VECTORS.values() for n in names
)
# Values that would make the physics meaningless are held to these floors (PX4's own minimum
# for each is above them).
_FLOORS = {"mass_kg": 0.05, "rotor_thrust_max_n": 0.01, "rotor_torque_max_nm": 1e-4,
           "motor_tau_s": 1e-3, "inertia_kg_m2": 1e-5, "moment_arm_m": 0.01,
           "mc_rate_max_rad_s": 0.1, "mpc_thr_max": 0.05, "mpc_tiltmax_air_deg": 1.0,
           "mpc_xy_vel_p_acc": 0.01, "mpc_thr_hover": 0.05, "drag_linear_n_s_m": 0.0,
           "angular_damping": 0.0}  # fmt: skip


def is_int(name: str) -> bool:
    """INT32 on PX4 (travels byte-wise in the float); False for REAL32 and unknown names."""
    return name in _INT_PARAMS


def default_params(airframe_name: str | None = None, sysid: int = 1) -> dict[str, float]:
    """PX4's defaults with the airframe's values and this system id, in PX4's order (sorted)."""
    params = dict(PX4_DEFAULTS)
    params.update(airframe(airframe_name).params)
    params["MAV_SYS_ID"] = sysid
    return params


def quad_params(params: Mapping[str, float], extras: Mapping[str, float] | None = None,
                base: QuadParams | None = None) -> QuadParams:  # fmt: skip
    """The model's QuadParams from PX4 parameters (missing names keep `base`'s values)."""
    base = base or QuadParams()
    values: dict[str, Any] = dict(extras or {})
    for name, (fld, conv) in _FIELDS.items():
        if name in params:
            values[fld] = conv(params[name])
    for fld, (names, scale) in _VECTORS.items():
        if all(n in params for n in names):
            values[fld] = tuple(float(params[n]) * scale for n in names)
    for fld, floor in _FLOORS.items():
        if fld in values:
            v = values[fld]
            values[fld] = tuple(max(floor, c) for c in v) if isinstance(v, tuple) else max(floor, v)
    if "mpc_tiltmax_air_deg" in values:
        values["mpc_tiltmax_air_deg"] = min(89.0, values["mpc_tiltmax_air_deg"])
    return dataclasses.replace(base, **values)


def quad_params_for(airframe_name: str | None = None) -> QuadParams:
    """The named airframe (None: the default) with PX4's default tuning."""
    af = airframe(airframe_name)
    return quad_params(default_params(af.name), af.model_extras)
