"""The fault policy of the mission file (`[faults]`): read and bounded like every table, printed
by `cpf check`, decided by the graph code at run time, and followed by every agent in process
(the fallback without a spanning tree, land_all, abort_all; continue with one left is flown by
tests/test_liveness.py)."""

from __future__ import annotations

import pytest
from fleet_faults import TRIO, aborts, events, fly_with_fault, on_ground_in_the_simulator

from agent.cli import main
from agent.core.graph import remaining_has_spanning_tree
from agent.runtime.policy import on_vehicle_lost
from protocol.errors import ConfigError
from protocol.mission import Faults, load_mission, parse_mission

STAR = ((2, 1), (3, 1))


def test_the_remaining_digraph_decides_whether_the_fleet_continues():
    ids = (1, 2, 3)
    assert remaining_has_spanning_tree(ids, STAR, [3])  # 1 → 2 still
    assert not remaining_has_spanning_tree(ids, STAR, [1])  # 2 and 3 hear nobody
    assert remaining_has_spanning_tree(ids, STAR, [2, 3])  # one vehicle left
    assert not remaining_has_spanning_tree(ids, STAR, [1, 2, 3])
    ring = ((2, 1), (3, 2), (1, 3))
    assert all(remaining_has_spanning_tree(ids, ring, [v]) for v in ids)


@pytest.mark.parametrize(
    ("faults", "lost", "action"),
    [
        (Faults(), [3], "continue"),
        (Faults(), [1], "land_all"),
        (Faults(fallback="abort_all"), [1], "abort_all"),
        (Faults(on_vehicle_lost="land_all"), [3], "land_all"),
        (Faults(on_vehicle_lost="abort_all", fallback="land_all"), [3], "abort_all"),
    ],
)
def test_every_branch_of_the_policy_says_what_and_why(faults, lost, action):
    decision = on_vehicle_lost(faults, (1, 2, 3), STAR, lost)
    assert decision.action == action
    assert str(lost) in decision.why


def test_a_bad_faults_table_is_one_line_per_key_and_cpf_check_prints_the_policy(tmp_path, capsys):
    text = TRIO.read_text() + (
        '\n[faults]\non_vehicle_lost = "wait"\nsilent_after_s = 0.01\nbus_lost_s = 500\n'
        "bus_lots_s = 3\n"
    )
    with pytest.raises(ConfigError) as err:
        parse_mission(text.encode(), "bad.toml")
    lines = str(err.value).splitlines()
    assert any(line.startswith("bad.toml: faults.on_vehicle_lost: expected") for line in lines)
    assert any("faults.silent_after_s: must be within [0.2, 30] s" in line for line in lines)
    assert any("faults.bus_lost_s: must be within [0, 120] s" in line for line in lines)
    assert any("faults.bus_lots_s: unknown key" in line for line in lines)
    assert load_mission(TRIO).faults == Faults()  # absent: the documented defaults
    good = tmp_path / "abort.toml"
    good.write_text(TRIO.read_text() + '\n[faults]\nfallback = "abort_all"\nbus_lost_s = 3\n')
    assert main(["check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "faults: on_vehicle_lost = continue, fallback = abort_all" in out
    assert "bus_lost_s = 3" in out and "continue on estimates for 3 s, then hold and land" in out
    assert "losing any one of vehicles [1] leaves no directed spanning tree (abort_all)" in out


def test_without_the_leader_the_fallback_abort_all_lands_everyone_and_says_abort(tmp_path):
    fleet, result, t_kill = fly_with_fault(tmp_path, lambda f: f.kill(1), fallback="abort_all")
    judges = [vid for vid in (2, 3) if events(tmp_path, vid, "vehicle_lost")]
    assert judges  # the first to judge the loss (on its own turn of the tick) aborts them all
    for vid in (2, 3):
        (abort,) = aborts(tmp_path, vid)
        if vid in judges:
            (lost,) = events(tmp_path, vid, "vehicle_lost")
            assert lost["peer"] == 1 and lost["action"] == "abort_all"
            assert "no directed spanning tree" in lost["why"]
            assert abort["kind"] == "fleet"
            assert abort["why"].startswith("vehicle 1 lost (liveliness)")
        else:  # it heard a judge's ABORT before its own tick judged: the fleet's fault policy
            assert abort["kind"] == "fleet"
            assert abort["why"] == f"ABORT from vehicle {judges[0]}"
        # and the ABORT went out on the command key: every agent heard one from a vehicle
        assert fleet.agents[vid].abort_request in ("ABORT from vehicle 2", "ABORT from vehicle 3")
        assert result.exit_codes[vid] == 1
    assert all(on_ground_in_the_simulator(fleet).values())


def test_on_vehicle_lost_land_all_lands_everyone_even_with_a_spanning_tree_left(tmp_path):
    fleet, result, t_kill = fly_with_fault(tmp_path, lambda f: f.kill(3),
                                           on_vehicle_lost="land_all")  # fmt: skip
    for vid in (1, 2):
        (lost,) = events(tmp_path, vid, "vehicle_lost")
        assert lost["peer"] == 3 and lost["action"] == "land_all"
        assert aborts(tmp_path, vid)[0]["kind"] == "fleet"
        assert fleet.agents[vid].abort_request is None  # land_all sends no ABORT
        assert "COORDINATING" in [e["from"] for e in aborts(tmp_path, vid)]
    assert all(on_ground_in_the_simulator(fleet).values())


# With a spanning tree left (a leaf of the star lost, the default policy) the rest flies on and
# arrives: test_liveness's test_a_killed_agent_is_lost_by_its_token_within_a_second_... flight.
