"""The bus adapters: in-memory semantics, and real Zenoh sessions on loopback."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
from agent_util import wait_for

from agent.netutil import free_tcp_port
from agent.runtime.bus import (
    COMMAND_QUEUE,
    MemoryNetwork,
    TlsFiles,
    ZenohBus,
    ZenohSettings,
    endpoints,
    key_matches,
    open_session,
)
from protocol import ConfigError, Kind, Message, Receiver, Sender
from protocol import keys as keyexpr
from protocol.wire import mission_id

MID = mission_id("bus-test", b"")
KEY = bytes(range(16, 48))


def test_key_matching_follows_zenoh_wildcards():
    assert key_matches("cpf/m/*/state", "cpf/m/3/state")
    assert not key_matches("cpf/m/*/state", "cpf/m/3/status")
    assert not key_matches("cpf/m/*/state", "cpf/m/3/x/state")
    assert key_matches("cpf/**", "cpf/m/3/state")
    assert key_matches("cpf/m/**/state", "cpf/m/state")
    assert not key_matches("cpf/m/cmd", "cpf/n/cmd")


async def test_memory_bus_delivers_on_the_loop_and_keeps_the_latest_per_key():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    got: list[tuple[str, bytes, int]] = []
    b.subscribe("cpf/m/*/state", lambda k, p: got.append((k, p, threading.get_ident())))
    for i in range(5):
        a.publish("cpf/m/1/state", bytes([i]))
    a.publish("cpf/m/2/state", b"\x09")
    a.publish("cpf/m/cmd", b"ignored")
    assert got == []  # nothing is delivered inside publish()
    await wait_for(lambda: len(got) == 2)
    assert [(k, p) for k, p, _ in got] == [("cpf/m/1/state", b"\x04"), ("cpf/m/2/state", b"\x09")]
    assert {t for *_, t in got} == {threading.get_ident()}
    assert b.superseded == 4


async def test_memory_bus_delivers_every_command_in_order_abort_before_start():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    got: list[Kind] = []
    rx = Receiver(MID, key=KEY)
    b.subscribe(keyexpr.cmd(MID), lambda k, p: got.append(rx.accept(p).kind))
    op = Sender(MID, 0, key=KEY)
    a.publish(keyexpr.cmd(MID), op.encode(Kind.ABORT, 0.0))  # one loop turn: ABORT, START
    a.publish(keyexpr.cmd(MID), op.encode(Kind.START, 100.0))
    await wait_for(lambda: len(got) == 2)
    assert got == [Kind.ABORT, Kind.START]
    assert b.superseded == 0 and b.overflowed == 0


async def test_memory_bus_bounds_the_command_queue_and_counts_the_overflow():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    got: list[bytes] = []
    b.subscribe(keyexpr.cmd(MID), lambda k, p: got.append(p))
    for i in range(COMMAND_QUEUE + 3):
        a.publish(keyexpr.cmd(MID), i.to_bytes(2, "little"))
    await wait_for(lambda: len(got) == COMMAND_QUEUE)
    assert got[0] == bytes(2) and b.overflowed == 3
    a.publish(keyexpr.cmd(MID), b"next")  # the queue drained: the next copy gets through
    await wait_for(lambda: got[-1] == b"next")


async def test_deferred_samples_wait_for_the_tick_and_commands_still_wake_the_loop():
    """While a control loop ticks (`defer(True)`), a state sample wakes nobody: it waits,
    superseded by newer ones as ever, for `deliver()`; a command is delivered at once and
    takes what waits with it; `defer(False)` delivers what still waits."""
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    got: list[tuple[str, bytes]] = []
    b.subscribe("cpf/m/*/state", lambda k, p: got.append((k, p)))
    b.subscribe(keyexpr.cmd(MID), lambda k, p: got.append((k, p)))
    b.defer(True)
    for i in range(3):
        a.publish("cpf/m/1/state", bytes([i]))
    for _ in range(5):
        await asyncio.sleep(0)
    assert got == []  # five turns of the loop: nothing delivered
    b.deliver()  # the tick
    assert got == [("cpf/m/1/state", b"\x02")] and b.superseded == 2
    a.publish("cpf/m/2/state", b"\x07")
    a.publish(keyexpr.cmd(MID), b"abort")
    await wait_for(lambda: len(got) == 2)
    assert got[1] == (keyexpr.cmd(MID), b"abort")
    # (the state sample waited in another subscription's queue: still waiting)
    for _ in range(5):
        await asyncio.sleep(0)
    assert len(got) == 2
    b.defer(False)  # the loop stopped ticking: what waits is delivered without a tick
    await wait_for(lambda: len(got) == 3)
    assert got[2] == ("cpf/m/2/state", b"\x07")
    a.publish("cpf/m/1/state", b"\x05")  # and new samples wake the loop again
    await wait_for(lambda: len(got) == 4)


async def test_deferred_samples_are_delivered_in_the_order_they_began_to_wait():
    """The order the wake-ups they replace would have run in: an in-process run must not
    depend on where its objects sit in memory (a set's order did, and a fault test's outcome
    with it)."""
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    got: list[str] = []
    keys = [f"cpf/m/{j}/state" for j in range(12)]
    for key in keys:
        b.subscribe(key, lambda k, p: got.append(k))
    b.defer(True)
    order = [keys[j] for j in (7, 2, 11, 0, 5, 9, 1, 10, 3, 8, 6, 4)]
    for key in order:
        a.publish(key, b"x")
    a.publish(order[0], b"y")  # a newer sample keeps its subscription's place
    b.deliver()
    assert got == order


async def test_memory_bus_liveliness_history_and_loss():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    a.declare_alive("cpf/m/1/alive")
    seen: dict[str, bool] = {}
    b.watch_alive("cpf/m/*/alive", lambda k, alive: seen.__setitem__(k, alive))
    await wait_for(lambda: seen.get("cpf/m/1/alive") is True)
    a.close()
    await wait_for(lambda: seen.get("cpf/m/1/alive") is False)


def test_bad_endpoints_and_unopenable_sessions_say_what_to_fix():
    with pytest.raises(ConfigError, match="must look like tcp/127.0.0.1:7447"):
        endpoints(["127.0.0.1:7447"])
    assert endpoints(["tcp/127.0.0.1:7447"]) == ("tcp/127.0.0.1:7447",)
    with pytest.raises(ConfigError, match="cannot open a Zenoh peer session"):
        open_session(ZenohSettings(listen=("tcp/203.0.113.1:1",)))


@pytest.fixture
async def zenoh_pair():
    port = free_tcp_port()
    listen = ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{port}",))
    connect = ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))
    a = ZenohBus(listen)
    b = ZenohBus(connect)
    yield a, b
    b.close()
    a.close()


@pytest.mark.integration
async def test_zenoh_sessions_exchange_state_and_count_malformed(zenoh_pair):
    a, b = zenoh_pair
    rx = Receiver(MID, key=KEY, neighbours={1})
    accepted = []
    threads = set()

    def on_state(key: str, payload: bytes) -> None:
        threads.add(threading.get_ident())
        message = rx.accept(payload)
        if message is not None:
            accepted.append((keyexpr.vehicle_of(key), message))

    b.subscribe(keyexpr.all_states(MID), on_state)
    tx = Sender(MID, 1, key=KEY)
    stranger = Sender(MID, 4, key=KEY)
    # Declarations take a moment to propagate: publish until the first sample arrives.
    t_s = 0.0
    while not accepted:
        a.publish(keyexpr.state(MID, 1), tx.encode(Kind.EVENT, t_s, t_s, 1.0))
        t_s += 0.1
        await asyncio.sleep(0.05)
        assert t_s < 50, "no sample crossed the Zenoh link"
    before = len(accepted)
    for payload in (b"\x00" * 7, b"CF" + bytes(57), stranger.encode(Kind.EVENT, 0.0)):
        key = keyexpr.state(MID, 4) if payload[:2] == b"CF" else keyexpr.state(MID, 1)
        a.publish(key, payload)
        await asyncio.sleep(0.05)
    a.publish(keyexpr.state(MID, 1), tx.encode(Kind.EVENT, 9.0, 9.0, 1.25))
    await wait_for(lambda: len(accepted) == before + 1 and rx.dropped == 3)
    vehicle, last = accepted[-1]
    assert vehicle == 1 and last.t_s == 9.0 and last.gamma_dot == 1.25
    assert rx.drops["malformed"] == 1
    assert rx.drops["bad_tag"] == 1
    assert rx.drops["non_neighbour"] == 1
    assert threads == {threading.get_ident()}  # delivered on the loop, not a Zenoh thread


@pytest.mark.integration
async def test_zenoh_delivers_back_to_back_commands_without_coalescing(zenoh_pair):
    a, b = zenoh_pair
    rx = Receiver(MID, key=KEY)
    got: list[Message] = []
    b.subscribe(keyexpr.cmd(MID), lambda k, p: got.append(rx.accept(p)))
    op = Sender(MID, 0, key=KEY)
    while not got:  # declarations take a moment to propagate
        a.publish(keyexpr.cmd(MID), op.encode(Kind.START, 1.0))
        await asyncio.sleep(0.05)
        assert op.sent < 1000, "no command crossed the Zenoh link"
    await asyncio.sleep(0.2)
    got.clear()
    burst = [Kind.ABORT, Kind.START] * 20  # published within one turn of the loop
    for kind in burst:
        a.publish(keyexpr.cmd(MID), op.encode(kind, 2.0))
    await wait_for(lambda: len(got) == len(burst))
    assert [m.kind for m in got] == burst
    assert b.superseded == 0 and b.overflowed == 0


@pytest.mark.integration
async def test_zenoh_sends_state_at_once_and_status_batched_behind_it(zenoh_pair):
    """What crosses the link: events express, STATUS batched at a lower priority (the module
    docstring: express STATUS to every vehicle overflowed a link's queue at 40 vehicles)."""
    import zenoh

    a, b = zenoh_pair
    seen: dict[str, tuple[bool, object, object]] = {}

    def note(sample) -> None:  # Zenoh thread: what the sample carried on the wire
        seen[str(sample.key_expr)] = (sample.express, sample.priority, sample.congestion_control)

    subscriber = b.session.declare_subscriber(f"{keyexpr.ROOT}/**", note)
    tx = Sender(MID, 1, key=KEY)
    state, status = keyexpr.state(MID, 1), keyexpr.status(MID, 1)
    try:
        while len(seen) < 2:  # declarations take a moment to propagate
            a.publish(state, tx.encode(Kind.EVENT, 0.0))
            a.publish(status, tx.encode(Kind.STATUS, 0.0))
            await asyncio.sleep(0.05)
            assert tx.sent < 2000, "nothing crossed the Zenoh link"
    finally:
        subscriber.undeclare()
    drop = zenoh.CongestionControl.DROP
    assert seen[state] == (True, zenoh.Priority.DATA, drop)
    assert seen[status] == (False, zenoh.Priority.DATA_LOW, drop)


@pytest.mark.integration
async def test_zenoh_defers_state_samples_to_the_tick(zenoh_pair):
    a, b = zenoh_pair
    got: list[tuple[bytes, int]] = []
    b.subscribe("cpf/m/*/state", lambda k, p: got.append((p, threading.get_ident())))
    while not got:  # declarations take a moment to propagate
        a.publish("cpf/m/1/state", b"link")
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.2)
    got.clear()
    b.defer(True)
    a.publish("cpf/m/1/state", b"first")
    for _ in range(20):  # a second of loop turns without a tick: not delivered
        await asyncio.sleep(0.05)
        assert got == []
    await wait_for(lambda: (b.deliver(), got)[1])  # by the tick,
    assert got == [(b"first", threading.get_ident())]  # on the loop's thread
    a.publish("cpf/m/1/state", b"second")
    await asyncio.sleep(0.5)
    assert len(got) == 1
    b.defer(False)
    await wait_for(lambda: len(got) == 2)
    assert got[1][0] == b"second"


@pytest.mark.integration
async def test_zenoh_liveliness_is_seen_and_its_loss_too(zenoh_pair):
    a, b = zenoh_pair
    seen: dict[str, bool] = {}
    b.watch_alive(keyexpr.all_alive(MID), lambda k, alive: seen.__setitem__(k, alive))
    a.declare_alive(keyexpr.alive(MID, 3))
    await wait_for(lambda: seen.get(keyexpr.alive(MID, 3)) is True)
    a.close()
    await wait_for(lambda: seen.get(keyexpr.alive(MID, 3)) is False)


def _certificates(tmp: Path) -> TlsFiles:
    """A throw-away CA and one node certificate for localhost, made with the openssl CLI."""

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=tmp, check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=cpf-test-ca")  # fmt: skip
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr",
        "-subj", "/CN=localhost")  # fmt: skip
    (tmp / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "node.pem", "-days", "2", "-extfile", "ext.cnf")  # fmt: skip
    return TlsFiles(str(tmp / "ca.pem"), str(tmp / "node.pem"), str(tmp / "node.key"))


@pytest.mark.integration
@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="needs the openssl CLI for certificates"
)
async def test_zenoh_over_mutual_tls(tmp_path):
    tls = _certificates(tmp_path)
    port = free_tcp_port()
    a = ZenohBus(ZenohSettings(listen=(f"tls/localhost:{port}",), tls=tls))
    b = ZenohBus(ZenohSettings(connect=(f"tls/localhost:{port}",), tls=tls))
    try:
        got: list[bytes] = []
        b.subscribe("cpf/tls/**", lambda k, p: got.append(p))
        for _ in range(250):
            a.publish("cpf/tls/1/state", b"over tls")
            await asyncio.sleep(0.02)
            if got:
                break
        assert got and got[0] == b"over tls"
        link = b.session.info.links()[0]
        assert link.dst.startswith("tls/")
    finally:
        b.close()
        a.close()
