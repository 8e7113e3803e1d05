"""The N-vehicle mission generator gives flyable missions whose digraph has spanning trees."""

from pathlib import Path

import numpy as np

from agent.core.coordination import vehicle_trajectory
from agent.core.graph import spanning_tree_roots
from agent.missiongen import parallel_mission
from protocol.mission import format_mission, load_mission, parse_mission

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


def test_fifty_parallel_vehicles_in_a_ring_round_trip_as_toml():
    m = parallel_mission(load_mission(PAPER), 50, seed=3)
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
