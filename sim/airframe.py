"""Named airframes for the bundled simulator, the way PX4 airframe files set parameters.

An airframe is a set of PX4 parameter values (PX4's names: the SIH_* airframe figures, the
controller tuning its airframe file sets) plus the few physical figures PX4's SIH does not
model (quadratic drag, how rotor thrust grows with the motor command). The default is PX4's
SIH quadrotor X (`sihsim_quadx`, airframe 10040) with every value PX4 752ecd3 reported, so
`cpf sim` flies like PX4 SITL with SIH:

- thrust per rotor SIH_T_MAX · u (u the motor command 0..1, first-order lag SIH_T_TAU),
  yaw torque SIH_Q_MAX · u, moment arms SIH_L_ROLL / SIH_L_PITCH, inertia SIH_IXX/IYY/IZZ;
- linear drag SIH_KDV (N per m/s of air-relative velocity), angular damping SIH_KDW.

On a 1 kg airframe with SIH_KDV = 1 and MPC_TILTMAX_AIR = 45° the drag balances the largest
horizontal thrust at g · tan 45° / (KDV / m) ≈ 9.8 m/s: that, not MPC_XY_VEL_MAX, is the top
speed PX4 shows.

    from sim.airframe import airframe, AIRFRAMES
    af = airframe("px4-sih-quad")      # ConfigError naming the known ones if unknown
    af.params["SIH_MASS"], af.model_extras
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from protocol.errors import ConfigError

DEFAULT_AIRFRAME = "px4-sih-quad"


@dataclass(frozen=True)
class Airframe:
    name: str
    description: str
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameter overrides
    model_extras: dict[str, float] = field(default_factory=dict)  # QuadParams fields


# PX4's SIH quad: the values are PX4's defaults for airframe 10040 (params.json); they are
# listed here as well so that the profile says what it is without the parameter table.
_SIH_QUAD = Airframe(
    DEFAULT_AIRFRAME,
    "PX4 SIH quadrotor X (sihsim_quadx, 1 kg, 4 x 5 N, linear drag 1 N/(m/s)): the default",
    {
        "SIH_MASS": 1.0, "SIH_IXX": 0.025, "SIH_IYY": 0.025, "SIH_IZZ": 0.03,
        "SIH_T_MAX": 5.0, "SIH_Q_MAX": 0.1, "SIH_L_ROLL": 0.2, "SIH_L_PITCH": 0.2,
        "SIH_KDV": 1.0, "SIH_KDW": 0.025, "SIH_T_TAU": 0.05,
        "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0, "MPC_THR_HOVER": 0.5,
    },  # fmt: skip
    {"thrust_exponent": 1.0, "drag_quadratic_n_s2_m2": 0.0},
)

# The airframe `cpf sim` flew before it followed PX4's SIH: 3DR Iris-like, 1.5 kg, about ten
# times less drag. Kept for comparison; it outruns PX4 (12 m/s where PX4 makes 9.8).
_LOWDRAG = Airframe(
    "lowdrag",
    "the earlier Iris-like airframe (1.5 kg, drag 0.1 N/(m/s) + 0.01 N/(m/s)^2): faster than PX4",
    {
        "SIH_MASS": 1.5, "SIH_IXX": 0.029125, "SIH_IYY": 0.029125, "SIH_IZZ": 0.055225,
        "SIH_T_MAX": 5.84e-6 * 1100.0**2, "SIH_Q_MAX": 0.06 * 5.84e-6 * 1100.0**2,
        "SIH_L_ROLL": 0.25 / math.sqrt(2.0), "SIH_L_PITCH": 0.25 / math.sqrt(2.0),
        "SIH_KDV": 0.1, "SIH_KDW": 0.002, "SIH_T_TAU": 0.02,
        "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MPC_THR_HOVER": 0.52,
    },  # fmt: skip
    {"thrust_exponent": 2.0, "drag_quadratic_n_s2_m2": 0.01},
)

# A larger quadrotor (650 mm class, 2.5 kg on four 12 N rotors, a bigger frontal area: drag
# 3 N per m/s, so it tops out near 8.2 m/s; more inertia, slower motors): the same
# controller, a heavier and slower response.
_LARGE = Airframe(
    "large-quad",
    "a 650 mm class quadrotor (2.5 kg, 4 x 12 N, linear drag 3 N/(m/s), slower motors)",
    {
        "SIH_MASS": 2.5, "SIH_IXX": 0.08, "SIH_IYY": 0.08, "SIH_IZZ": 0.14,
        "SIH_T_MAX": 12.0, "SIH_Q_MAX": 0.3, "SIH_L_ROLL": 0.23, "SIH_L_PITCH": 0.23,
        "SIH_KDV": 3.0, "SIH_KDW": 0.08, "SIH_T_TAU": 0.08,
        "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0, "MPC_THR_HOVER": 0.51,
    },  # fmt: skip
    {"thrust_exponent": 1.0, "drag_quadratic_n_s2_m2": 0.0},
)

AIRFRAMES: dict[str, Airframe] = {a.name: a for a in (_SIH_QUAD, _LOWDRAG, _LARGE)}


def airframe(name: str | None = None) -> Airframe:
    """The named airframe (None: the default); a ConfigError listing the names if unknown."""
    key = DEFAULT_AIRFRAME if name is None else name
    if key not in AIRFRAMES:
        raise ConfigError(
            f"unknown airframe {name!r}: give one of {', '.join(sorted(AIRFRAMES))}"
        )
    return AIRFRAMES[key]
