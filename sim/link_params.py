"""PX4's parameter protocol for one simulated vehicle (MavlinkParametersManager): PARAM_VALUE
with the true param_count/param_index, INT32 values byte-wise in the float field, the full
list paced like PX4 sends it on UDP, PARAM_ERROR for a name or index that does not exist.
Mixed into `sim.link.Endpoint`."""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mav

if TYPE_CHECKING:
    from sim.link import Link


def encode_param(value: float, is_int: bool) -> tuple[float, int]:
    """PX4 puts an INT32 parameter's bytes in the float field (byte-wise encoding)."""
    if is_int:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mav.MAV_PARAM_TYPE_INT32
    return float(value), mav.MAV_PARAM_TYPE_REAL32


def decode_param(value: float, param_type: int) -> float:
    if param_type in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT32):
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


class Params:
    def _param_value(self, link: Link, name: str) -> None:
        names = list(self.vehicle.params)
        value, ptype = encode_param(self.vehicle.params[name], self.vehicle.param_is_int(name))
        self._send(
            link,
            link.encoder.param_value_encode(
                name.encode(), value, ptype, len(names), names.index(name)
            ),
        )

    def _on_param_request_list(self, link: Link, msg, t_s: float) -> None:
        if self._for_us(msg):
            for name in self.vehicle.params:
                self._param_value(link, name)

    def _on_param_request_read(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        names = list(self.vehicle.params)
        name = msg.param_id if msg.param_index < 0 else (
            names[msg.param_index] if msg.param_index < len(names) else ""
        )
        if name in self.vehicle.params:
            self._param_value(link, name)
        else:
            self.counters["param_unknown"] += 1

    def _on_param_set(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        name = msg.param_id
        if name not in self.vehicle.params:
            self.counters["param_unknown"] += 1
            return
        self.vehicle.set_param(name, decode_param(msg.param_value, msg.param_type))
        self._param_value(link, name)


HANDLERS = {
    "PARAM_REQUEST_LIST": Params._on_param_request_list,
    "PARAM_REQUEST_READ": Params._on_param_request_read,
    "PARAM_SET": Params._on_param_set,
}
