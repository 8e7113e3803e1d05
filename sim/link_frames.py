"""MAVLink 2 frames of the telemetry streams, packed straight from field values.

pymavlink builds a message object per message and packs it through a header object and a
bytearray; at PX4's stream rates (several hundred messages a second per vehicle) that is a
visible share of the simulator's cost. A `Framer` does the same packing once per message
type: the field order, arrays, CRC_EXTRA and wire layout come from pymavlink's own message
class, so a frame is byte for byte what `msg.pack(encoder)` gives (tests/test_sim_streams.py
holds the two together). Unsigned frames only, as PX4 SITL sends them.
"""

from __future__ import annotations

import operator
import struct
from collections import namedtuple
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mav

_MAGIC_V2 = 0xFD
_CRC = struct.Struct("<H")

_fast_crc = getattr(mav, "mcrf4xx", None)  # fastcrc, a pymavlink dependency, when installed


def _crc(data: bytes) -> int:
    if _fast_crc is not None:
        return int(_fast_crc(data, 0xFFFF))
    return int(mav.x25crc(data).crc)


class Framer:
    """Packs one message type: `frame(seq, sysid, compid, values)` with `values` in the
    message's field order (pymavlink's `*_encode` argument order; trailing extension fields
    may be left out and are then zero)."""

    def __init__(self, cls: Any) -> None:
        self.msg_id: int = cls.id
        self.name: str = cls.msgname
        self._crc_extra = bytes((cls.crc_extra,))
        self._struct: struct.Struct = cls.unpacker
        names: list[str] = cls.fieldnames
        self._n_fields = len(names)
        # wire position k holds field names.index(ordered[k]), an array of length n or a scalar
        self._wire = [(names.index(f), n) for f, n in
                      zip(cls.ordered_fieldnames, cls.array_lengths, strict=True)]  # fmt: skip
        self._scalar_only = all(n == 0 for _, n in self._wire)
        self._wire_order = operator.itemgetter(*(i for i, _ in self._wire))  # fields → wire
        self._defaults: list[Any] = [[0] * n if n else 0 for _, n in
                                     sorted(self._wire)]  # fmt: skip

    def payload(self, values: Sequence[Any]) -> bytes:
        if len(values) < self._n_fields:
            values = [*values, *self._defaults[len(values):]]
        if self._scalar_only:
            body = self._struct.pack(*self._wire_order(values))
        else:
            flat: list[Any] = []
            for i, n in self._wire:
                if n:
                    flat.extend(values[i])
                else:
                    flat.append(values[i])
            body = self._struct.pack(*flat)
        return body.rstrip(b"\x00") or body[:1]  # MAVLink 2 drops trailing zeros, keeps 1 byte

    def frame(self, seq: int, sysid: int, compid: int, values: Sequence[Any]) -> bytes:
        return self.frame_payload(seq, sysid, compid, self.payload(values))

    def frame_payload(self, seq: int, sysid: int, compid: int, body: bytes) -> bytes:
        """The frame around a `payload(values)`."""
        return assemble(seq, self.tail(sysid, compid), len(body), body, body + self._crc_extra)

    def tail(self, sysid: int, compid: int) -> bytes:
        """The last five bytes of the header (system, component, message id): the same for
        every message of this type a link sends."""
        i = self.msg_id
        return bytes((sysid, compid, i & 0xFF, (i >> 8) & 0xFF, i >> 16))

    def parts(self, values: Sequence[Any]) -> tuple[int, bytes, bytes]:
        """`payload(values)` as `assemble` takes it: its length, itself, and itself followed by
        the CRC_EXTRA (one payload serves both links of a tick: only the header's sequence
        number differs)."""
        body = self.payload(values)
        return len(body), body, body + self._crc_extra


def assemble(seq: int, tail: bytes, n: int, body: bytes, body_extra: bytes) -> bytes:
    """A MAVLink 2 frame: magic, length, flags, `seq`, `tail` (`Framer.tail`), the payload
    `body` of `n` bytes, the CRC over all but the magic and then the CRC_EXTRA (`body_extra` is
    `body` followed by it: `Framer.parts`)."""
    head = bytes((n, 0, 0, seq)) + tail
    crc = _fast_crc(head + body_extra, 0xFFFF) if _fast_crc is not None else _crc(
        head + body_extra
    )
    return b"\xfd" + head + body + _CRC.pack(crc)


def framer(name: str) -> Framer:
    """The Framer of MAVLink message `name` (e.g. "ATTITUDE")."""
    return Framer(mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{name}")])


class _Inbound:
    """What the endpoint's handlers use of pymavlink's message interface, for the named
    tuples `Unframer.decode` gives (the fields by name, then the frame's seq, sysid, compid)."""

    __slots__ = ()
    _name: str
    _id: int
    mav_seq: int
    mav_src: int
    mav_comp: int

    def get_type(self) -> str:
        return self._name

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's names
        return self._id

    def get_srcSystem(self) -> int:  # noqa: N802
        return self.mav_src

    def get_srcComponent(self) -> int:  # noqa: N802
        return self.mav_comp

    def get_seq(self) -> int:
        return self.mav_seq


def _inbound_type(cls: Any) -> type:
    fields = namedtuple(cls.msgname.title().replace("_", ""),  # type: ignore[misc]
                        (*cls.fieldnames, "mav_seq", "mav_src", "mav_comp"))  # fmt: skip
    return type(fields.__name__, (fields, _Inbound), {"__slots__": (), "_name": cls.msgname,
                                                      "_id": cls.id})  # fmt: skip


class Unframer:
    """Reads a datagram that is exactly one unsigned MAVLink 2 frame of one of `names`, as
    pymavlink's parser reads it: the length byte matching the datagram, the CRC (with the
    message's CRC_EXTRA) checked, a payload cut short by MAVLink 2's trailing-zero rule padded
    with zeros, the fields unpacked by pymavlink's own struct in its field order. Anything
    else (several frames, MAVLink 1, signed, torn, other messages) gives None and is left to
    pymavlink. The agents' setpoint streams are most of what a vehicle receives, and
    pymavlink's byte-by-byte parser takes several times as long per frame."""

    def __init__(self, names: Sequence[str]) -> None:
        self._types: dict[int, tuple[type, bytes, struct.Struct, Any]] = {}
        for name in names:
            cls = mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{name}")]
            if any(cls.array_lengths) or "char" in cls.fieldtypes or len(cls.fieldnames) < 2:
                raise ValueError(f"{name}: only messages of two or more scalar fields")
            self._types[cls.id] = (_inbound_type(cls), bytes((cls.crc_extra,)), cls.unpacker,
                                   operator.itemgetter(*cls.orders))  # fmt: skip

    def decode(self, data: bytes) -> Any:
        """The message in `data` (a named tuple, pymavlink's field names), or None."""
        n = len(data)
        if n < 12 or data[0] != _MAGIC_V2 or data[2] != 0 or data[1] + 12 != n:
            return None
        kind = self._types.get(data[7] | data[8] << 8 | data[9] << 16)
        if kind is None:
            return None
        inbound, crc_extra, unpacker, order = kind
        end = n - 2
        body = data[10:end]
        room = unpacker.size - len(body)
        if room < 0 or _crc(data[1:end] + crc_extra) != data[end] | data[end + 1] << 8:
            return None
        values = order(unpacker.unpack(body + bytes(room)))
        return tuple.__new__(inbound, (*values, data[4], data[5], data[6]))
