"""The mission `scripts/demo` flies: `cpf check` passes it, and it is the paper's fleet
(vehicles, digraph, gains, trigger, staging disturbance, pace step) flown low and short, inside
the agents' safety limits and the default (PX4 SIH) envelope. That it is what `cpf plan` makes
of configs/plans/demo.toml is test_plan_command's test of the shipped missions."""

from pathlib import Path

import numpy as np

from agent.core.coordination import vehicle_trajectory
from agent.core.envelope import plan_peaks
from agent.core.flown import flown
from agent.core.pace import PaceSchedule
from agent.core.planner import min_pairwise_distance
from agent.runtime.config import SafetyLimits
from protocol.mission import load_mission

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "configs/missions/demo.toml"
PAPER = ROOT / "configs/missions/paper.toml"


def test_demo_mission_passes_cpf_check(cpf_here):
    proc = cpf_here("check", str(DEMO))
    assert proc.returncode == 0, proc.stderr
    assert "mission 'demo'" in proc.stdout


def test_demo_is_the_paper_fleet_flown_low_and_short_within_limits():
    demo, paper = load_mission(DEMO), load_mission(PAPER)
    assert demo.ids == paper.ids
    assert demo.edges == paper.edges
    assert (demo.gains, demo.trigger, demo.envelope) == (paper.gains, paper.trigger, paper.envelope)
    assert [v.initial_offset_enu_m for v in demo.vehicles] == [
        v.initial_offset_enu_m for v in paper.vehicles
    ]
    assert [s.rate for s in demo.pace.steps] == [s.rate for s in paper.pace.steps]
    assert demo.duration_s <= paper.duration_s / 2
    pace = PaceSchedule.from_spec(demo.pace)
    env = demo.envelope
    floor_m = SafetyLimits().min_altitude_m  # the agents abort below it while coordinating
    t = np.linspace(0.0, demo.duration_s, 2001)
    for i in demo.ids:
        traj = vehicle_trajectory(demo, i)
        up = traj.position(t)[:, 2]
        assert floor_m + 0.9 <= up.min() and up.max() <= 6.0, (i, up.min(), up.max())
        p = plan_peaks(traj, pace)
        assert p.speed_h_m_s <= env.max_speed_h_m_s
        assert p.speed_up_m_s <= env.max_speed_up_m_s
        assert p.speed_down_m_s <= env.max_speed_down_m_s
    curves = [vehicle_trajectory(demo, i) for i in demo.ids]
    assert min_pairwise_distance(curves, t).distance_m >= 10.0
    assert flown(demo).closest().distance_m >= 9.0


def test_the_demo_script_refuses_an_option_or_a_second_dir_with_its_usage(tmp_path):
    import subprocess

    for args in (["--bogus"], ["-x"], [str(tmp_path / "a"), str(tmp_path / "b")]):
        proc = subprocess.run([str(ROOT / "scripts" / "demo"), *args], capture_output=True,
                              text=True, timeout=30)  # fmt: skip
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.startswith("Fly the demo mission for real"), args
        assert not (tmp_path / "a").exists()  # nothing flown, nothing written
