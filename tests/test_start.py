"""START negotiation while READY: refusals, conflicts, auto-start and the waiting reports."""

from __future__ import annotations

from agent.runtime.config import FlightTuning
from agent.runtime.start import MAX_START_AHEAD_S, StartNegotiation
from protocol.lifecycle import Phase

TUNING = FlightTuning(max_late_start_s=1.0, auto_start_delay_s=4.0, waiting_report_s=5.0,
                      status_period_s=1.0)  # fmt: skip
PERIOD_S = 0.02
WALL0 = 1_700_000_000.0  # wall clock at monotonic 0


def negotiation(vid: int = 1, ids=(1, 2, 3), auto_start: bool = False) -> StartNegotiation:
    n = StartNegotiation(vid, ids, TUNING, PERIOD_S, auto_start=auto_start, cmd_key="cpf/m/cmd")
    n.begin_waiting(0.0)
    return n


def events(records) -> list[str]:
    return [name for name, _ in records]


def test_a_start_ahead_is_taken_and_begins_one_tick_before_its_epoch():
    n = negotiation()
    assert events(n.on_start(WALL0 + 10.0, 0, WALL0)) == ["start_received"]
    assert n.epoch_s == WALL0 + 10.0 and n.start_from == 0
    assert not n.poll(9.9, WALL0 + 9.9, 0.0).begin
    assert n.poll(9.99, WALL0 + 9.99, 0.0).begin


def test_with_a_run_up_it_begins_the_run_up_before_the_epoch():
    n = negotiation()
    n.on_start(WALL0 + 10.0, 0, WALL0)
    assert not n.poll(7.9, WALL0 + 7.9, 2.0).begin
    decision = n.poll(7.99, WALL0 + 7.99, 2.0)
    assert decision.begin and decision.run_up_s == 2.0 and decision.records == []


def test_a_start_too_late_for_the_run_up_skips_it_and_waits_for_the_epoch_in_the_hover():
    n = negotiation()
    n.on_start(WALL0 + 1.0, 0, WALL0)  # 1 s ahead, the run-up needs 2 s
    decision = n.poll(0.0, WALL0, 2.0)
    assert events(decision.records) == ["run_up_skipped"] and decision.run_up_s == 0.0
    assert not decision.begin
    assert n.poll(0.99, WALL0 + 0.99, 0.0).begin


def test_a_start_too_far_ahead_is_refused_once():
    n = negotiation()
    far = WALL0 + MAX_START_AHEAD_S + 1.0
    records = n.on_start(far, 0, WALL0)
    assert events(records) == ["start_refused"] and "ahead" in records[0][1]["why"]
    assert n.epoch_s is None
    assert n.on_start(far, 0, WALL0 + 0.2) == []  # the operator repeats it: refused silently


def test_a_late_start_is_refused_and_its_repeats_ignored():
    n = negotiation()
    n.on_start(WALL0 - 3.0, 0, WALL0)  # its epoch is 3 s in the past
    decision = n.poll(0.0, WALL0, 0.0)
    assert events(decision.records) == ["start_refused"] and not decision.begin
    assert "in the past" in decision.records[0][1]["why"] and n.epoch_s is None
    assert n.on_start(WALL0 - 3.0, 0, WALL0 + 0.2) == []
    assert n.epoch_s is None
    assert events(n.on_start(WALL0 + 5.0, 0, WALL0 + 0.3)) == ["start_received"]


def test_a_start_within_the_late_allowance_begins_at_once():
    n = negotiation()
    n.on_start(WALL0 - 0.5, 0, WALL0)
    assert n.poll(0.0, WALL0, 0.0).begin


def test_a_second_epoch_is_a_conflict_logged_once_and_ignored():
    n = negotiation()
    n.on_start(WALL0 + 10.0, 0, WALL0)
    records = n.on_start(WALL0 + 12.0, 2, WALL0 + 0.1)
    assert events(records) == ["start_conflict"] and "already starting" in records[0][1]["why"]
    assert n.on_start(WALL0 + 12.0, 2, WALL0 + 0.3) == []
    assert n.on_start(WALL0 + 10.0, 0, WALL0 + 0.4) == []  # the same START repeated: normal
    assert n.epoch_s == WALL0 + 10.0 and n.start_from == 0


def ready(n: StartNegotiation, now: float, *vids: int) -> None:
    for vid in vids:
        n.on_peer(vid, Phase.READY, now)


def test_auto_start_by_the_lowest_id_only_once_every_vehicle_is_ready():
    leader = negotiation(1, auto_start=True)
    ready(leader, 0.0, 2)
    assert leader.poll(0.1, WALL0 + 0.1, 0.0).publish_epoch_s is None  # 3 is not READY
    ready(leader, 0.2, 3)
    decision = leader.poll(0.3, WALL0 + 0.3, 0.0)
    assert events(decision.records) == ["auto_start"]
    assert decision.publish_epoch_s == WALL0 + 0.3 + TUNING.auto_start_delay_s
    assert leader.epoch_s == decision.publish_epoch_s and leader.start_from == 1
    # Repeated on the lossy bus, every AUTO_START_REPEAT_S, with the same epoch.
    assert leader.poll(0.35, WALL0 + 0.35, 0.0).publish_epoch_s is None
    assert leader.poll(0.5, WALL0 + 0.5, 0.0).publish_epoch_s == decision.publish_epoch_s

    other = negotiation(2, auto_start=True)
    ready(other, 0.0, 1, 3)
    assert other.poll(0.3, WALL0 + 0.3, 0.0).publish_epoch_s is None


def test_without_auto_start_the_leader_never_publishes():
    n = negotiation(1)
    ready(n, 0.0, 2, 3)
    assert n.poll(0.3, WALL0 + 0.3, 0.0).publish_epoch_s is None


def test_a_ready_heard_too_long_ago_does_not_count():
    n = negotiation(1, auto_start=True)
    ready(n, 0.0, 2, 3)
    n.on_peer(3, Phase.STAGING, 0.5)  # 3 left READY
    assert n.ready_vehicles(1.0) == {1, 2}
    assert n.ready_vehicles(4.1) == {1}  # 2's READY is older than 3 status periods + 1 s


def test_waiting_reports_say_who_is_missing_then_who_starts_then_when():
    n = negotiation(2, auto_start=True)
    ready(n, 4.0, 1)
    assert n.poll(4.9, WALL0 + 4.9, 0.0).records == []
    (name, fields), = n.poll(5.0, WALL0 + 5.0, 0.0).records
    assert name == "waiting_for_start" and "vehicles not READY: [3]" in fields["why"]
    assert fields["ready"] == [1, 2] and fields["hovering_s"] == 5.0
    ready(n, 9.0, 1, 3)
    (name, fields), = n.poll(10.0, WALL0 + 10.0, 0.0).records
    assert "vehicle 1 starts the mission" in fields["why"]
    n.on_start(WALL0 + 20.0, 1, WALL0 + 12.0)
    (name, fields), = n.poll(15.0, WALL0 + 15.0, 0.0).records
    assert name == "start_pending" and fields["in_s"] == 5.0
