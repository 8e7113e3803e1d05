"""The operator's view (`cpf mission status`) as pure state: what a table and its warnings say
about vehicles that report, go quiet, drop out and come back, and about refused records."""

from __future__ import annotations

from agent.commands.status import FleetView, render
from protocol.lifecycle import Phase
from protocol.wire import FLAG_HOLDING, Kind, Message, with_state


def status(sender: int, phase: Phase, t_s: float = 1.0, flags: int = 0) -> Message:
    return Message(Kind.STATUS, 1, sender, 1, t_s, 0.9 * t_s, 1.2, with_state(flags, int(phase)))


def rows(view: FleetView, now_s: float, **kw) -> dict[str, str]:
    table = render(view, now_s, "title", kw.pop("refused", {}), **kw).splitlines()
    return {line.split()[0]: line for line in table[2:]} | {"_all": "\n".join(table)}


def test_a_vehicle_that_goes_quiet_drops_out_and_comes_back_is_warned_each_time(capsys):
    view = FleetView((1, 2), quiet_s=2.0)
    view.on_alive(1, True)
    view.on_alive(2, True)
    view.on_record(status(1, Phase.COORDINATING, 5.0), 10.0)
    view.on_record(status(2, Phase.COORDINATING, 5.0), 10.0)
    view.on_record(status(1, Phase.COORDINATING, 8.5), 13.5)  # 3.5 s between two: a cut
    view.check_quiet(13.5)
    assert view.warnings == ["vehicle 2 quiet for 3.5 s (last phase COORDINATING)"]
    table = rows(view, 13.5)
    assert "COORDINATING" in table["1"] and "3.5" in table["1"]  # the longest silence
    assert "QUIET" in table["2"] and "QUIET" not in table["1"]
    view.on_alive(2, False)
    assert "vehicle 2 dropped out" in view.warnings[-1]
    view.on_alive(2, True)
    view.on_record(status(2, Phase.ABORT, 9.0, FLAG_HOLDING), 14.0)
    assert view.warnings[-2:] == ["vehicle 2 is back on the bus",
                                  "vehicle 2 heard again (phase COORDINATING)"]  # fmt: skip
    assert "ABORT (holding)" in rows(view, 14.0)["2"]
    assert not view.all_heard(20.0) and view.all_heard(14.0)
    assert "warning: vehicle 2 dropped out" in capsys.readouterr().err


def test_the_gamma_spread_of_the_coordinating_vehicles_is_carried_to_now():
    view = FleetView((1, 2, 3), quiet_s=3.0)
    m = [Message(Kind.STATUS, 1, v, 1, 5.0, g, 1.0, with_state(0, int(Phase.COORDINATING)))
         for v, g in ((1, 5.0), (2, 5.5))]  # fmt: skip
    view.on_record(m[0], 10.0)  # γ = 5.0 at 10.0 s: 6.0 at 11.0 s
    view.on_record(m[1], 11.0)  # γ = 5.5 at 11.0 s
    view.on_record(status(3, Phase.READY), 11.0)  # not coordinating: not counted
    assert "γ spread now ≈ 0.50 s" in rows(view, 11.0)["_all"]
    assert "spread" not in rows(FleetView((1,), 3.0), 11.0)["_all"]


def test_before_start_there_is_no_gamma_to_show():
    view = FleetView((1,), quiet_s=3.0)
    view.on_record(Message(Kind.READY, 1, 1, 1, -1.0), 1.0)
    cells = rows(view, 1.5)["1"].split()
    assert cells[1:5] == ["READY", "-", "-", "-"]


def test_refused_records_are_counted_with_what_to_check():
    view = FleetView((1,), quiet_s=3.0)
    assert "never" in rows(view, 1.0)["1"]
    table = rows(view, 1.0, refused={"bad_tag": 4, "replay": 0})["_all"]
    assert "refused records: bad_tag 4 (different key or mission file?)" in table
    unkeyed = rows(view, 1.0, refused={"malformed": 7}, keyed=False)["_all"]
    assert "malformed 7 (the fleet signs its records: give --key-file)" in unkeyed
