"""`cpf plan`: from a planning spec to a mission file, refusing unsafe or bad input."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.core.coordination import vehicle_trajectory
from agent.core.planner import min_pairwise_distance
from protocol.mission import load_mission

SPEC = """
[mission]
name = "swap"
duration_s = 12.0
origin = {{ lat_deg = 47.0, lon_deg = 8.0, alt_m = 400.0 }}

[gains]
a = 3.75
b = 4.82
k_pf = 1.5
eta = 12.0

[trigger]
kind = "event"

[topology]
edges = [[1, 2], [2, 1]]

[plan]
min_separation_m = {sep}
max_speed_m_s = 8.0
seed = 2

[[vehicles]]
id = 2
start_enu_m = [10.0, 0.0, 20.0]
end_enu_m = [-10.0, 40.0, 20.0]

[[vehicles]]
id = 1
start_enu_m = [-10.0, 0.0, 20.0]
end_enu_m = [10.0, 40.0, 20.0]
initial_offset_enu_m = [0.0, 3.0, 0.0]
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


def test_plan_writes_a_mission_whose_trajectories_keep_apart(tmp_path, cpf_here):
    out = tmp_path / "swap.toml"
    proc = cpf_here("plan", str(write(tmp_path, SPEC.format(sep=6.0))), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "closest approach" in proc.stdout
    mission = load_mission(out)
    assert mission.ids == (1, 2)
    assert mission.vehicle(1).initial_offset_enu_m == (0.0, 3.0, 0.0)
    curves = [vehicle_trajectory(mission, i) for i in mission.ids]
    assert np.allclose(curves[0].position(0.0), [-10.0, 0.0, 20.0])
    assert np.allclose(curves[0].position(mission.duration_s), [10.0, 40.0, 20.0])
    t = np.linspace(0.0, mission.duration_s, 2001)
    assert min_pairwise_distance(curves, t).distance_m >= 6.0


def test_unreachable_separation_is_refused_and_nothing_is_written(tmp_path, cpf_here):
    # 40 m apart at most on a 40 m long swap in 12 s at 8 m/s: 35 m cannot be kept. Degree 4
    # (plan.degree) gives up on it five times sooner than the default 7, with the same
    # refusal word for word (20.00 m between vehicles 1 and 2 at t = 0.00 s).
    spec = SPEC.format(sep=35.0).replace("seed = 2", "seed = 2\ndegree = 4")
    out = tmp_path / "swap.toml"
    proc = cpf_here("plan", str(write(tmp_path, spec)), "--out", str(out))
    assert proc.returncode == 2
    assert "violates the separation" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_existing_mission_is_not_overwritten_without_force(tmp_path, cpf_here):
    out = tmp_path / "swap.toml"
    out.write_text("# my hand-edited mission\n")
    proc = cpf_here("plan", str(write(tmp_path, SPEC.format(sep=6.0))), "--out", str(out))
    assert proc.returncode == 2
    assert "--force" in proc.stderr
    assert out.read_text() == "# my hand-edited mission\n"


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda s: s.replace("[plan]\n", "[plann]\n"), "[plan]: missing table"),
        (lambda s: s.replace("max_speed_m_s = 8.0", "max_speed = 8.0"),
         "plan.max_speed: unknown key; did you mean 'max_speed_m_s'?"),
        (lambda s: s.replace("seed = 2", "seed = 2\nmin_flown_separation_m = -1"),
         "plan.min_flown_separation_m: must be positive"),
        (lambda s: s.replace("seed = 2", "seed = 2\nrun_up_accel_m_s2 = 30"),
         "plan.run_up_accel_m_s2: must be within [0, 10]"),
        (lambda s: s + "\n[envelope]\nmax_speed_h = 5\n",
         "envelope.max_speed_h: unknown key; did you mean 'max_speed_h_m_s'?"),
        (lambda s: s.replace("end_enu_m = [-10.0, 40.0, 20.0]", ""), "vehicles[0].end_enu_m"),
        (lambda s: s.replace("[-10.0, 0.0, 20.0]", "[-10.0, 0.0]"), "vehicles[1].start_enu_m"),
        (lambda s: s.replace("[[1, 2], [2, 1]]", "[]"), "no directed spanning tree"),
        (lambda s: s.replace("seed = 2", "seed = -1"), "plan.seed"),
    ],
)
def test_bad_spec_gives_one_line_naming_the_key(tmp_path, edit, expected, cpf_here):
    out = tmp_path / "x.toml"
    proc = cpf_here("plan", str(write(tmp_path, edit(SPEC.format(sep=6.0)))), "--out", str(out))
    assert proc.returncode == 2
    assert not out.exists()
    assert expected in proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert all(line.startswith(("cpf plan: error:", "spec.toml:")) for line in lines)


@pytest.mark.parametrize("name", ["paper", "demo"])
def test_shipped_mission_is_what_its_spec_plans(tmp_path, cpf_here, name):
    """configs/missions/NAME.toml must be reproducible from configs/plans/NAME.toml: every
    field equal, the control points to 1e-9 m. Not bit for bit: how OpenBLAS splits its sums
    (its thread count, i.e. the machine's cores; conftest pins one) moves SLSQP's last digits,
    1.2e-13 m between one thread and the two the paper file was planned with."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / f"{name}.toml"
    proc = cpf_here("plan", str(root / f"configs/plans/{name}.toml"), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    shipped_file = root / f"configs/missions/{name}.toml"
    planned, shipped = load_mission(out), load_mission(shipped_file)
    assert [v.id for v in planned.vehicles] == [v.id for v in shipped.vehicles]
    for mine, theirs in zip(planned.vehicles, shipped.vehicles, strict=True):
        gap = np.subtract(mine.control_points_enu_m, theirs.control_points_enu_m)
        assert np.abs(gap).max() <= 1e-9, (mine.id, np.abs(gap).max())
    same_points = tuple(
        replace(v, control_points_enu_m=theirs.control_points_enu_m)
        for v, theirs in zip(planned.vehicles, shipped.vehicles, strict=True)
    )
    assert replace(planned, vehicles=same_points) == shipped
    header = f"# Generated by `cpf plan configs/plans/{name}.toml`"
    assert shipped_file.read_text().startswith(header)


def test_single_vehicle_spec_plans_without_a_separation_constraint(tmp_path, cpf_here):
    one = SPEC.format(sep=6.0).replace("edges = [[1, 2], [2, 1]]", "edges = []")
    one = one[: one.index("[[vehicles]]\nid = 2")] + one[one.index("[[vehicles]]\nid = 1") :]
    out = tmp_path / "one.toml"
    proc = cpf_here("plan", str(write(tmp_path, one)), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "single vehicle" in proc.stdout
    assert load_mission(out).ids == (1,)


@pytest.mark.parametrize("command", ["plan", "simulate"])
def test_negative_seed_is_a_one_line_error(tmp_path, command, cpf_here):
    root = Path(__file__).resolve().parents[1]
    target = "configs/plans/paper.toml" if command == "plan" else "configs/missions/paper.toml"
    proc = cpf_here(command, str(root / target), "--out", str(tmp_path / "o"), "--seed", "-1")
    assert proc.returncode == 2
    assert "--seed" in proc.stderr and "Traceback" not in proc.stderr


def test_plan_the_envelope_cannot_hold_is_refused_naming_vehicle_and_figure(tmp_path, cpf_here):
    # 20 m across and 40 m forward in 12 s: 3.7 m/s at the least; an envelope of 3 m/s cannot.
    # Degree 3 (plan.degree) gives up on it eight times sooner than the default 7 (degree 4:
    # four times), with the same refusal (vehicle 1 over envelope.max_speed_h_m_s, at 4.26
    # m/s instead of 4.36).
    spec = SPEC.format(sep=6.0).replace("seed = 2", "seed = 2\ndegree = 3")
    spec += "\n[envelope]\nmax_speed_h_m_s = 3.0\n"
    out = tmp_path / "swap.toml"
    proc = cpf_here("plan", str(write(tmp_path, spec)), "--out", str(out))
    assert proc.returncode == 2 and not out.exists()
    assert "Traceback" not in proc.stderr
    assert "spec.toml: vehicle " in proc.stderr
    assert "exceeds envelope.max_speed_h_m_s = 3" in proc.stderr


def test_paper_plan_fits_the_sih_envelope_at_pace_1_4_with_margin():
    root = Path(__file__).resolve().parents[1]
    mission = load_mission(root / "configs/missions/paper.toml")
    from agent.core.envelope import plan_peaks
    from agent.core.flown import flown
    from agent.core.pace import PaceSchedule

    pace = PaceSchedule.from_spec(mission.pace)
    env = mission.envelope
    for i in mission.ids:
        p = plan_peaks(vehicle_trajectory(mission, i), pace)
        assert p.pace == 1.4
        assert p.speed_h_m_s <= 8.05 < env.max_speed_h_m_s  # 1.4 × 5.7 planned, PX4 ~9.8
        assert p.speed_down_m_s <= env.max_speed_down_m_s and p.speed_up_m_s <= env.max_speed_up_m_s
    t = np.linspace(0.0, mission.duration_s, 4001)
    curves = [vehicle_trajectory(mission, i) for i in mission.ids]
    assert min_pairwise_distance(curves, t).distance_m >= 10.0
    assert flown(mission).closest().distance_m >= 9.0
    # the paper's timing, offsets and gains are kept
    assert mission.duration_s == 21.1 and [(s.t_s, s.rate) for s in mission.pace.steps] == [
        (11.58, 1.4)
    ]
    assert [mission.vehicle(i).initial_offset_enu_m[1] for i in mission.ids] == [0, 0, 6, -6, 5]
    assert (mission.gains.a, mission.gains.b, mission.gains.k_pf, mission.gains.eta) == (
        3.75, 4.82, 1.5, 12.0
    )


def test_a_flight_closer_than_min_flown_separation_is_refused(tmp_path, cpf_here):
    # The swap keeps 6 m planned; asking 25 m of the flight (run-up, braking) cannot be met.
    spec = SPEC.format(sep=6.0).replace("seed = 2", "seed = 2\nmin_flown_separation_m = 25.0")
    out = tmp_path / "swap.toml"
    proc = cpf_here("plan", str(write(tmp_path, spec)), "--out", str(out))
    assert proc.returncode == 2 and not out.exists()
    assert "violates plan.min_flown_separation_m" in proc.stderr
    assert "vehicles 1 and 2 at t = " in proc.stderr and "(required 25 m)" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
