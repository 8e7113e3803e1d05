"""Neighbour liveliness, in process on virtual time: an agent killed (kill -9), frozen
(SIGSTOP 2 s) or cut off by a dead router is noticed by the others within the stated
windows, and its estimate is no longer used (its γ̂ column in their flight logs turns NaN)."""

from __future__ import annotations

import dataclasses
import math

from fleet_faults import (
    TRIO,
    aborts,
    estimates,
    events,
    fly_with_fault,
    on_ground_in_the_simulator,
    used_until,
)
from inprocess_util import soon

from agent.runtime.liveness import GRACE_S, Liveness
from protocol import keys
from protocol.lifecycle import Phase
from protocol.mission import Faults, load_mission
from protocol.wire import FLAG_ARRIVED, Kind, Sender, with_state

STAMP_S = 1e-4  # events' t_s are rounded to 0.1 ms, the flight logs' times are not


def test_a_killed_agent_is_lost_by_its_token_within_a_second_and_its_estimate_dropped(tmp_path):
    fleet, result, t_kill = fly_with_fault(tmp_path, lambda f: f.kill(3))
    for vid in (1, 2):
        (lost,) = events(tmp_path, vid, "vehicle_lost")
        assert lost["peer"] == 3 and lost["how"] == "liveliness"
        assert -0.01 <= lost["t_s"] - t_kill <= 1.0  # (event times to 0.01 s)
        assert lost["action"] == "continue" and "still have a directed spanning tree" in lost["why"]
        assert not aborts(tmp_path, vid) and result.exit_codes[vid] == 0
        # the policy's continue (tests/test_policy.py): the rest flies on and arrives
        assert events(tmp_path, vid, "braking")  # arrived, braked, landed as planned
    assert result.exit_codes[3] is None  # killed: no exit code
    assert all(on_ground_in_the_simulator(fleet).values())


def test_a_frozen_agent_is_marked_silent_within_the_window_and_left_out(tmp_path):
    fleet, result, t_stop = fly_with_fault(tmp_path, lambda f: f.freeze(1, 2.0))
    faults = Faults()
    for vid in (2, 3):
        (silent,) = events(tmp_path, vid, "vehicle_silent")
        assert silent["peer"] == 1 and silent["in_neighbour"]
        # The last STATUS before the freeze is at most a status period old at the freeze.
        assert silent["t_s"] - t_stop <= faults.silent_after_s + 1.0 + 0.05
    # After SIGCONT vehicle 1's watchdog has held it: it aborts, and without the leader the
    # star has no spanning tree: the others land (the default fallback). Its first STATUS
    # after SIGCONT may still say COORDINATING (its checks have not run yet): back, briefly.
    assert aborts(tmp_path, 1)[0]["kind"] == "stall"
    for vid in (2, 3):
        (silent,) = events(tmp_path, vid, "vehicle_silent")
        (lost,) = events(tmp_path, vid, "vehicle_lost")
        assert lost["peer"] == 1 and lost["how"] == "aborted" and lost["action"] == "land_all"
        back = [e["t_s"] for e in events(tmp_path, vid, "vehicle_back")]
        assert all(t_stop + 2.0 - 0.05 <= t <= lost["t_s"] for t in back)
        rows = estimates(tmp_path, vid, 1)
        until = min(back) if back else lost["t_s"]
        # (an event carries the mission time of the tick before the check that wrote it,
        # rounded to 0.1 ms: STAMP_S; a log row of that tick may be 3.460000000000001 to its
        # 3.46, and is neither side of it)
        inside = [g for t, g in rows if silent["t_s"] + STAMP_S < t < until - STAMP_S]
        assert all(math.isnan(g) for g in inside)  # left out
        assert all(math.isnan(g) for t, g in rows if t > lost["t_s"] + 0.001)  # and for good
        used = used_until([r for r in rows if r[0] < until - STAMP_S])
        assert t_stop - 0.05 <= used <= silent["t_s"] + STAMP_S
    assert all(on_ground_in_the_simulator(fleet, 0.0).values())


def test_a_neighbour_silent_for_a_moment_is_left_out_then_taken_back(tmp_path):
    patient = soon(TRIO, configure=lambda c: dataclasses.replace(
        c, safety=dataclasses.replace(c.safety, watchdog_s=6.0)))  # fmt: skip
    fleet, result, t_stop = fly_with_fault(tmp_path, lambda f: f.freeze(1, 2.5), patient)
    for vid in (2, 3):
        (silent,) = events(tmp_path, vid, "vehicle_silent")
        (back,) = events(tmp_path, vid, "vehicle_back")
        assert silent["peer"] == back["peer"] == 1
        assert t_stop < silent["t_s"] < back["t_s"] <= t_stop + 2.5 + 0.1
        rows = estimates(tmp_path, vid, 1)
        gap = [g for t, g in rows if silent["t_s"] + STAMP_S < t < back["t_s"] - STAMP_S]
        assert gap and all(math.isnan(g) for g in gap)
        assert not math.isnan(rows[-1][1])  # used again
        assert not events(tmp_path, vid, "vehicle_lost") and not aborts(tmp_path, vid)
    assert result.exit_codes == {1: 0, 2: 0, 3: 0}
    assert all(on_ground_in_the_simulator(fleet, 0.0).values())


def test_a_dead_router_is_the_bus_lost_within_3_s_then_every_vehicle_holds_and_lands(tmp_path):
    fleet, result, t_fail = fly_with_fault(tmp_path, lambda f: f.fail_router(), bus_lost_s=4.0)
    # An event carries the mission time of the tick before the check that wrote it, and the
    # fault's time is agent 2's: the loss, seen at once, can be stamped one tick before it.
    tick_s = 1.0 / fleet.mission.rate_hz
    for vid in (1, 2, 3):
        (bus,) = events(tmp_path, vid, "bus_lost")
        assert -tick_s - 0.001 <= bus["t_s"] - t_fail <= 3.0
        assert "then hold and land" in bus["action"]
        assert not events(tmp_path, vid, "vehicle_lost")  # the bus, not the vehicles
        (abort,) = aborts(tmp_path, vid)
        assert abort["kind"] == "bus" and "faults.bus_lost_s = 4" in abort["why"]
        assert abs(abort["t_s"] - bus["t_s"] - 4.0) <= 0.05
        assert result.exit_codes[vid] == 1
    assert all(on_ground_in_the_simulator(fleet, 0.0).values())


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def monotonic_s(self) -> float:
        return self.now

    def wall_s(self) -> float:
        return 1.7e9 + self.now


class _Log:
    def __init__(self) -> None:
        self.records: list[tuple[str, dict]] = []

    def write(self, event: str, **fields) -> None:
        self.records.append((event, fields))


def _status(mission, sender: Sender, vid: int, phase: Phase, flags: int = 0):
    payload = sender.encode(Kind.STATUS, 1.0, 1.0, 1.0, with_state(flags, int(phase)))
    return keys.status(mission.mission_id, vid), payload


def test_judging_without_a_fleet_silence_arrival_aborts_and_tokens():
    mission = load_mission(TRIO)
    clock, log = _Clock(), _Log()
    live = Liveness(mission, 2, clock, log)
    s1, s3 = Sender(mission.mission_id, 1), Sender(mission.mission_id, 3)
    for s, vid in ((s1, 1), (s3, 3)):  # both heard READY (a fleet starts only then)
        live.on_status(*_status(mission, s, vid, Phase.READY))
    live.begin(0.0)
    f = mission.faults
    for k in range(int((f.silent_after_s + f.bus_lost_s) / 0.5)):  # up to 0.5 s before
        clock.now = 0.5 * k
        live.on_status(*_status(mission, s3, 3, Phase.COORDINATING))  # 3 talks, 1 does not
        assert live.check(clock.now) is None
    names = [e for e, _ in log.records]
    assert names == ["fleet_policy", "vehicle_silent"]  # 1 silent: left out of the consensus
    assert live.excluded == {1} and 1 not in live.lost
    clock.now += 2.0  # long enough silent: lost for the policy, and the star is broken
    live.on_status(*_status(mission, s3, 3, Phase.COORDINATING))
    abort = live.check(clock.now)
    assert abort is not None and abort.kind == "fleet" and live.lost == {1: "silent"}
    # Vehicle 3 arrived and its process ended: not a loss.
    live2 = Liveness(mission, 2, clock, _Log())
    live2.on_alive(keys.alive(mission.mission_id, 3), True)
    live2.begin(clock.now)
    live2.on_status(*_status(mission, s3, 3, Phase.LAND, FLAG_ARRIVED))
    live2.on_alive(keys.alive(mission.mission_id, 1), True)
    live2.on_alive(keys.alive(mission.mission_id, 3), False)
    clock.now += GRACE_S
    live2.on_status(*_status(mission, s1, 1, Phase.COORDINATING))
    assert live2.check(clock.now) is None and not live2.lost
    # A forged STATUS (another key) is not heard.
    forged = Sender(mission.mission_id, 3, key=b"k" * 32)
    live3 = Liveness(mission, 2, clock, _Log(), key=b"m" * 32)
    live3.on_status(*_status(mission, forged, 3, Phase.ABORT))
    assert not live3.aborted and 3 not in live3.heard
