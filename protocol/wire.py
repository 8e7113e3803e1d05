"""The binary message every cpf process exchanges on the bus, and its codec.

One fixed-size little-endian record (43 bytes, 59 with the authentication tag):

    offset size  field
    0      2     magic b"CF"
    2      1     protocol version (1)
    3      1     kind (Kind)
    4      1     sender vehicle id (0 = operator / ground tool)
    5      2     flags (u16; bit meanings in FLAG_*, the high byte carries a lifecycle state code)
    7      8     mission id (u64, `mission_id(...)`: vehicles flying different files never mix)
    15     8     sequence number (u64, strictly increasing per sender; never behind the
                 sender's wall clock in microseconds, so a restarted sender is not mistaken for
                 a replay and a receiver can tell how old a command is)
    23     8     t_s: the sender's mission time of the sample, seconds (for START: the start
                 epoch, Unix seconds)
    31     8     gamma: virtual time γ, seconds (f64)
    39     4     gamma_dot: γ̇, dimensionless (f32)
    43     16    optional tag: HMAC-SHA256 over bytes 0..42 with the mission's pre-shared key,
                 truncated to 16 bytes

With a key the tag is checked (constant time) before any other byte is interpreted. Anything
that is not exactly one well-formed record raises `ProtocolError`; `Receiver` turns that into a
counted drop, so malformed network input never crashes a process.

Replays: a `Receiver` refuses any sequence number not newer than the last one it accepted from
the same sender and kind. That memory dies with the receiver, so a freshly started agent would
accept a recorded command of the same mission; commands (START, ABORT) are therefore also
refused as "stale" unless their sequence number, read as the sender's wall clock, is within
`command_window_s` (default 30 s) of the receiver's wall clock. Vehicles and ground station
must keep their clocks within a few seconds of each other (GPS or NTP), which a shared START
epoch requires anyway.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import math
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from protocol.errors import ConfigError, ProtocolError

MAGIC = b"CF"
VERSION = 1
TAG_BYTES = 16
_BODY = struct.Struct("<2sBBBHQQddf")
BODY_BYTES = _BODY.size  # 43
TAGGED_BYTES = BODY_BYTES + TAG_BYTES  # 59
MIN_KEY_BYTES = 16
F32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]  # every decodable γ̇ encodes again
OPERATOR_ID = 0
COMMAND_WINDOW_S = 30.0  # a command whose sequence number is further from now is stale

WallClock = Callable[[], float]  # Unix seconds, `time.time` unless a test injects one

FLAG_INITIAL = 0x01  # the event every vehicle sends at t = 0
FLAG_ARRIVED = 0x02  # γ has reached t_f; the sender holds its final point
FLAG_HOLDING = 0x04  # the sender is holding (abort, failsafe, shutdown)
_STATE_SHIFT = 8


class Kind(enum.IntEnum):
    EVENT = 1  # event-triggered (γ, γ̇) transmission
    KEEPALIVE = 2  # low-rate (γ, γ̇) so a silent neighbour is known to be alive
    READY = 3  # hovering at the staging point, waiting for START
    STATUS = 4  # low-rate health and lifecycle state
    START = 5  # operator: start epoch in t_s
    ABORT = 6  # operator: hold, then land


STATE_KINDS = frozenset({Kind.EVENT, Kind.KEEPALIVE})
COMMAND_KINDS = frozenset({Kind.START, Kind.ABORT})


@dataclass(frozen=True, slots=True)
class Message:
    kind: Kind
    mission_id: int
    sender: int
    seq: int
    t_s: float
    gamma: float = 0.0
    gamma_dot: float = 0.0
    flags: int = 0

    @property
    def state_code(self) -> int:
        """The lifecycle state code a STATUS/READY message carries in the flags' high byte."""
        return (self.flags >> _STATE_SHIFT) & 0xFF


def with_state(flags: int, state_code: int) -> int:
    """Flags with `state_code` (0..255) put in the high byte."""
    return (flags & 0xFF) | ((state_code & 0xFF) << _STATE_SHIFT)


def mission_id(name: str, file_bytes: bytes) -> int:
    """The u64 that identifies a mission on the wire: a hash of its name and file contents."""
    digest = hashlib.sha256(name.encode() + b"\0" + file_bytes).digest()
    return int.from_bytes(digest[:8], "big")


def initial_seq(wall_s: WallClock = time.time) -> int:
    """Where a sender's sequence numbers start: wall clock in microseconds."""
    return int(wall_s() * 1e6)


class AuthenticationError(ProtocolError):
    """The record's tag does not match the key (or a tag is missing)."""


def _tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG_BYTES]


def _check_key(key: bytes | None) -> None:
    if key is not None and len(key) < MIN_KEY_BYTES:
        raise ProtocolError(f"authentication key has {len(key)} bytes; use at least 16")


def encode(message: Message, key: bytes | None = None) -> bytes:
    """The wire bytes of `message`, tagged when `key` is given. Out-of-range fields raise."""
    _check_key(key)
    values = (message.t_s, message.gamma, message.gamma_dot)
    if not all(math.isfinite(v) for v in values):
        raise ProtocolError(f"cannot encode non-finite numbers {values}")
    if abs(message.gamma_dot) > F32_MAX:
        raise ProtocolError(f"gamma_dot {message.gamma_dot} does not fit in 32 bits")
    try:
        kind = Kind(message.kind)
        body = _BODY.pack(
            MAGIC,
            VERSION,
            int(kind),
            message.sender,
            message.flags,
            message.mission_id,
            message.seq,
            message.t_s,
            message.gamma,
            message.gamma_dot,
        )
    except (struct.error, ValueError, OverflowError) as exc:
        raise ProtocolError(f"cannot encode {message}: {exc}") from None
    return body + _tag(key, body) if key is not None else body


def decode(data: bytes, key: bytes | None = None) -> Message:
    """One `Message` from exactly one record; anything else raises `ProtocolError`.

    With `key`, a record must carry a valid tag, checked before any field is read; without a
    key, a tagged record is refused (the receiver is misconfigured, not the sender).
    """
    _check_key(key)
    data = bytes(data)
    if key is not None:
        if len(data) == BODY_BYTES:
            raise AuthenticationError("record carries no authentication tag")
        if len(data) != TAGGED_BYTES:
            raise ProtocolError(f"expected {TAGGED_BYTES} bytes with tag, got {len(data)}")
        body, tag = data[:BODY_BYTES], data[BODY_BYTES:]
        if not hmac.compare_digest(tag, _tag(key, body)):
            raise AuthenticationError("bad authentication tag")
    else:
        if len(data) != BODY_BYTES:
            raise ProtocolError(f"expected {BODY_BYTES} bytes, got {len(data)}")
        body = data
    magic, version, kind, sender, flags, mid, seq, t_s, gamma, gamma_dot = _BODY.unpack(body)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}")
    if version != VERSION:
        raise ProtocolError(f"protocol version {version}, this build speaks {VERSION}")
    try:
        kind = Kind(kind)
    except ValueError:
        raise ProtocolError(f"unknown message kind {kind}") from None
    if not (math.isfinite(t_s) and math.isfinite(gamma) and math.isfinite(gamma_dot)):
        raise ProtocolError("non-finite number in message")
    return Message(kind, mid, sender, seq, t_s, gamma, gamma_dot, flags)


DROP_REASONS = ("bad_tag", "malformed", "replay", "stale", "wrong_mission", "non_neighbour")


class Receiver:
    """Decodes, authenticates and filters incoming records; counts every drop by reason.

    Per sender and kind it remembers the last sequence number and refuses anything not newer
    (replays and stale reordered samples). State messages (EVENT, KEEPALIVE) are accepted only
    from `neighbours` (the vehicle's in-neighbours N_i) when given; READY/STATUS from any
    vehicle of the mission; commands from anyone holding the key, and only while fresh: a
    command whose sequence number (the sender's wall clock, µs) is `command_window_s` or more
    away from `wall_s()` is dropped as "stale" (a recorded command replayed to a receiver that
    never saw the original).
    """

    def __init__(
        self,
        mission: int,
        *,
        key: bytes | None = None,
        neighbours: Iterable[int] | None = None,
        command_window_s: float = COMMAND_WINDOW_S,
        wall_s: WallClock = time.time,
    ) -> None:
        _check_key(key)
        if not command_window_s > 0:
            raise ValueError(f"command_window_s must be positive, got {command_window_s!r}")
        self.command_window_s = command_window_s
        self.wall_s = wall_s
        self.mission_id = mission
        self.key = key
        self.neighbours = None if neighbours is None else frozenset(neighbours)
        self.accepted = 0
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.last_error = ""
        self._last_seq: dict[tuple[int, Kind], int] = {}

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    def _drop(self, reason: str, why: str) -> None:
        self.drops[reason] += 1
        self.last_error = why

    def accept(self, data: bytes) -> Message | None:
        """The message if it passes every check, else None (and the drop is counted)."""
        try:
            message = decode(data, self.key)
        except ProtocolError as exc:
            reason = "bad_tag" if isinstance(exc, AuthenticationError) else "malformed"
            self._drop(reason, str(exc))
            return None
        if message.mission_id != self.mission_id:
            self._drop("wrong_mission", f"mission id {message.mission_id:016x}")
            return None
        if (
            message.kind in STATE_KINDS
            and self.neighbours is not None
            and message.sender not in self.neighbours
        ):
            self._drop("non_neighbour", f"state from vehicle {message.sender}")
            return None
        if message.kind in COMMAND_KINDS:
            age_s = self.wall_s() - message.seq / 1e6
            if not abs(age_s) < self.command_window_s:
                when = f"{age_s:.0f} s old" if age_s > 0 else f"{-age_s:.0f} s in the future"
                self._drop(
                    "stale",
                    f"{message.kind.name} from {message.sender} is {when} "
                    f"(window {self.command_window_s:g} s)",
                )
                return None
        stream = (message.sender, message.kind)
        last = self._last_seq.get(stream)
        if last is not None and message.seq <= last:
            self._drop("replay", f"seq {message.seq} from {message.sender} after {last}")
            return None
        self._last_seq[stream] = message.seq
        self.accepted += 1
        return message


class Sender:
    """Builds outgoing records for one sender: fills mission, sender id, next sequence number.

    The sequence number is the larger of the previous one plus one and the wall clock in
    microseconds, so it stays strictly increasing and never falls behind the clock (a long
    running agent's commands are not stale).
    """

    def __init__(
        self,
        mission: int,
        sender: int,
        *,
        key: bytes | None = None,
        wall_s: WallClock = time.time,
    ) -> None:
        _check_key(key)
        self.mission_id = mission
        self.sender = sender
        self.key = key
        self.wall_s = wall_s
        self.sent = 0
        self._seq = initial_seq(wall_s)

    def encode(
        self,
        kind: Kind,
        t_s: float,
        gamma: float = 0.0,
        gamma_dot: float = 0.0,
        flags: int = 0,
    ) -> bytes:
        self._seq = max(self._seq + 1, initial_seq(self.wall_s))
        data = encode(
            Message(kind, self.mission_id, self.sender, self._seq, t_s, gamma, gamma_dot, flags),
            self.key,
        )
        self.sent += 1
        return data


DEMO_KEY_DIR = Path(__file__).resolve().parents[1] / "configs" / "keys"  # the repo's demo keys


def _reachable_by_others(path: Path) -> bool:
    """Whether a user other than the owner may open `path`: the file is readable by group or
    others and no directory above it shuts group and others out (no search permission)."""
    if not path.stat().st_mode & 0o044:
        return False
    return all(d.stat().st_mode & 0o011 for d in path.resolve().parents)


def load_key(path: str) -> bytes:
    """A pre-shared key from a file holding it as hex (at least 32 hex digits); lines starting
    with `#` are comments.

    A key file other users can read is refused ("chmod 600 FILE"), unless it is one of the
    repository's demo keys (`configs/keys/`, never for flight), which only warns on stderr.
    A file inside a directory closed to group and others counts as private whatever its mode.
    """
    p = Path(path)
    try:
        lines = p.read_text(encoding="ascii").splitlines()
        exposed = _reachable_by_others(p)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read key file ({exc})") from None
    if exposed:
        if p.resolve().parent != DEMO_KEY_DIR:
            raise ConfigError(f"{path}: key file is readable by other users; run: chmod 600 {path}")
        logging.getLogger("cpf").warning(  # on the terminal: `cpf: warning: ...`
            f"warning: {path}: demo key readable by other users; simulator use only"
        )
    text = "".join(line.strip() for line in lines if not line.lstrip().startswith("#"))
    if not text:
        raise ConfigError(f"{path}: key file holds no key, only comments or blank lines")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ConfigError(f"{path}: key file must hold the key as hex digits") from None
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(f"{path}: key has {len(key)} bytes; use at least 16 (32 hex digits)")
    return key


def mission_id_of_file(path: str | Path) -> tuple[str, int]:
    """(name, mission id) of a mission file, from its `[mission] name` and its bytes."""
    import tomllib

    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read mission file ({exc.strerror})") from None
    try:
        name = tomllib.loads(raw.decode("utf-8"))["mission"]["name"]
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    except (KeyError, TypeError):
        raise ConfigError(f"{p}: mission.name: missing") from None
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{p}: mission.name: must be a non-empty string")
    return name, mission_id(name, raw)
