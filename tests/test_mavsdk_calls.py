"""The agent's direct calls into MAVSDK's C library carry the same values as the binding's.

`agent.runtime.mavsdk_offboard.setpoint_call` fills MAVSDK's three C setpoint structures
itself, and `mavsdk_telemetry.subscribe_position_velocity` reads the six C floats of each
position-velocity sample itself; here both run against the binding's own C structure types
with the C functions replaced by recorders, and fall back to the binding's public methods when
its internals are missing. (The real library is flown end to end by tests/test_agent_e2e.py.)
"""

from __future__ import annotations

import pytest
from mavsdk.plugins.offboard import offboard as ob
from mavsdk.plugins.telemetry import telemetry as tm

from agent.runtime.mavsdk_offboard import setpoint_call
from agent.runtime.mavsdk_telemetry import subscribe_position_velocity


class CLib:
    def __init__(self, result: int = int(ob.OffboardResult.SUCCESS)) -> None:
        self.result, self.calls, self.subscribed = result, [], []

    def mavsdk_offboard_set_position_velocity_acceleration_ned(self, handle, pos, vel, acc):
        self.calls.append((handle, pos, vel, acc))
        return self.result

    def mavsdk_telemetry_subscribe_position_velocity_ned(self, handle, callback, user_data):
        self.subscribed.append(callback)
        return 1234

    def mavsdk_telemetry_unsubscribe_position_velocity_ned(self, handle, subscription):
        pass


class Plugin:
    def __init__(self, lib: CLib) -> None:
        self._lib, self._subscriptions = lib, {}

    def _require_handle(self) -> int:
        return 77


def test_a_setpoint_reaches_the_c_function_field_by_field():
    lib = CLib()
    setpoint_call(Plugin(lib))(1.5, -2.0, -10.0, 0.5, 0.25, -0.125, 0.0, 1.0, -1.0, 90.0)
    (handle, pos, vel, acc), = lib.calls
    assert handle == 77
    assert (pos.north_m, pos.east_m, pos.down_m, pos.yaw_deg) == (1.5, -2.0, -10.0, 90.0)
    assert (vel.north_m_s, vel.east_m_s, vel.down_m_s, vel.yaw_deg) == (0.5, 0.25, -0.125, 90.0)
    assert (acc.north_m_s2, acc.east_m_s2, acc.down_m_s2) == (0.0, 1.0, -1.0)


def test_a_refused_setpoint_raises_the_bindings_error():
    send = setpoint_call(Plugin(CLib(int(ob.OffboardResult.NO_SYSTEM))))
    with pytest.raises(ob.OffboardError) as err:
        send(0.0, 0.0, -5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert err.value.result is ob.OffboardResult.NO_SYSTEM


def test_without_the_bindings_internals_the_public_calls_are_used():
    class Public:
        def __init__(self) -> None:
            self.got: list = []

        def set_position_velocity_acceleration_ned(self, *setpoint):
            self.got.append(setpoint)

        def subscribe_position_velocity_ned(self, callback):
            self.got.append(callback)

    plugin = Public()
    setpoint_call(plugin)(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0)
    pos, vel, acc = plugin.got.pop()
    assert (pos.north_m, vel.down_m_s, acc.east_m_s2, pos.yaw_deg) == (1.0, 6.0, 8.0, 10.0)
    fallback = lambda pv, ud: None  # noqa: E731
    subscribe_position_velocity(plugin, print, fallback)
    assert plugin.got == [fallback]


def test_a_position_velocity_sample_arrives_as_its_six_floats_in_order():
    lib, got = CLib(), []
    plugin = Plugin(lib)
    subscribe_position_velocity(plugin, lambda *v: got.append(v), lambda pv, ud: None)
    (callback,) = lib.subscribed
    assert plugin._subscriptions[1234][0] is callback  # kept alive, released with the plugin
    sample = tm.PositionVelocityNedCStruct()
    sample.position.north_m, sample.position.east_m, sample.position.down_m = 1.25, -3.5, -20.0
    sample.velocity.north_m_s, sample.velocity.east_m_s, sample.velocity.down_m_s = 0.5, 2.0, -0.75
    callback(sample, None)
    assert got == [(1.25, -3.5, -20.0, 0.5, 2.0, -0.75)]
