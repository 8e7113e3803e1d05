"""`cpf simulate`'s figure worker draws on two cores (`agent.figureworker`): the worker and a
helper forked from it each draw some of the five figures. The images are those one process
draws, a failure of either is the command's message, and neither outlives the command."""

import json
import os
import time
from pathlib import Path

import pytest
from agent_util import gone, simulate_apart

from agent.commands.simulate import simulate
from agent.figureworker import HELPER_FIGURES, cores
from protocol.errors import ConfigError
from protocol.mission import load_mission

ROOT = Path(__file__).resolve().parents[1]
FIVE = ROOT / "tests" / "missions" / "five.toml"
NAMES = ("trajectories", "coordination_error", "gamma_dot", "path_following_error", "events")


@pytest.fixture(scope="module")
def drawing_imported() -> None:
    from agent.figures import prepare

    prepare()


def _placeholders(out, names) -> list[Path]:
    """What `draw_figures` returns, where what is tested is who draws which figures, not the
    images: a small file per name, their paths."""
    paths = [Path(out) / f"{n}.png" for n in names]
    for path in paths:
        path.write_bytes(b"placeholder")
    return paths


@pytest.mark.usefixtures("drawing_imported")
def test_a_helper_that_fails_is_the_commands_message(tmp_path, monkeypatch):
    import agent.figures

    def helper_breaks(mission, logs, out, names=agent.figures.FIGURES):
        if set(names) == set(HELPER_FIGURES):
            raise KeyError("gamma_dot_d")
        return _placeholders(out, names)  # the worker's part drew (what it drew is not the point)

    monkeypatch.setattr(agent.figures, "draw_figures", helper_breaks)
    with pytest.raises(ConfigError, match="could not draw the figures: KeyError: 'gamma_dot_d'"):
        simulate(load_mission(FIVE), tmp_path)


@pytest.mark.usefixtures("drawing_imported")
def test_a_helper_that_dies_is_named_with_its_exit_code(tmp_path, monkeypatch):
    import agent.figures

    def helper_dies(mission, logs, out, names=agent.figures.FIGURES):
        if set(names) == set(HELPER_FIGURES):
            os._exit(5)
        return _placeholders(out, names)

    monkeypatch.setattr(agent.figures, "draw_figures", helper_dies)
    with pytest.raises(ConfigError, match=r"figure helper exited \(code 5\)"):
        simulate(load_mission(FIVE), tmp_path)


@pytest.mark.skipif(cores() < 2, reason="one core: the worker draws alone")
@pytest.mark.usefixtures("drawing_imported")
def test_a_run_that_fails_while_both_draw_leaves_neither_behind(tmp_path, monkeypatch):
    """The logs cannot be written while the worker and its helper are drawing: the command
    fails at once and ends both (the helper is the worker's child, not the command's)."""
    import agent.figures
    import agent.headless_guidance

    def slow_draw(mission, logs, out, names=agent.figures.FIGURES):
        # Written whole, then renamed: a process ended between opening the file and writing
        # its pid left an empty .pid that full_disk counted.
        mine = tmp_path / f"{names[0]}.pid.part"
        mine.write_text(str(os.getpid()))
        mine.rename(tmp_path / f"{names[0]}.pid")
        time.sleep(60)
        (tmp_path / f"{names[0]}.done").write_text("drew to the end")  # had it not been ended
        return []

    def full_disk(*args):
        deadline = time.monotonic() + 30
        while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(agent.figures, "draw_figures", slow_draw)
    monkeypatch.setattr(agent.headless_guidance, "write_flight_logs", full_disk)
    with pytest.raises(OSError, match="No space left"):
        simulate(load_mission(FIVE), tmp_path)
    pids = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    assert len(pids) == 2 and os.getpid() not in pids
    deadline = time.monotonic() + 10
    while not all(gone(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert all(gone(p) for p in pids)
    assert not list(tmp_path.glob("*.done"))  # both were ended, neither drew to its end


def test_the_command_draws_on_two_cores_with_the_lean_import_what_one_plain_process_draws(
    tmp_path,
):
    """`cpf simulate` in a process of its own: it never imports matplotlib itself (its worker
    does, lean: `prepare` skips the Artist classes' docstring tables and `set` signatures) and
    the worker shares the five figures out with its helper; one process with a plain import
    draws the same five images from the run's logs, byte for byte."""
    import subprocess
    import sys

    two = tmp_path / "two"
    done, imported = simulate_apart(FIVE, two)
    assert done.returncode == 0, done.stderr
    assert not imported  # the worker's alone
    assert "cpf report" not in done.stdout  # nothing left to draw later
    drawn = json.loads((two / "summary.json").read_text())["figures"]
    assert drawn == [f"{n}.png" for n in NAMES] and set(HELPER_FIGURES) < set(NAMES)
    code = (
        "import sys\nfrom agent.figures import draw_figures, prepare\n"
        "from agent.report import load_logs\nfrom protocol.mission import load_mission\n"
        "if sys.argv[1] == 'lean':\n    prepare()\nelse:\n"
        "    m = load_mission(sys.argv[2])\n"
        "    print([p.name for p in draw_figures(m, load_logs(sys.argv[3], m), sys.argv[4])])\n"
        "import matplotlib.lines\nfrom agent.figures import LEAN_CHECKED\n"
        "print(int(matplotlib.__version_info__[:2] == LEAN_CHECKED))\n"
        "print(len(matplotlib.lines.Line2D.set.__doc__ or ''))\n"
    )
    docs = {}
    (tmp_path / "one").mkdir()
    for how in ("lean", "plain"):  # the lean one only imports: its doc is the check
        done = subprocess.run([sys.executable, "-c", code, how, str(FIVE), str(two),
                               str(tmp_path / "one")], capture_output=True, text=True,
                              timeout=120, cwd=ROOT)  # fmt: skip
        assert done.returncode == 0, done.stderr
        checked, docs[how] = map(int, done.stdout.split()[-2:])
    if checked:  # the release it was checked against: the lean import skips the tables
        assert docs["lean"] < docs["plain"]
    else:  # another: matplotlib imported as it comes
        assert docs["lean"] == docs["plain"]
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == sorted(drawn)
    for png in drawn:
        assert (tmp_path / "one" / png).read_bytes() == (two / png).read_bytes(), png


@pytest.mark.usefixtures("drawing_imported")
def test_without_a_process_to_fork_the_worker_draws_all_five(
        tmp_path, monkeypatch):  # fmt: skip
    """A machine out of processes (fork fails with EAGAIN) still gets its figures: the
    worker draws all five."""
    import agent.figures
    import agent.figureworker

    real_fork = os.fork

    def no_fork():
        if os.getpid() != parent:  # the figure worker: its helper cannot be had
            raise BlockingIOError(11, "Resource temporarily unavailable")
        return real_fork()

    parent = os.getpid()
    monkeypatch.setattr(agent.figureworker.os, "fork", no_fork)
    monkeypatch.setattr(agent.figures, "draw_figures",
                        lambda mission, logs, out, names=NAMES: _placeholders(out, names))
    summary = simulate(load_mission(FIVE), tmp_path / "figures")
    assert summary["figures"] == [f"{n}.png" for n in NAMES]
    assert all((tmp_path / "figures" / f"{n}.png").is_file() for n in NAMES)


def test_logs_that_cannot_be_sent_are_the_commands_message_and_the_worker_ends(tmp_path):
    from agent.figureworker import Painter

    painter = Painter(load_mission(FIVE), tmp_path)
    try:
        painter.draw({1: lambda: None})  # a lambda does not pickle
        said = painter.drawn()
    finally:
        painter.close()
    assert isinstance(said, str) and said.startswith("the logs could not be sent to it: ")
    assert not painter.proc.is_alive()


def test_a_command_killed_outright_leaves_no_figure_worker(tmp_path):
    """The command dies without a word (as on SIGKILL) while its worker waits for the logs:
    the worker sees its pipe close and exits, it is not left running under init."""
    import subprocess
    import sys

    code = (
        "import os, sys\nfrom agent.figureworker import Painter\n"
        "from protocol.mission import load_mission\n"
        "p = Painter(load_mission(sys.argv[1]), sys.argv[2])\n"
        "print(p.proc.pid, flush=True)\nos._exit(9)\n"
    )
    done = subprocess.run([sys.executable, "-c", code, str(FIVE), str(tmp_path)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert done.returncode == 9, done.stderr
    worker = int(done.stdout.split()[0])
    deadline = time.monotonic() + 30  # it may be importing matplotlib first
    while not gone(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert gone(worker)
