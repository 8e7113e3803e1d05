"""The report's figures (`agent.figures`): the five PNGs with their content, lines decimated
without changing what is drawn, and `cpf simulate` returning only once its figure worker has
drawn them (nothing drawn behind the user's back), or, with --no-figures, never importing
matplotlib."""

import json
import multiprocessing
import struct
from pathlib import Path

import numpy as np
import pytest
from agent_util import simulate_apart

from agent.commands.simulate import simulate
from agent.figures import decimated
from protocol.errors import ConfigError
from protocol.mission import load_mission

ROOT = Path(__file__).resolve().parents[1]
FIVE = ROOT / "tests" / "missions" / "five.toml"
NAMES = ("trajectories", "coordination_error", "gamma_dot", "path_following_error", "events")


@pytest.fixture(scope="module")
def drawing_imported() -> None:
    """matplotlib imported here once (what the figure worker imports first): the worker that
    `simulate` forks then inherits it instead of importing it again in every test (0.9 s of
    CPU each). That the command itself never imports it is tested in a process of its own
    (test_matplotlib_is_imported_only_by_the_figure_worker)."""
    from agent.figures import prepare

    prepare()


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


def test_decimated_keeps_every_columns_extremes_in_order():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 50.0, 20_000))
    y = np.cumsum(rng.normal(size=t.size))
    td, yd = decimated(t, y, columns=100)
    assert td.size <= 2 * 100 + 2 and np.all(np.diff(td) >= 0)
    assert (td[0], td[-1]) == (t[0], t[-1])
    edges = np.linspace(t[0], t[-1], 101)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        inside, kept = (t >= a) & (t < b), (td >= a) & (td < b)
        if inside.any():
            assert yd[kept].max() == y[inside].max() and yd[kept].min() == y[inside].min()
    short_t, short_y = t[:150], y[:150]
    assert decimated(short_t, short_y, columns=100)[0] is short_t


def test_no_figures_imports_no_matplotlib_and_says_how_to_draw_them_later(tmp_path):
    """`cpf simulate --no-figures` costs no matplotlib (with figures, the command does not
    import it either: its worker does, `test_figureworker`)."""
    done, imported = simulate_apart(FIVE, tmp_path, "--no-figures")
    assert done.returncode == 0, done.stderr
    assert not imported
    assert not (tmp_path / "trajectories.png").exists()
    assert "cpf report" in done.stdout  # says how to draw them later


@pytest.mark.usefixtures("drawing_imported")
def test_a_figure_worker_that_dies_is_named_with_its_exit_code(tmp_path, monkeypatch):
    """A worker killed while drawing (out of memory, a signal) fails the command with how it
    ended, and leaves no process behind."""
    import os

    import agent.figures

    monkeypatch.setattr(agent.figures, "draw_figures", lambda *a: os._exit(3))
    with pytest.raises(ConfigError, match=r"figure worker exited \(code 3\)"):
        simulate(load_mission(FIVE), tmp_path)
    assert multiprocessing.active_children() == []


@pytest.mark.usefixtures("drawing_imported")
def test_a_drawing_error_of_any_kind_is_the_commands_message(tmp_path, monkeypatch):
    import agent.figures

    def broken(*args):
        raise KeyError("gamma")

    monkeypatch.setattr(agent.figures, "draw_figures", broken)
    with pytest.raises(ConfigError, match="could not draw the figures: KeyError: 'gamma'"):
        simulate(load_mission(FIVE), tmp_path)
    assert multiprocessing.active_children() == []


@pytest.mark.usefixtures("drawing_imported")
def test_a_run_that_fails_draws_no_figures_and_leaves_no_worker(tmp_path, monkeypatch):
    """The logs cannot be written: the error is the command's, at once, with no figures of
    the failed run drawn behind it."""
    import agent.headless_guidance

    def full_disk(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(agent.headless_guidance, "write_flight_logs", full_disk)
    with pytest.raises(OSError, match="No space left"):
        simulate(load_mission(FIVE), tmp_path)
    assert multiprocessing.active_children() == []
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize("n", [1, 16])
@pytest.mark.usefixtures("drawing_imported")
def test_one_vehicle_and_many_get_their_figures_without_a_warning(tmp_path, n):
    """`cpf simulate` returns with its five figures drawn and no worker left. One vehicle has
    no pair to label and 16 have 120 pairs, a legend that would cover the plot: both draw the
    five figures (warnings are errors here, in the worker too)."""
    from agent.missiongen import parallel_mission

    mission = parallel_mission(load_mission(ROOT / "configs/missions/paper.toml"), n)
    summary = simulate(mission, tmp_path)
    assert summary["figures"] == [f"{name}.png" for name in NAMES]
    assert multiprocessing.active_children() == []
    sizes = {name: png_size(tmp_path / f"{name}.png") for name in NAMES}
    assert sizes["trajectories"] == (880, 715)
    assert sizes["coordination_error"] == sizes["gamma_dot"] == (880, 495)
    assert sizes["events"][0] == 880
    for name in NAMES:
        assert (tmp_path / f"{name}.png").stat().st_size > 15_000, name
    assert json.loads((tmp_path / "summary.json").read_text())["figures"] == summary["figures"]


def test_without_matplotlib_simulate_says_so_before_it_flies(tmp_path, monkeypatch):
    """The missing extra is named at once (`cpf` turns it into the pip line), not after a
    flight whose logs would then be written without their figures."""
    import importlib.util

    find_spec = importlib.util.find_spec

    def no_matplotlib(name, *args):
        return None if name == "matplotlib" else find_spec(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", no_matplotlib)
    with pytest.raises(ModuleNotFoundError) as err:
        simulate(load_mission(FIVE), tmp_path)
    assert err.value.name == "matplotlib"
    assert not list(tmp_path.iterdir())
    assert multiprocessing.active_children() == []
