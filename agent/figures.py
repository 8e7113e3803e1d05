"""The report's PNG figures, drawn cheaply: what `agent.report.draw_figures` writes.

trajectories.png (desired solid, flown dotted, start and end points), coordination_error.png
(γ_i − γ_j of every pair on the common grid), gamma_dot.png (γ̇_i against γ̇_d),
path_following_error.png (‖e_PF‖, dashed after arrival) and events.png (the transmission
instants, keepalives in grey).

Why it is faster (0.55-0.75 s of CPU for the five on the paper mission, 0.87-0.99 s before;
measured side by side at load averages 5-7): matplotlib's object API on Agg canvases without
pyplot (no figure manager, no pyplot import; the three wide figures share one canvas),
fixed margins instead of `tight_layout` (which lays out every text twice), lines decimated to
the pixel columns they cover (min and max of each column: the same picture), the start and end
points as one scatter each, and PNGs compressed at zlib level 1 (about 1.5× the bytes of level
6, a fraction of its time). matplotlib is imported here only, when a figure is drawn; the
figure worker's `prepare` imports it without the Artist classes' self-documentation (half of
the import). `draw_figures` draws any of the five, each the same image whichever others are
drawn beside it, so that two processes can share them out.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np

from agent.core.coordination import vehicle_trajectory
from agent.flightlog import FlightLog
from protocol.mission import Mission

DPI = 110
PNG = {"compress_level": 1}
WIDE = (8.0, 4.5)  # inches: 880 × 495 pixels at DPI
MARGINS = {"left": 0.085, "right": 0.985, "bottom": 0.115, "top": 0.925}
LEGEND_MAX = 12  # entries: a longer legend covers the plot (and takes seconds to place)


def decimated(t: np.ndarray, y: np.ndarray, columns: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) with at most two points per one of `columns` equal slices of t's span: each
    slice's minimum and maximum in their order, so a line drawn at that many pixel columns
    looks the same. Short series (and NaNs) come back as they are."""
    n = t.size
    if n <= 2 * columns or not np.isfinite(y).all():
        return t, y
    edges = np.linspace(float(t[0]), float(t[-1]), columns + 1)
    start = np.unique(np.searchsorted(t, edges[:-1], side="left"))
    start = start[start < n]
    lengths = np.diff(np.append(start, n))
    col = np.repeat(np.arange(start.size), lengths)  # each sample's column
    order = np.lexsort((y, col))  # by column, then by value
    last = np.cumsum(lengths) - 1
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    keep[order[start]] = True  # each column's minimum
    keep[order[last]] = True  # and maximum
    return t[keep], y[keep]


def _figure(size: tuple[float, float]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, pil_kwargs=PNG)
    return path


FIGURES = ("trajectories", "coordination_error", "gamma_dot", "path_following_error", "events")


def draw_figures(mission: Mission, logs: dict[int, FlightLog], out_dir: str | Path,
                 names: tuple[str, ...] = FIGURES) -> list[Path]:  # fmt: skip
    """The figures `names` (of FIGURES; default all five) into `out_dir`, in FIGURES' order;
    their paths. Each is the same image whichever others are drawn beside it."""
    unknown = set(names) - set(FIGURES)
    if unknown:
        raise ValueError(f"no such figures: {sorted(unknown)}")
    out = Path(out_dir)
    ids = [i for i in mission.ids if i in logs]
    colours = {i: f"C{k % 10}" for k, i in enumerate(ids)}
    paths = []
    wide = None  # one canvas for the three wide figures: its renderer's text metrics are reused
    for name in (n for n in FIGURES if n in names):
        if name in _WIDE:
            wide = _figure(WIDE) if wide is None else wide
            _WIDE[name](mission, logs, ids, colours, _wide_axes(wide))
            paths.append(_save(wide, out / f"{name}.png"))
        elif name == "trajectories":
            paths.append(_trajectories(mission, logs, ids, colours, out / f"{name}.png"))
        else:
            paths.append(_events(logs, ids, colours, out / f"{name}.png"))
    return paths


def _coordination_error(mission: Mission, logs, ids, colours, ax) -> None:
    from agent.report import _grid, _on_grid

    grid = _grid(logs, mission.rate_hz)
    gam = {i: _on_grid(logs[i], "gamma", grid) for i in ids}
    for a, b in itertools.combinations(ids, 2):
        ax.plot(*decimated(grid, gam[a] - gam[b]), lw=1, label=f"γ{a} − γ{b}")
    ax.axhline(0.0, color="k", lw=0.5)
    _label(ax, "γi − γj (s)", "Coordination errors", ncol=5, fontsize=7)


def _gamma_dot(mission: Mission, logs, ids, colours, ax) -> None:
    for i in ids:
        ax.plot(*decimated(logs[i]["t_s"], logs[i]["gamma_dot"]), color=colours[i], lw=1,
                label=f"γ̇{i}")  # fmt: skip
    first = logs[ids[0]]
    ax.plot(*decimated(first["t_s"], first["gamma_dot_d"]), "k--", lw=1.5, label="γ̇d")
    _label(ax, "γ̇ (s/s)", "Pace γ̇i against the desired pace γ̇d", ncol=3, fontsize=8)


def _path_following_error(mission: Mission, logs, ids, colours, ax) -> None:
    top = 0.0
    for i in ids:
        t, e, done = logs[i]["t_s"], logs[i]["e_pf_m"], logs[i]["arrived"] > 0.5
        ax.plot(*decimated(t[~done], e[~done]), color=colours[i], lw=1, label=f"vehicle {i}")
        ax.plot(*decimated(t[done], e[done]), color=colours[i], lw=1, ls="--", alpha=0.35)
        top = max(top, float(np.nanmax(e[~done])) if (~done).any() else 0.0)
    if top > 0:
        ax.set_ylim(-0.03 * top, 1.15 * top)
    _label(ax, "‖e_PF‖ (m)",
           "Path-following errors (dashed: braking onto the final point after arrival)",
           fontsize=8)  # fmt: skip


_WIDE = {"coordination_error": _coordination_error, "gamma_dot": _gamma_dot,
         "path_following_error": _path_following_error}  # fmt: skip


def _events(logs, ids, colours, path: Path) -> Path:
    from agent.report import _event_times, _keepalive_times

    height = 0.5 * len(ids) + 1.8
    fig = _figure((8.0, height))
    fig.subplots_adjust(left=0.14, right=0.985, bottom=0.55 / height, top=1.0 - 0.4 / height)
    ax = fig.add_subplot()
    counts, repeats = [], []
    for i in ids:
        ev, ka = _event_times(logs[i]), _keepalive_times(logs[i])
        counts.append(ev.size)
        repeats.append(ka.size)
        ax.scatter(ev, np.full(ev.size, i), marker="|", s=140, color=colours[i])
        ax.scatter(ka, np.full(ka.size, i - 0.25), marker="|", s=40, color="0.55")
    ax.set_yticks(ids, [f"{i} ({c}" + (f" + {k}" if k else "") + ")"
                        for i, c, k in zip(ids, counts, repeats, strict=True)])  # fmt: skip
    ax.set_ylim(min(ids) - 0.7, max(ids) + 0.7)
    ax.set_xlim(min(float(logs[i]["t_s"][0]) for i in ids),
                max(float(logs[i]["t_s"][-1]) for i in ids))  # fmt: skip
    ax.set_xlabel("mission time t (s)")
    ax.set_ylabel("vehicle (events + keepalives)" if any(repeats) else "vehicle (events)")
    ax.set_title("Event-triggered transmission instants" + (
        " (grey: keepalives)" if any(repeats) else ""), y=1.0)  # fmt: skip
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


def _wide_axes(fig):
    """`fig` cleared (which resets its margins) to one axes at the wide figures' margins."""
    fig.clear()
    fig.subplots_adjust(**MARGINS)
    return fig.add_subplot()


def _label(ax, ylabel: str, title: str, **legend) -> None:
    """A wide figure's labels, grid and legend (none beyond LEGEND_MAX entries, none without
    any: one vehicle has no pairs)."""
    ax.set_xlabel("mission time t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, y=1.0)
    ax.grid(alpha=0.3)
    _legend(ax, **legend)


def _legend(ax, **kwargs) -> None:
    if 0 < len(ax.get_legend_handles_labels()[1]) <= LEGEND_MAX:
        ax.legend(**kwargs)


def _trajectories(mission: Mission, logs, ids, colours, path: Path) -> Path:
    fig = _figure((8.0, 6.5))  # matplotlib.projections has registered "3d" on import
    ax = fig.add_subplot(projection="3d")
    tt = np.linspace(0.0, mission.duration_s, 300)
    starts, ends = [], []
    for i in ids:
        pd = vehicle_trajectory(mission, i).position(tt)
        ax.plot(pd[:, 0], pd[:, 1], pd[:, 2], "-", color=colours[i], label=f"vehicle {i}")
        p = logs[i].pos_enu_m()
        step = max(1, len(p) // 600)  # 0.02 s ticks: ~2 per dot of the dotted line
        p = np.vstack([p[::step], p[-1:]])
        ax.plot(p[:, 0], p[:, 1], p[:, 2], ":", color=colours[i], lw=2)
        starts.append(pd[0])
        ends.append(pd[-1])
    s, e = np.array(starts), np.array(ends)
    ax.scatter(s[:, 0], s[:, 1], s[:, 2], color="tab:blue", s=18, depthshade=False)
    ax.scatter(e[:, 0], e[:, 1], e[:, 2], color="tab:red", s=18, depthshade=False)
    ax.set_xlabel("east x (m)")
    ax.set_ylabel("north y (m)")
    ax.set_zlabel("up z (m)")
    ax.set_title("Trajectories: desired (solid), flown (dotted)")
    _legend(ax, loc="upper left", fontsize=8)
    fig.subplots_adjust(left=0.0, right=0.95, bottom=0.05, top=0.93)
    return _save(fig, path)


def prepare() -> None:
    """Import what drawing needs (matplotlib's Figure, its Agg canvas and, through
    matplotlib.projections, the 3d axes): the figure worker calls it while the flight runs.
    Lean (`_lean_artists`): half of matplotlib's import is its Artist classes documenting
    themselves, which no figure shows. That holds for the whole process that calls it first:
    the figure worker, `cpf fleet` (its report thread), a test process."""
    import sys

    if "matplotlib.lines" not in sys.modules:  # its artists not yet defined
        _lean_artists()
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401


LEAN_CHECKED = (3, 11)  # the matplotlib (major, minor) `_lean_artists` was checked against


def _lean_artists() -> None:
    """Have the Artist classes matplotlib defines from now on skip writing their property
    tables into docstrings (`matplotlib.artist.kwdoc`, for each class and each docstring that
    names one) and the keyword signature of their `set` (an introspection of every method):
    half of its import's CPU (0.96 G instructions instead of 1.94 G with matplotlib 3.11), the
    same figures byte for byte. Only for the matplotlib release it was checked against
    (LEAN_CHECKED; `tests/test_figureworker.py` compares the PNGs of both imports), and each
    part only where it still has it: another release is imported as it comes."""
    import matplotlib

    if tuple(matplotlib.__version_info__[:2]) != LEAN_CHECKED:
        return
    import matplotlib.artist

    if callable(getattr(matplotlib.artist, "kwdoc", None)):
        matplotlib.artist.kwdoc = _no_kwdoc
    artist: Any = matplotlib.artist.Artist
    if callable(getattr(artist, "_update_set_signature_and_docstring", None)):
        artist._update_set_signature_and_docstring = classmethod(_plain_set)


def _no_kwdoc(artist) -> str:
    return "Properties: see the matplotlib documentation."


def _plain_set(cls) -> None:
    """A subclass's `set` as matplotlib makes it, with neither its keyword signature nor its
    docstring's table (the flag says it is matplotlib's own, for its subclasses)."""
    cls.set._autogenerated_signature = True
