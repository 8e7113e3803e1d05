"""PX4's parameter protocol for one simulated vehicle (MavlinkParametersManager): PARAM_VALUE
with the true param_count/param_index, INT32 values byte-wise in the float field, the full
list paced like PX4 sends it on UDP, PARAM_ERROR for a name or index that does not exist.
Mixed into `sim.link.Endpoint`."""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mav

from sim.link_host import LinkHost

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


# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload): opcodes and NAK error codes
_FTP_TERMINATE, _FTP_RESET, _FTP_ACK, _FTP_NAK = 1, 2, 128, 129
_FTP_READS = (5, 7, 15)  # ReadFile, WriteFile, BurstReadFile: need an open session
_FTP_FILE_OPS = (3, 4, 6, 8, 9, 10, 11, 12, 13, 14)  # list, open, create, remove, ...
_FTP_ERR_INVALID_SESSION, _FTP_ERR_UNKNOWN_COMMAND, _FTP_ERR_FILE_NOT_FOUND = 4, 7, 10

PARAMS_PER_TICK = 20  # PX4 sends up to 20 PARAM_VALUE per iteration on UDP


class Params(LinkHost):
    def _param_value(self, link: Link, name: str, index: int | None = None) -> None:
        params = self.vehicle.params
        if index is None:
            index = list(params).index(name)
        value, ptype = encode_param(params[name], self.vehicle.param_is_int(name))
        self._send(
            link,
            link.encoder.param_value_encode(name.encode(), value, ptype, len(params), index),
        )

    def _param_error(self, link: Link, msg, name: str, index: int) -> None:
        """PX4 answers a name or index it does not have with PARAM_ERROR DOES_NOT_EXIST."""
        self.counters["param_unknown"] += 1
        self._send(
            link,
            link.encoder.param_error_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), name.encode()[:16], index,
                mav.MAV_PARAM_ERROR_DOES_NOT_EXIST,
            ),
        )  # fmt: skip

    def _on_param_request_list(self, link: Link, msg, t_s: float) -> None:
        """The whole list, in index order, paced by `send_params` (a burst of hundreds of
        datagrams would overflow a client's socket buffer); a new request restarts it."""
        if self._for_us(msg):
            link.param_queue.clear()
            link.param_queue.extend(range(len(self.vehicle.params)))

    def send_params(self, link: Link) -> None:
        """Up to PARAMS_PER_TICK of a requested list, each with its index and the count."""
        if not link.param_queue:
            return
        names = list(self.vehicle.params)
        for _ in range(min(PARAMS_PER_TICK, len(link.param_queue))):
            index = link.param_queue.popleft()
            if index < len(names):
                self._param_value(link, names[index], index)

    def _on_param_request_read(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        names = list(self.vehicle.params)
        if msg.param_index < 0:
            if msg.param_id in self.vehicle.params:
                self._param_value(link, msg.param_id, names.index(msg.param_id))
            else:
                self._param_error(link, msg, msg.param_id, -1)
        elif msg.param_index < len(names):
            self._param_value(link, names[msg.param_index], msg.param_index)
        else:
            self._param_error(link, msg, "", msg.param_index)

    def _on_param_set(self, link: Link, msg, t_s: float) -> None:
        """Set and echo the new value (PARAM_VALUE with the parameter's own type); an unknown
        name: PARAM_ERROR. A value sent with the other type is read as the client typed it
        (PX4 drops it without an answer; an answer is kinder and still correct)."""
        if not self._for_us(msg):
            return
        name = msg.param_id
        if name not in self.vehicle.params:
            self._param_error(link, msg, name, -1)
            return
        self.vehicle.set_param(name, decode_param(msg.param_value, msg.param_type))
        self._param_value(link, name)

    def _on_ftp(self, link: Link, msg, t_s: float) -> None:
        """MAVLink FTP, answered at once: there is no file system (nor PX4's @PARAM/param.pck
        download), so every file operation is a NAK FileNotFound, a read or write without an
        open session InvalidSession, session resets an ACK. Ground stations (QGC, MAVProxy)
        then fall back to PARAM_REQUEST_LIST without waiting for a timeout."""
        if msg.target_system not in (0, self.vehicle.sysid):
            self.counters["rx_foreign"] += 1
            return
        req = bytes(msg.payload)
        seq, session, opcode = req[0] | req[1] << 8, req[2], req[3]
        if opcode in (_FTP_TERMINATE, _FTP_RESET):
            reply, data = _FTP_ACK, b""
        elif opcode in _FTP_READS:
            reply, data = _FTP_NAK, bytes([_FTP_ERR_INVALID_SESSION])
        elif opcode in _FTP_FILE_OPS:
            reply, data = _FTP_NAK, bytes([_FTP_ERR_FILE_NOT_FOUND])
        else:
            reply, data = _FTP_NAK, bytes([_FTP_ERR_UNKNOWN_COMMAND])
        seq = (seq + 1) & 0xFFFF
        out = struct.pack("<HBBBBBxI", seq, session, reply, len(data), opcode, 0, 0) + data
        self.counters[f"ftp_{'ack' if reply == _FTP_ACK else 'nak'}"] += 1
        self._send(
            link,
            link.encoder.file_transfer_protocol_encode(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(out.ljust(251, b"\0"))
            ),
        )


HANDLERS = {
    "FILE_TRANSFER_PROTOCOL": Params._on_ftp,
    "PARAM_REQUEST_LIST": Params._on_param_request_list,
    "PARAM_REQUEST_READ": Params._on_param_request_read,
    "PARAM_SET": Params._on_param_set,
}
