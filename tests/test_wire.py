"""The wire codec: round trips, every malformed case, fuzzing, authentication, replay, filters."""

from __future__ import annotations

import hashlib
import hmac
import shutil
import struct
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from protocol import Kind, Message, ProtocolError, Receiver, Sender, wire
from protocol import keys as keyexpr
from protocol.wire import BODY_BYTES, TAGGED_BYTES, load_key, mission_id, with_state

KEY = bytes(range(32))
MID = mission_id("paper", b"[mission]\nname = 'paper'\n")


def _msg(**kw) -> Message:
    base = dict(
        kind=Kind.EVENT, mission_id=MID, sender=2, seq=7, t_s=3.25, gamma=3.1, gamma_dot=1.25
    )
    base.update(kw)
    return Message(**base)


def test_sizes_are_fixed_and_well_under_64_bytes():
    assert len(protocol.encode(_msg())) == BODY_BYTES < 48
    assert len(protocol.encode(_msg(), KEY)) == TAGGED_BYTES < 64


@pytest.mark.parametrize("kind", list(Kind))
@pytest.mark.parametrize("key", [None, KEY])
def test_round_trip_every_kind(kind, key):
    message = _msg(kind=kind, flags=with_state(0x03, 9), seq=2**63 + 5)
    back = protocol.decode(protocol.encode(message, key), key)
    assert back == message
    assert back.state_code == 9


def test_gamma_dot_travels_as_float32():
    back = protocol.decode(protocol.encode(_msg(gamma_dot=1.1)))
    assert back.gamma_dot == pytest.approx(1.1, abs=1e-7)
    assert back.gamma_dot == struct.unpack("<f", struct.pack("<f", 1.1))[0]


def _body(**over) -> bytes:
    fields = dict(
        magic=b"CF", version=1, kind=1, sender=2, flags=0, mid=MID, seq=1, t=0.0, g=0.0, gd=1.0
    )
    fields.update(over)
    return struct.pack("<2sBBBHQQddf", *fields.values())


@pytest.mark.parametrize(
    "data, words",
    [
        (b"", "expected 43 bytes"),
        (_body()[:-1], "expected 43 bytes"),
        (_body() + b"\0", "expected 43 bytes"),
        (_body(magic=b"XX"), "bad magic"),
        (_body(version=2), "protocol version 2"),
        (_body(kind=0), "unknown message kind 0"),
        (_body(kind=99), "unknown message kind 99"),
        (_body(t=float("nan")), "non-finite"),
        (_body(g=float("inf")), "non-finite"),
        (_body(gd=float("-inf")), "non-finite"),
        (_body() + bytes(16), "expected 43 bytes"),
    ],
)
def test_malformed_records_raise_protocol_error(data, words):
    with pytest.raises(ProtocolError, match=words):
        protocol.decode(data)


def test_tag_is_checked_and_required():
    tagged = protocol.encode(_msg(), KEY)
    with pytest.raises(ProtocolError, match="bad authentication tag"):
        protocol.decode(tagged, b"another key 16 bytes")
    with pytest.raises(ProtocolError, match="no authentication tag"):
        protocol.decode(protocol.encode(_msg()), KEY)
    with pytest.raises(ProtocolError, match="expected 59 bytes with tag"):
        protocol.decode(tagged[:-1], KEY)
    for i in range(TAGGED_BYTES):
        flipped = bytearray(tagged)
        flipped[i] ^= 0x40
        with pytest.raises(ProtocolError, match="tag"):
            protocol.decode(bytes(flipped), KEY)


def test_short_keys_and_unencodable_messages_are_refused():
    with pytest.raises(ProtocolError, match="at least 16"):
        protocol.encode(_msg(), b"short")
    with pytest.raises(ProtocolError, match="non-finite"):
        protocol.encode(_msg(gamma=float("nan")))
    with pytest.raises(ProtocolError, match="cannot encode"):
        protocol.encode(_msg(sender=300))
    with pytest.raises(ProtocolError, match="cannot encode"):
        protocol.encode(_msg(seq=-1))


@settings(max_examples=400, derandomize=True)
@given(data=st.binary(max_size=80), keyed=st.booleans())
def test_fuzzed_bytes_raise_only_protocol_error(data, keyed):
    try:
        protocol.decode(data, KEY if keyed else None)
    except ProtocolError:
        pass


@settings(max_examples=300, derandomize=True)
@given(position=st.integers(0, BODY_BYTES - 1), value=st.integers(0, 255))
def test_mutated_valid_records_decode_or_raise_protocol_error(position, value):
    data = bytearray(protocol.encode(_msg()))
    data[position] = value
    try:
        message = protocol.decode(bytes(data))
    except ProtocolError:
        return
    assert isinstance(message.kind, Kind)


_FIELD_AT = {"t_s": (23, "<Q"), "gamma": (31, "<Q"), "gamma_dot": (39, "<I")}


@st.composite
def _mutated_records(draw):
    """A valid record (tagged or not, any kind, any float bit pattern) with some damage done
    to it, and the key to decode it with. A body damaged under a tag is sometimes re-signed, so
    the damage reaches the field checks behind the tag check."""
    keyed = draw(st.booleans())
    message = Message(
        kind=draw(st.sampled_from(list(Kind))),
        mission_id=draw(st.integers(0, 2**64 - 1)),
        sender=draw(st.integers(0, 255)),
        seq=draw(st.integers(0, 2**64 - 1)),
        t_s=draw(st.floats(allow_nan=False, allow_infinity=False)),
        gamma=draw(st.floats(allow_nan=False, allow_infinity=False)),
        gamma_dot=draw(st.floats(width=32, allow_nan=False, allow_infinity=False)),
        flags=draw(st.integers(0, 2**16 - 1)),
    )
    key = KEY if keyed else None
    data = bytearray(protocol.encode(message, key))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "kind", "float", "truncate", "extend", "magic"]))
        if op == "flip" and data:
            at = draw(st.integers(0, len(data) - 1))
            data[at] ^= draw(st.integers(1, 255))
        elif op == "kind" and len(data) > 3:
            data[3] = draw(st.integers(0, 255))
        elif op == "float" and len(data) >= BODY_BYTES:
            at, fmt = _FIELD_AT[draw(st.sampled_from(sorted(_FIELD_AT)))]
            bits = 64 if fmt == "<Q" else 32
            special = draw(st.sampled_from(["nan", "inf", "-inf", "any"]))
            if special == "any":
                raw = struct.pack(fmt, draw(st.integers(0, 2**bits - 1)))
            else:
                raw = struct.pack("<d" if bits == 64 else "<f", float(special))
            data[at : at + len(raw)] = raw
        elif op == "truncate":
            del data[draw(st.integers(0, len(data))) :]
        elif op == "extend":
            data += draw(st.binary(min_size=1, max_size=20))
        elif op == "magic" and len(data) > 2:
            data[draw(st.integers(0, 2))] = draw(st.integers(0, 255))
    if keyed and len(data) >= BODY_BYTES and draw(st.booleans()):
        body = bytes(data[:BODY_BYTES])  # a sender holding the key wrote this damage
        data = bytearray(body + hmac.new(KEY, body, hashlib.sha256).digest()[:16])
    return bytes(data), key


@settings(max_examples=600, derandomize=True)
@given(record=_mutated_records())
def test_damaged_valid_records_raise_only_protocol_error_or_round_trip(record):
    data, key = record
    try:
        message = protocol.decode(data, key)
    except ProtocolError:
        pass
    else:
        assert protocol.encode(message, key) == data  # nothing decoded that was not sent
        assert protocol.decode(protocol.encode(message, key), key) == message
    for rx_key in (None, KEY):  # a receiver never raises: it accepts or counts one drop
        rx = Receiver(MID, key=rx_key)
        assert (rx.accept(data) is None) == (rx.dropped == 1)


@settings(max_examples=200, derandomize=True)
@given(record=_mutated_records())
def test_damaged_records_reach_the_field_checks(record):
    """The strategy is not vacuous: damage behind a valid tag is caught by the field checks."""
    data, key = record
    if key is None or len(data) != TAGGED_BYTES:
        return
    try:
        protocol.decode(data, key)
    except wire.AuthenticationError:
        return
    except ProtocolError as exc:
        assert any(w in str(exc) for w in ("magic", "version", "kind", "non-finite")), exc


def test_receiver_counts_each_drop_reason_and_never_raises():
    other = Sender(mission_id("other", b""), 2, key=KEY)
    sender = Sender(MID, 2, key=KEY)
    stranger = Sender(MID, 5, key=KEY)
    rx = Receiver(MID, key=KEY, neighbours={2, 3})

    first = sender.encode(Kind.EVENT, 0.0, 0.0, 1.0)
    assert rx.accept(first) is not None
    assert rx.accept(first) is None  # replayed
    assert rx.accept(sender.encode(Kind.EVENT, 0.5, 0.5, 1.0)).t_s == 0.5
    assert rx.accept(b"garbage") is None
    assert rx.accept(protocol.encode(_msg(seq=10**18))) is None  # untagged: bad tag
    assert rx.accept(other.encode(Kind.EVENT, 0.0)) is None
    assert rx.accept(stranger.encode(Kind.EVENT, 0.0)) is None
    assert rx.accept(stranger.encode(Kind.READY, 0.0)) is not None  # READY from anyone

    assert rx.accepted == 3
    assert rx.drops == {
        "bad_tag": 1,
        "malformed": 1,
        "replay": 1,
        "stale": 0,
        "wrong_mission": 1,
        "non_neighbour": 1,
    }
    assert rx.dropped == 5


def test_receiver_rejects_older_sequence_but_tracks_kinds_apart():
    rx = Receiver(MID)
    newer = protocol.encode(_msg(seq=20))
    older = protocol.encode(_msg(seq=19))
    status = protocol.encode(_msg(kind=Kind.STATUS, seq=5))
    assert rx.accept(newer) is not None
    assert rx.accept(older) is None
    assert rx.accept(status) is not None
    assert rx.drops["replay"] == 1


class FakeWall:
    """An injected wall clock (Unix seconds) that moves only when told."""

    def __init__(self, t_s: float = 1.8e9) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def test_restarted_sender_is_not_taken_for_a_replay():
    wall = FakeWall()
    rx = Receiver(MID, wall_s=wall)
    first = Sender(MID, 2, wall_s=wall)
    for t_s in (0.0, 0.02, 0.04):
        assert rx.accept(first.encode(Kind.EVENT, t_s)) is not None
    wall.t_s += 0.5  # the sender process is restarted half a second later
    assert rx.accept(Sender(MID, 2, wall_s=wall).encode(Kind.EVENT, 0.0)) is not None
    assert rx.dropped == 0


def test_a_fresh_receiver_refuses_recorded_commands_as_stale():
    wall = FakeWall()
    operator = Sender(MID, 0, key=KEY, wall_s=wall)
    recorded = [operator.encode(Kind.ABORT, wall.t_s), operator.encode(Kind.START, wall.t_s)]
    wall.t_s += 31.0  # an agent started after the window
    rx = Receiver(MID, key=KEY, wall_s=wall)
    assert [rx.accept(r) for r in recorded] == [None, None]
    assert rx.drops["stale"] == 2 and rx.last_error == "START from 0 is 31 s old (window 30 s)"
    assert rx.accept(operator.encode(Kind.ABORT, wall.t_s)).kind is Kind.ABORT  # a new one is
    # fine, and so is a recording inside a window the user chose
    assert Receiver(MID, key=KEY, command_window_s=60.0, wall_s=wall).accept(recorded[0])


def test_commands_from_a_clock_far_ahead_are_stale_and_state_has_no_window():
    wall = FakeWall()
    ahead = Sender(MID, 0, key=KEY, wall_s=FakeWall(wall.t_s + 40.0))
    rx = Receiver(MID, key=KEY, wall_s=wall)
    assert rx.accept(ahead.encode(Kind.START, wall.t_s)) is None
    assert rx.drops["stale"] == 1 and "40 s in the future" in rx.last_error
    assert rx.accept(ahead.encode(Kind.EVENT, 1.0)) is not None


def test_a_long_running_sender_keeps_its_sequence_at_the_wall_clock():
    wall = FakeWall()
    agent = Sender(MID, 3, key=KEY, wall_s=wall)
    rx = Receiver(MID, key=KEY, wall_s=wall)
    for _ in range(3):
        assert rx.accept(agent.encode(Kind.EVENT, 0.0)) is not None
    wall.t_s += 600.0  # ten minutes of flight later it publishes the auto START
    assert rx.accept(agent.encode(Kind.START, wall.t_s + 4.0)).kind is Kind.START
    wall.t_s -= 5.0  # the clock steps back: sequence numbers still only grow
    assert rx.accept(agent.encode(Kind.START, wall.t_s + 4.0)) is not None


def test_mission_id_depends_on_name_and_contents():
    assert mission_id("a", b"x") != mission_id("a", b"y")
    assert mission_id("a", b"x") != mission_id("b", b"x")
    assert 0 <= mission_id("a", b"x") < 2**64


def test_key_expressions():
    assert keyexpr.state(0xAB, 3) == "cpf/00000000000000ab/3/state"
    assert keyexpr.status(0xAB, 3).endswith("/3/status")
    assert keyexpr.cmd(0xAB) == "cpf/00000000000000ab/cmd"
    assert keyexpr.alive(0xAB, 3).endswith("/3/alive")
    assert keyexpr.vehicle_of(keyexpr.alive(0xAB, 12)) == 12
    assert keyexpr.vehicle_of(keyexpr.cmd(0xAB)) is None


def test_key_files(tmp_path):
    good = tmp_path / "good.key"
    good.write_text(f"# mission key of the paper fleet\n\n{KEY.hex()}\n  # rotated weekly\n")
    assert load_key(str(good)) == KEY
    short = tmp_path / "short.key"
    short.write_text("abcd")
    with pytest.raises(protocol.ConfigError, match="short.key: key has 2 bytes"):
        load_key(str(short))
    bad = tmp_path / "bad.key"
    bad.write_text("not hex")
    with pytest.raises(protocol.ConfigError, match="bad.key: key file must hold"):
        load_key(str(bad))
    only_comments = tmp_path / "empty.key"
    only_comments.write_text("# the key goes here\n")
    with pytest.raises(protocol.ConfigError, match="empty.key: key file holds no key"):
        load_key(str(only_comments))
    with pytest.raises(protocol.ConfigError, match="missing.key: cannot read"):
        load_key(str(tmp_path / "missing.key"))


@pytest.fixture
def open_dir():
    """A directory every user may enter (pytest's own tmp_path sits in a private one)."""
    path = Path(tempfile.mkdtemp(prefix="cpf-open-"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path)


def test_key_files_other_users_can_read_are_refused(open_dir):
    key = open_dir / "mission.key"
    key.write_text(KEY.hex())
    key.chmod(0o644)
    with pytest.raises(protocol.ConfigError) as info:
        load_key(str(key))
    assert str(info.value) == (f"{key}: key file is readable by other users; run: chmod 600 {key}")
    key.chmod(0o640)
    with pytest.raises(protocol.ConfigError, match="chmod 600"):
        load_key(str(key))
    key.chmod(0o600)
    assert load_key(str(key)) == KEY
    inner = open_dir / "private"
    inner.mkdir(mode=0o700)
    (inner / "k.key").write_text(KEY.hex())
    (inner / "k.key").chmod(0o644)
    assert load_key(str(inner / "k.key")) == KEY  # nobody else can reach it


def test_the_demo_key_says_what_it_is_and_only_warns(caplog):
    demo = Path(__file__).parents[1] / "configs" / "keys" / "DEMO-INSECURE-sim-only.key"
    assert "INSECURE" in demo.read_text().splitlines()[0]
    assert len(load_key(str(demo))) == 32
    exposed = bool(demo.stat().st_mode & 0o044) and all(
        d.stat().st_mode & 0o011 for d in demo.resolve().parents
    )
    warned = [r for r in caplog.records if "simulator use only" in r.getMessage()]
    assert bool(warned) == exposed  # a warning of the `cpf` logger: stderr on the terminal
    assert all(r.levelname == "WARNING" and r.name == "cpf" for r in warned)
    assert sorted(p.name for p in demo.parent.iterdir()) == [demo.name]
