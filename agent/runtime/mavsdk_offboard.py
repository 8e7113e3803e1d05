"""MAVSDK's offboard position-velocity-acceleration NED setpoint as one C call per tick.

The binding's `Offboard.set_position_velocity_acceleration_ned` takes three Python setpoint
objects, builds a ctypes structure from each and an enum from the result code on every call;
at the control rate, on the event loop's thread, that was about half of the call's cost.
`setpoint_call(offboard)` returns `send(pn, pe, pd, vn, ve, vd, an, ae, ad, yaw_deg)`, which
fills the three C structures directly and calls the same C function with the binding's own
checks: a destroyed plugin raises instead of crashing in C (`_require_handle`), and a result
other than SUCCESS raises `OffboardError` as the binding's method does. The values reach
MAVSDK as the same C floats. A binding without these internals (mavsdk is pinned to 4.x, whose
generated plugins all have them) gets its public method instead: same effect, its cost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

SetpointCall = Callable[[float, float, float, float, float, float, float, float, float, float],
                        None]  # fmt: skip


def setpoint_call(offboard: Any) -> SetpointCall:
    """`send(pn, pe, pd, vn, ve, vd, an, ae, ad, yaw_deg)` for MAVSDK's `Offboard` plugin."""
    from mavsdk.plugins.offboard import offboard as binding

    try:
        c_set = offboard._lib.mavsdk_offboard_set_position_velocity_acceleration_ned
        handle = offboard._require_handle
        pos_t, vel_t = binding.PositionNedYawCStruct, binding.VelocityNedYawCStruct
        acc_t, result_t, error_t = (binding.AccelerationNedCStruct, binding.OffboardResult,
                                    binding.OffboardError)  # fmt: skip
    except AttributeError:
        return _public_call(offboard, binding)
    success = int(result_t.SUCCESS)

    def send(pn: float, pe: float, pd: float, vn: float, ve: float, vd: float, an: float,
             ae: float, ad: float, yaw_deg: float) -> None:  # fmt: skip
        code = c_set(handle(), pos_t(pn, pe, pd, yaw_deg), vel_t(vn, ve, vd, yaw_deg),
                     acc_t(an, ae, ad))  # fmt: skip
        if code != success:
            raise error_t(result_t(code), "set_position_velocity_acceleration_ned()")

    return send


def _public_call(offboard: Any, binding: Any) -> SetpointCall:
    def send(pn: float, pe: float, pd: float, vn: float, ve: float, vd: float, an: float,
             ae: float, ad: float, yaw_deg: float) -> None:  # fmt: skip
        offboard.set_position_velocity_acceleration_ned(
            binding.PositionNedYaw(pn, pe, pd, yaw_deg),
            binding.VelocityNedYaw(vn, ve, vd, yaw_deg),
            binding.AccelerationNed(an, ae, ad),
        )

    return send
