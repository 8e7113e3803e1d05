"""The N-vehicle mission generator gives flyable missions whose digraph has spanning trees, and
its default digraph keeps a large fleet together where a ring lets it spread."""

from pathlib import Path

import numpy as np
import pytest

from agent.core.coordination import vehicle_trajectory
from agent.core.graph import spanning_tree_roots
from agent.missiongen import parallel_mission
from protocol.mission import format_mission, load_mission, parse_mission

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


def test_fifty_parallel_vehicles_in_a_ring_round_trip_as_toml():
    m = parallel_mission(load_mission(PAPER), 50, seed=3, topology="ring")
    assert len(m.vehicles) == 50
    assert spanning_tree_roots(50, m.edges) == list(range(1, 51))  # every vehicle a root
    assert all(len(m.in_neighbours(i)) == 2 for i in m.ids)
    ends = np.array([vehicle_trajectory(m, i).position(np.linspace(0, 21.1, 50)) for i in m.ids])
    gaps = np.linalg.norm(ends[1:] - ends[:-1], axis=2)
    assert gaps.min() >= 10.0 - 1e-9
    assert parse_mission(format_mission(m).encode()) == m


def test_a_generated_mission_keeps_the_base_control_rate_unless_given_one():
    base = load_mission(PAPER)
    assert parallel_mission(base, 3).rate_hz == base.rate_hz == 50.0
    m = parallel_mission(base, 3, rate_hz=20)
    assert m.rate_hz == 20.0 and parse_mission(format_mission(m).encode()).rate_hz == 20.0


@pytest.mark.parametrize("n", [2, 3, 8, 40, 50])
def test_the_shift_digraph_hears_two_vehicles_and_reaches_every_one(n):
    m = parallel_mission(load_mission(PAPER), n)
    assert spanning_tree_roots(n, m.edges) == list(range(1, n + 1))  # every vehicle a root
    # k hears 2k and 2k + 1 (mod n, from 0): two others, or one where k is in its own list
    for k in range(n):
        heard = {(2 * k) % n + 1, (2 * k + 1) % n + 1} - {k + 1}
        assert set(m.in_neighbours(k + 1)) == heard
    assert parse_mission(format_mission(m).encode()) == m


def test_forty_vehicles_on_the_shift_digraph_arrive_closer_together_than_on_the_ring():
    """The same 40 vehicles, offsets and messages per vehicle, flown headless: the ring's
    consensus is slow at this size, and its arrival spread several times the shift's."""
    from agent.commands.simulate import simulate_in_memory

    base = load_mission(PAPER)
    ring, shift = (simulate_in_memory(parallel_mission(base, 40, rate_hz=20, topology=t))
                   for t in ("ring", "shift"))  # fmt: skip
    assert None not in shift["arrival_s"] and None not in ring["arrival_s"]
    assert shift["arrival_spread_s"] < ring["arrival_spread_s"] / 3
    assert shift["messages_sent"] <= ring["messages_sent"] * 1.05


def test_an_unknown_topology_is_refused_with_the_names():
    with pytest.raises(ValueError, match="topology 'star': give one of shift, ring"):
        parallel_mission(load_mission(PAPER), 4, topology="star")
