"""The vehicles' flight envelope a mission is planned for: the optional `[envelope]` table.

    [envelope]                 # every key optional; the defaults are PX4's SIH quad with margin
    max_speed_h_m_s = 8.5      # horizontal speed (east/north)
    max_speed_up_m_s = 2.5     # climb
    max_speed_down_m_s = 1.2   # descent
    max_accel_h_m_s2 = 3.0     # horizontal acceleration
    max_accel_v_m_s2 = 2.0     # vertical acceleration (up or down)

A plan must stay inside it at the schedule's highest pace (`cpf check` exits 2 otherwise). The
defaults are the SIH quadrotor of PX4 SITL (PX4's default simulated airframe), measured in
`../shared/px4-reference/summary.json`, each with a margin so the coordination law has room to
catch up (it speeds a vehicle that lags beyond the desired pace):

- horizontal 8.5 m/s: the SIH quad tops out at ~9.8 m/s (drag SIH_KDV = 1 against the 45° tilt
  limit MPC_TILTMAX_AIR, well below MPC_XY_VEL_MAX = 12); 8.5 leaves 13 % (1.3 m/s).
- climb 2.5 m/s: MPC_Z_VEL_MAX_UP = 3 and a measured clamp of ~2.85 m/s; 12 % below that.
- descent 1.2 m/s: MPC_Z_VEL_MAX_DN = 1.5, measured 1.38–1.47 m/s when 1.5 is commanded;
  20 % below the parameter, 13 % below the lowest measured clamp.
- horizontal acceleration 3.0 m/s²: MPC_ACC_HOR = 3 (MPC_ACC_HOR_MAX = 5); PX4 follows a
  feed-forward above it, but a plan that stays within it needs no tilt reserve.
- vertical acceleration 2.0 m/s²: half of MPC_ACC_UP_MAX = 4, two thirds of MPC_ACC_DOWN_MAX = 3
  (one figure for both ways, the lower of the two with margin).

Public API:
    Envelope (frozen; defaults above; its fields are the schema of the table, protocol.schema)
    DEFAULT_ENVELOPE, ENVELOPE_KEYS
    PX4_PARAM[field] -> the PX4 parameter (and its SIH default) that bounds each field
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from protocol.checks import Number
from protocol.schema import key


def _speed(default: float, upper: float) -> float:
    """A figure of the envelope: positive, and at most `upper` (no multicopter cpf flies is
    meant above it: a typo such as 85 for 8.5)."""
    return key(Number(0.0, upper, open_lo=True, wording="sides"), default)


@dataclass(frozen=True)
class Envelope:
    max_speed_h_m_s: float = _speed(8.5, 50.0)
    max_speed_up_m_s: float = _speed(2.5, 20.0)
    max_speed_down_m_s: float = _speed(1.2, 20.0)
    max_accel_h_m_s2: float = _speed(3.0, 20.0)
    max_accel_v_m_s2: float = _speed(2.0, 20.0)


DEFAULT_ENVELOPE = Envelope()
ENVELOPE_KEYS: tuple[str, ...] = tuple(f.name for f in fields(Envelope))

# What bounds each figure on PX4 (the SIH quad's default; measured figures in the docstring).
PX4_PARAM: dict[str, str] = {
    "max_speed_h_m_s": "PX4 SIH quad top speed ~9.8 m/s; MPC_XY_VEL_MAX default 12",
    "max_speed_up_m_s": "PX4 MPC_Z_VEL_MAX_UP default 3",
    "max_speed_down_m_s": "PX4 MPC_Z_VEL_MAX_DN default 1.5",
    "max_accel_h_m_s2": "PX4 MPC_ACC_HOR default 3",
    "max_accel_v_m_s2": "PX4 MPC_ACC_UP_MAX default 4, MPC_ACC_DOWN_MAX 3",
}
