"""Flood resistance over a real `cpf router`: a hostile client floods junk (and replays of a
captured genuine record) on the mission's state, status and command keys and on 500 made-up
keys, while an agent's intake (`ZenohBus` + `Inbox`, exactly as `cpf agent` wires them) keeps
working: a genuine ABORT sent in the middle of the flood is taken, genuine state still gets
through, every junk record is refused before it is queued (none reaches the loop's receivers),
and the refusals are counted and reported at a bounded rate. Timings are for
`scripts/bench-flood`; this test asserts behaviour only."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest
from agent_util import wait_for

from agent.fleet import Processes, start_router
from agent.runtime.bus import ZenohSettings, open_bus
from agent.runtime.clock import WallClock
from agent.runtime.config import FlightTuning
from agent.runtime.events import EventLog, read_events
from agent.runtime.intake import Inbox
from agent.runtime.start import StartNegotiation
from protocol import keys
from protocol.mission import load_mission
from protocol.wire import OPERATOR_ID, Kind, Sender

ROOT = Path(__file__).resolve().parents[1]
PAIR = ROOT / "tests" / "missions" / "pair.toml"
KEY = bytes.fromhex("5a" * 32)


@pytest.mark.integration
async def test_a_genuine_abort_is_taken_in_the_middle_of_a_junk_flood(tmp_path):
    mission = load_mission(PAIR)
    mid = mission.mission_id
    procs = Processes(tmp_path)
    buses = []
    events = EventLog(tmp_path / "events-2.jsonl", 2, echo=False, clock=WallClock())
    try:
        _, router = await start_router(procs)
        settings = ZenohSettings(mode="client", connect=(router,))
        agent_bus, peer_bus = await open_bus(settings), await open_bus(settings)
        buses += [agent_bus, peer_bus]
        start = StartNegotiation(2, mission.ids, FlightTuning(), 0.02)
        inbox = Inbox(mid, 2, mission.in_neighbours(2), start, WallClock(), events, key=KEY)
        inbox.subscribe(agent_bus)
        peer, operator = Sender(mid, 1, key=KEY), Sender(mid, OPERATOR_ID, key=KEY)

        t_s = 0.0
        while 1 not in start.peer_phase:  # declarations take a moment to reach the router
            peer_bus.publish(keys.status(mid, 1), peer.encode(Kind.READY, -1.0))
            await asyncio.sleep(0.05)
            t_s += 0.05
            assert t_s < 20, "no status crossed the router"

        flooder = procs.start("flooder", [
            sys.executable, str(ROOT / "scripts" / "flooder.py"), "--connect", router,
            "--mission-id", keys.mission_segment(mid), "--vehicles", "1,2", "--rate", "20000",
            "--seconds", "4", "--replay-key-hex", KEY.hex(),
        ])  # fmt: skip
        await wait_for(lambda: inbox.admissions["state"].drops["tag"] > 100, timeout_s=20)
        before = inbox.rx_messages
        for k in range(5):  # genuine state keeps flowing through the flood
            peer_bus.publish(keys.state(mid, 1), peer.encode(Kind.EVENT, 1.0 + k, 1.0 + k, 1.0))
            await asyncio.sleep(0.05)
        peer_bus.publish(keys.cmd(mid), operator.encode(Kind.ABORT, 0.0))
        await wait_for(lambda: inbox.abort_request is not None, timeout_s=10)
        assert flooder.proc.poll() is None, "the ABORT went through after the flood, not in it"
        await wait_for(lambda: inbox.rx_messages > before, timeout_s=5)
        await asyncio.to_thread(flooder.proc.wait, 30)
        published = json.loads(flooder.log_path.read_text().strip().splitlines()[-1])
    finally:
        for bus in buses:
            await bus.aclose()
        procs.stop_all()
        events.close()

    assert inbox.abort_request == "ABORT from operator"
    assert published["published"] >= 40_000
    admitted = {c: a.drops for c, a in inbox.admissions.items()}
    for channel in ("state", "status", "cmd"):
        assert admitted[channel]["tag"] > 0, admitted  # junk refused on every channel
    assert admitted["state"]["replay"] > 0  # the captured genuine record, replayed
    assert admitted["cmd"]["overflow"] == 0  # junk never entered the command queue
    assert admitted["state"]["keys"] == 0  # the 500 made-up keys never reached us at all
    # Nothing refused by the cheap checks was queued: the loop's receivers saw no junk.
    assert inbox.state_rx.drops["bad_tag"] == inbox.cmd_rx.drops["bad_tag"] == 0
    assert inbox.status_rx.drops["bad_tag"] == 0
    reports = [e for e in read_events(tmp_path / "events-2.jsonl") if e["event"] == "bus_dropped"]
    assert reports and all(r["count"] > 0 for r in reports)
    per_reason: dict[tuple[str, str], int] = {}
    for r in reports:
        per_reason[r["channel"], r["reason"]] = per_reason.get((r["channel"], r["reason"]), 0) + 1
    assert max(per_reason.values()) <= 10  # about one line a second per reason, not per record
    total_reported = sum(r["count"] for r in reports if (r["channel"], r["reason"]) ==
                         ("state", "tag"))  # fmt: skip
    assert total_reported <= admitted["state"]["tag"]


def test_admission_refuses_junk_replays_and_floods_and_reports_once_a_second():
    from agent.runtime.admit import BURST, Admission

    mid = load_mission(PAIR).mission_id
    now = [100.0]
    reports: list[tuple[str, dict]] = []
    gate = Admission(mid, KEY, report=lambda e, f: reports.append((e, f)), channel="state",
                     monotonic=lambda: now[0])  # fmt: skip
    good = Sender(mid, 1, key=KEY)
    first = good.encode(Kind.EVENT, 0.0)
    key = keys.state(mid, 1)
    assert gate.admit(key, first)
    assert not gate.admit(key, first)  # the same record again: a replay
    assert not gate.admit(key, first[:-1])  # not one record
    assert not gate.admit(key, first[:-1] + bytes([first[-1] ^ 1]))  # tag broken
    other = Sender(mid + 1, 1, key=KEY).encode(Kind.EVENT, 0.0)
    assert not gate.admit(key, other)  # another mission's record
    assert not gate.admit(key, Sender(mid, 1, key=bytes(32)).encode(Kind.EVENT, 0.0))
    assert gate.drops == {"size": 1, "tag": 2, "mission": 1, "replay": 1, "rate": 0,
                          "overflow": 0, "keys": 0}  # fmt: skip
    # A key holder gone mad: the burst passes, then the rate bound holds.
    admitted = sum(gate.admit(key, good.encode(Kind.EVENT, 0.0)) for _ in range(3 * int(BURST)))
    assert int(BURST) - 2 <= admitted <= int(BURST)
    assert gate.drops["rate"] == 3 * int(BURST) - admitted
    now[0] += 1.0
    assert gate.admit(key, good.encode(Kind.EVENT, 0.0))  # the bucket refills with time
    # One report per reason as it first happens, then at most one a second with the count.
    said = [f["reason"] for _, f in reports]
    assert sorted(said) == ["mission", "rate", "replay", "size", "tag"]
    for _ in range(50):  # a second after the first report: one more line, then quiet
        gate.admit(key, first[:-1])
    assert len(reports) == 6 and reports[-1][1]["count"] == 1
    now[0] += 1.0
    gate.admit(key, first[:-1])
    event, fields = reports[-1]
    assert event == "bus_dropped" and fields["reason"] == "size" and fields["count"] == 50
    assert fields["total"] == 52 and len(reports) == 7


async def test_lossy_bus_loses_state_with_its_seeded_draws_and_never_a_command():
    from agent.runtime.membus import Delivery, LossyBus, MemoryNetwork

    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    lossy = LossyBus(b, Delivery(0.3, 0.0, 7))
    got: list[bytes] = []
    commands: list[bytes] = []
    lossy.subscribe("cpf/m/1/state", lambda k, p: got.append(p))
    lossy.subscribe("cpf/m/cmd", lambda k, p: commands.append(p))
    for i in range(200):
        a.publish("cpf/m/1/state", i.to_bytes(2, "little"))
        a.publish("cpf/m/cmd", i.to_bytes(2, "little"))
        await asyncio.sleep(0)
    await asyncio.sleep(0.01)
    draws = Delivery(0.3, 0.0, 7)
    expected = [i.to_bytes(2, "little") for i in range(200) if draws.keep()]
    assert got == expected and lossy.delivery.lost == 200 - len(expected) > 0
    assert len(commands) == 200


async def test_an_agent_hears_only_its_in_neighbours_state_and_every_vehicles_status(tmp_path):
    """Issue 11's periodic-trigger row: the intake subscribes to exact keys, so a vehicle that
    is not an in-neighbour costs it nothing (not even a decode), whatever N is."""
    from agent.runtime.membus import MemoryNetwork

    mission = load_mission(ROOT / "configs" / "missions" / "paper.toml")
    mid = mission.mission_id
    vid = 1
    inn = set(mission.in_neighbours(vid))
    outsiders = [v for v in mission.ids if v != vid and v not in inn]
    assert inn and outsiders
    net = MemoryNetwork()
    mine, others = net.bus(), net.bus()
    events = EventLog(tmp_path / "events-1.jsonl", vid, echo=False, clock=WallClock())
    start = StartNegotiation(vid, mission.ids, FlightTuning(), 0.02)
    inbox = Inbox(mid, vid, sorted(inn), start, WallClock(), events, key=KEY)
    inbox.subscribe(mine)
    for v in mission.ids:
        if v != vid:
            sender = Sender(mid, v, key=KEY)
            others.publish(keys.state(mid, v), sender.encode(Kind.EVENT, 1.0, 1.0, 1.0))
            others.publish(keys.status(mid, v), sender.encode(Kind.READY, -1.0))
    await asyncio.sleep(0.01)
    events.close()
    assert {s.vehicle_id for s in inbox.take_samples()} == inn
    assert inbox.state_rx.drops["non_neighbour"] == 0  # never even delivered
    assert inbox.admissions["state"].admitted == len(inn)
    assert set(start.peer_phase) == set(mission.ids) - {vid}  # READY of everyone
