"""`cpf check`: what the graph and the gains of a mission imply."""

import re
from pathlib import Path

import pytest

from agent.cli import main

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


@pytest.fixture(scope="module")
def paper_checked() -> str:
    """What `cpf check` prints for the paper mission (one check, its flown separation
    included, for both tests that read it)."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["check", str(PAPER)]) == 0
    return out.getvalue()


def test_paper_mission_spectrum_and_connectivity(paper_checked):
    out = paper_checked
    assert "strongly connected: yes" in out
    spectrum = re.search(r"Laplacian spectrum: (.*)", out).group(1).split(", ")
    assert spectrum[0] == "0" and len(spectrum) == 5
    rate = float(re.search(r"slowest disagreement rate: ([0-9.]+)", out).group(1))
    assert 0.0 < rate < 5.0


def test_chain_is_not_strongly_connected_and_bad_gains_are_flagged(tmp_path, capsys):
    text = PAPER.read_text()
    text = re.sub(r"edges = \[.*\]", "edges = [[2, 1], [3, 2], [4, 3], [5, 4]]", text)
    text = text.replace("b = 4.82", "b = 0.5").replace("eta = 12.0", "eta = 0.5")
    path = tmp_path / "weak.toml"
    path.write_text(text)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "strongly connected: no; spanning-tree roots: [1]" in out
    warnings = [line for line in out.splitlines() if line.startswith("warning: ")]
    assert any("under-damped" in w for w in warnings)
    assert any("stability bound" in w for w in warnings)
    assert any("eta" in w for w in warnings)


LINE = """
[mission]
name = "line"
duration_s = 21.1
origin = {{ lat_deg = 47.0, lon_deg = 8.0, alt_m = 400.0 }}

[gains]
a = 3.75
b = 4.82
k_pf = 1.5
eta = 12.0

[trigger]
kind = "event"

[pace]
initial = 1.0
steps = [{{ t_s = 11.58, rate = 1.4 }}]

[topology]
edges = [[1, 2], [2, 1]]
{envelope}
[[vehicles]]
id = 1
control_points_enu_m = [[{x1}, 0.0, 30.0], [{x1}, 80.0, 30.0]]

[[vehicles]]
id = 2
control_points_enu_m = [[20.0, 0.0, 30.0], [20.0, 80.0, {z2}]]
"""


def line_mission(tmp_path, *, z2=30.0, x1=0.0, envelope=""):
    path = tmp_path / "line.toml"
    path.write_text(LINE.format(z2=z2, x1=x1, envelope=envelope))
    return path


def test_paper_mission_prints_every_vehicles_peaks_at_pace_1_4_within_the_envelope(paper_checked):
    out = paper_checked
    peaks = re.findall(
        r"vehicle (\d) at pace 1.4: horizontal ([0-9.]+) m/s, climb ([0-9.]+) m/s, "
        r"descent ([0-9.]+) m/s, acceleration ([0-9.]+) m/s² horizontal / ([0-9.]+) m/s²", out
    )
    assert [int(p[0]) for p in peaks] == [1, 2, 3, 4, 5]
    for _, h, up, down, ah, av in peaks:
        assert 5.0 < float(h) <= 8.5 and float(up) <= 2.5 and float(down) <= 1.2
        assert float(ah) <= 3.0 and float(av) <= 2.0
    assert "EXCEEDS" not in out


def test_descent_beyond_mpc_z_vel_max_dn_at_the_highest_pace_exits_2_naming_it(tmp_path, capsys):
    # 30 → 3 m over the path: 1.28 m/s at pace 1 (inside PX4's 1.5), 1.79 m/s after the step
    path = line_mission(tmp_path, z2=3.0)
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert "vehicle 2 at pace 1.4:" in captured.out and "EXCEEDS" in captured.out
    lines = captured.err.strip().splitlines()
    assert lines == [
        "cpf check: error: line.toml: vehicle 2: descent 1.79 m/s at pace 1.4 exceeds "
        "envelope.max_speed_down_m_s = 1.2 (PX4 MPC_Z_VEL_MAX_DN default 1.5)"
    ]


def test_an_explicit_envelope_of_a_faster_airframe_accepts_the_same_plan(tmp_path, capsys):
    path = line_mission(tmp_path, z2=3.0, envelope="[envelope]\nmax_speed_down_m_s = 2.0\n")
    assert main(["check", str(path)]) == 0
    assert "EXCEEDS" not in capsys.readouterr().out


def test_paper_original_geometry_exceeds_the_sih_envelope(capsys):
    original = PAPER.with_name("paper-original.toml")
    assert main(["check", str(original)]) == 2
    err = capsys.readouterr().err
    for i in range(1, 6):
        assert re.search(
            rf"paper-original.toml: vehicle {i}: horizontal speed 11\.[0-9]+ m/s at pace 1.4 "
            r"exceeds envelope.max_speed_h_m_s = 8.5", err
        )


def test_run_up_conflict_is_found_before_t_0_and_fails_the_separation_limit(tmp_path, capsys):
    # Vehicle 1 flies 8 m/s 12 m ahead of vehicle 2 at 3 m/s: planned, they only draw apart; but
    # vehicle 1 backs off 10.7 m for its run-up (3 m/s²) and vehicle 2 only 1.5 m.
    path = tmp_path / "runup.toml"
    text = LINE.format(z2=30.0, x1=0.0, envelope="")
    text = text.replace("steps = [{ t_s = 11.58, rate = 1.4 }]", "steps = []")
    text = text.replace("[[0.0, 0.0, 30.0], [0.0, 80.0, 30.0]]",
                        "[[0.0, 0.0, 30.0], [0.0, 168.8, 30.0]]")
    text = text.replace("[[20.0, 0.0, 30.0], [20.0, 80.0, 30.0]]",
                        "[[0.0, -12.0, 30.0], [0.0, 51.3, 30.0]]")
    path.write_text(text)
    assert main(["check", str(path), "--min-separation-m", "9"]) == 2
    captured = capsys.readouterr()
    planned = re.search(r"planned p_d on \[0, t_f\]: ([0-9.]+) m", captured.out)
    assert float(planned.group(1)) == pytest.approx(12.0, abs=0.05)
    m = re.search(r"  run-up \(t < 0\): ([0-9.]+) m, vehicles 1 and 2 at t = (-[0-9.]+) s "
                  r"\(run-up / hover\)", captured.out)
    assert m and float(m.group(1)) == pytest.approx(2.78, abs=0.05) and float(m.group(2)) < -2.6
    assert captured.err.strip().splitlines() == [
        "cpf check: error: runup.toml: flown closest approach 2.78 m is below "
        "--min-separation-m 9: vehicles 1 and 2 at t = -2.68 s (run-up / hover), "
        "near (0.0, -10.7, 30.0) m ENU"
    ]
    assert main(["check", str(path)]) == 0  # without a limit it only reports


def test_braking_past_the_end_is_checked(tmp_path, capsys):
    # Vehicle 1 arrives at 8 m/s 12 m short of vehicle 2's end, which arrives at 1 m/s: braking
    # at 3 m/s² takes vehicle 1 10.7 m on.
    path = tmp_path / "brake.toml"
    text = LINE.format(z2=30.0, x1=0.0, envelope="")
    text = text.replace("steps = [{ t_s = 11.58, rate = 1.4 }]", "steps = []")
    text = text.replace("[[0.0, 0.0, 30.0], [0.0, 80.0, 30.0]]",
                        "[[0.0, -68.8, 30.0], [0.0, 100.0, 30.0]]")
    text = text.replace("[[20.0, 0.0, 30.0], [20.0, 80.0, 30.0]]",
                        "[[0.0, 90.9, 30.0], [0.0, 112.0, 30.0]]")
    path.write_text(text)
    assert main(["check", str(path), "--min-separation-m", "9"]) == 2
    out = capsys.readouterr().out
    m = re.search(r"  braking \(after the first arrival\): ([0-9.]+) m, vehicles 1 and 2 at "
                  r"t = ([0-9.]+) s \((\w[\w -]*) / (\w[\w -]*)\)", out)
    assert m and float(m.group(1)) < 2.0 and float(m.group(2)) > 21.0
    assert "at rest" in (m.group(3), m.group(4))


@pytest.mark.parametrize(
    "flag,value",
    [("--run-up-accel-m-s2", "-1"), ("--min-separation-m", "nan"), ("--min-separation-m", "0")],
)
def test_bad_options_are_one_line_errors(capsys, flag, value):
    assert main(["check", str(PAPER), flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0] and "Traceback" not in err[0]
