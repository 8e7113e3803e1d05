"""Monte Carlo and parameter sweeps of headless flights over every core.

A sweep spec (TOML) names lists of values per axis; the runs are the Cartesian product of the
axes, each repeated for every seed. Every run is `cpf simulate` with those parameters, flown
in memory (`agent.commands.simulate.simulate_in_memory`: the same flight and summary, no files),
one row of the table per run. The periodic baseline is the axis `trigger = ["event",
"periodic"]`; its runs ignore h and repeat nothing, so neither the h axes nor the keepalive
axis are multiplied into it.

    [sweep]
    seeds = 20                  # 0..19, or a list of seeds; the bus's losses and random offsets
    trigger = ["event", "periodic"]
    c1 = [0.01, 0.03, 0.1]      # h(t) = c1 + c2 e^(−c3 t), seconds, 1/s
    c2 = [0.0]
    c3 = [0.0]
    a = [3.75]                  # gains; absent: the mission's
    b = [4.82]
    k_pf = [1.5]
    eta = [12.0]
    loss = [0.0, 0.3]           # message loss probability, in [0, 1)
    delay_s = [0.0]             # bus delay, seconds
    offset_sigma_m = [0.0]      # random extra initial offset per vehicle (east, north), metres
    keepalive = ["default", "off", "0.5:4"]   # `cpf simulate --keepalive` values; absent: default

Each run's seed seeds the bus and, with offset_sigma_m > 0, the offsets
(numpy default_rng([seed, 1])); both are recorded in the row.

Public API:
    load_spec(path) -> SweepSpec     (ConfigError naming file and key on anything wrong)
    runs(spec, mission) -> list[dict]     the parameters of every run
    run_one(mission, params) -> dict      one row: the parameters and the summary's figures
    run_many(mission, [params]) -> [dict]   runs flown side by side as one vectorised batch
    sweep(mission, spec, workers) -> list[dict]   batches of up to BATCH runs over the workers
    write_csv(path, rows),  draw_tradeoff(rows, path)
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
import multiprocessing
import tomllib
from pathlib import Path

import numpy as np

from protocol.errors import ConfigError
from protocol.mission import Mission

NUMBER_AXES = ("c1", "c2", "c3", "a", "b", "k_pf", "eta", "loss", "delay_s", "offset_sigma_m")
H_AXES = ("c1", "c2", "c3")
FIGURES = (
    "arrival_mean_s",
    "arrival_spread_s",
    "coordination_error_at_arrival_s",
    "max_coordination_error_s",
    "settle_s",
    "messages_sent",
    "message_ratio",
    "messages_lost",
    "keepalives_sent",
    "messages_total",
    "messages_total_ratio",
    "max_path_following_error_m",
    "min_separation_m",
    "sim_time_s",
    "wall_time_s",
)
COLUMNS = ("run", "seed", "trigger", "keepalive", *NUMBER_AXES, *FIGURES)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    seeds: tuple[int, ...] = (0,)
    trigger: tuple[str, ...] = ("event",)
    axes: tuple[tuple[str, tuple[float, ...]], ...] = ()  # only the axes the spec names
    keepalive: tuple[str, ...] = ("default",)


def _numbers(where: str, key: str, value) -> tuple[float, ...]:
    given = value if isinstance(value, list) else [value]
    if not given or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in given):
        raise ConfigError(f"{where}: {key} must be a number or a non-empty list of numbers")
    vals = tuple(float(v) for v in given)
    bad = [v for v in vals if not math.isfinite(v)]
    low = {"loss", "delay_s", "offset_sigma_m", "c1", "c2", "c3", "k_pf"}
    if bad or (key in low and min(vals) < 0) or (key == "loss" and max(vals) >= 1.0):
        raise ConfigError(f"{where}: {key} = {list(vals)} out of range")
    if key in ("a", "b", "eta") and min(vals) <= 0 or key == "c1" and min(vals) <= 0:
        raise ConfigError(f"{where}: {key} must be positive, got {list(vals)}")
    return vals


def parse_spec(data: dict, where: str) -> SweepSpec:
    table = data.get("sweep")
    if not isinstance(table, dict) or set(data) != {"sweep"}:
        extra = sorted(set(data) - {"sweep"})
        raise ConfigError(f"{where}: needs exactly one [sweep] table" + (
            f", not {extra}" if extra else ""))  # fmt: skip
    unknown = sorted(set(table) - {"seeds", "trigger", "keepalive", *NUMBER_AXES})
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} in [sweep]")
    seeds = table.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool) and 1 <= seeds <= 1_000_000:
        seeds = tuple(range(seeds))
    elif (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(
            s, bool) and s >= 0 for s in seeds)):  # fmt: skip
        seeds = tuple(seeds)
    else:
        raise ConfigError(f"{where}: seeds must be a count ≥ 1 or a list of seeds ≥ 0")
    trig = table.get("trigger", ["event"])
    trig = trig if isinstance(trig, list) else [trig]
    if not trig or any(t not in ("event", "periodic") for t in trig):
        raise ConfigError(f'{where}: trigger must be "event", "periodic" or a list of them')
    axes = tuple((k, _numbers(where, k, table[k])) for k in NUMBER_AXES if k in table)
    kas = table.get("keepalive", ["default"])
    kas = kas if isinstance(kas, list) else [kas]
    if not kas or not all(isinstance(k, str) for k in kas):
        raise ConfigError(f"{where}: keepalive must be a string or a non-empty list of strings")
    for k in kas:
        try:
            _schedule(k)
        except ConfigError as exc:
            raise ConfigError(f"{where}: keepalive {k!r}: {exc}") from None
    return SweepSpec(seeds, tuple(dict.fromkeys(trig)), axes, tuple(dict.fromkeys(kas)))


def _schedule(text: str):
    from agent.commands.simulate import parse_keepalive

    return parse_keepalive(None if text == "default" else text)


def load_spec(path: str | Path) -> SweepSpec:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read sweep spec: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_spec(data, str(path))


def runs(spec: SweepSpec, mission: Mission) -> list[dict]:
    t, g = mission.trigger, mission.gains
    base = {"c1": t.c1, "c2": t.c2, "c3": t.c3, "a": g.a, "b": g.b, "k_pf": g.k_pf,
            "eta": g.eta, "loss": 0.0, "delay_s": 0.0, "offset_sigma_m": 0.0}  # fmt: skip
    axes = dict(spec.axes)
    out: list[dict] = []
    for trig in spec.trigger:
        names = [k for k in NUMBER_AXES if k in axes and not (trig == "periodic" and k in H_AXES)]
        for combo in itertools.product(*(axes[k] for k in names)):
            kas = spec.keepalive if trig == "event" else spec.keepalive[:1]  # nothing to repeat
            for ka, seed in itertools.product(kas, spec.seeds):
                p = {**base, **dict(zip(names, combo, strict=True)), "trigger": trig,
                     "keepalive": ka, "seed": seed}  # fmt: skip
                out.append({"run": len(out), **p})
    return out


def mission_for(mission: Mission, p: dict) -> Mission:
    trig = dataclasses.replace(mission.trigger, kind=p["trigger"], c1=p["c1"], c2=p["c2"],
                               c3=p["c3"])  # fmt: skip
    gains = dataclasses.replace(mission.gains, a=p["a"], b=p["b"], k_pf=p["k_pf"], eta=p["eta"])
    vehicles = mission.vehicles
    if p["offset_sigma_m"] > 0:
        rng = np.random.default_rng([p["seed"], 1])
        extra = rng.normal(0.0, p["offset_sigma_m"], (len(vehicles), 2))
        vehicles = tuple(
            dataclasses.replace(v, initial_offset_enu_m=(v.initial_offset_enu_m[0] + float(e[0]),
                                v.initial_offset_enu_m[1] + float(e[1]), v.initial_offset_enu_m[2]))
            for v, e in zip(vehicles, extra, strict=True))  # fmt: skip
    return dataclasses.replace(mission, trigger=trig, gains=gains, vehicles=vehicles)


def run_one(mission: Mission, p: dict) -> dict:
    return run_many(mission, [p])[0]


def run_many(mission: Mission, ps: list[dict]) -> list[dict]:
    """Rows of runs flown side by side as one vectorised batch (each as it would fly alone)."""
    from agent.commands.simulate import simulate_batch_in_memory

    missions = [mission_for(mission, p) for p in ps]
    summaries = simulate_batch_in_memory(missions, [(p["loss"], p["delay_s"], p["seed"])
                                                    for p in ps],
                                         [_schedule(p.get("keepalive", "default"))
                                          for p in ps])  # fmt: skip
    return [{**p, **{k: s.get(k) for k in FIGURES}} for p, s in zip(ps, summaries, strict=True)]


_MISSION: Mission | None = None
BATCH = 12  # runs per vectorised batch (60 point masses for the paper mission)


def _init(mission: Mission) -> None:
    global _MISSION
    _MISSION = mission


def _work(ps: list[dict]) -> list[dict]:
    assert _MISSION is not None
    return run_many(_MISSION, ps)


def sweep(mission: Mission, spec: SweepSpec, workers: int) -> list[dict]:
    jobs = runs(spec, mission)
    size = max(1, min(BATCH, -(-len(jobs) // workers)))
    batches = [jobs[i : i + size] for i in range(0, len(jobs), size)]
    if workers <= 1 or len(batches) == 1:
        return [row for b in batches for row in run_many(mission, b)]
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(workers, initializer=_init, initargs=(mission,)) as pool:
        return [row for rows in pool.imap(_work, batches) for row in rows]


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else r[k] for k in COLUMNS})


def draw_tradeoff(rows: list[dict], path: Path) -> Path:
    """Messages sent against the coordination error at arrival and the arrival spread, every
    run a point, the event-triggered runs coloured by c1 and the periodic baseline in black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    ev = [r for r in rows if r["trigger"] == "event"]
    per = [r for r in rows if r["trigger"] == "periodic"]
    for ax, key, label in ((axes[0], "coordination_error_at_arrival_s", "coordination error "
                            "at first arrival (s)"), (axes[1], "arrival_spread_s",
                            "arrival spread (s)")):  # fmt: skip
        for group, style in ((ev, {}), (per, {"color": "k", "marker": "s"})):
            pts = [(r["messages_total"], r[key], r["c1"]) for r in group if r[key] is not None]
            if not pts:
                continue
            x, y, c = (np.array(v, dtype=float) for v in zip(*pts, strict=True))
            if style:
                ax.scatter(x, y, s=14, label="periodic baseline", **style)
            else:
                norm = LogNorm(c.min(), c.max()) if c.min() > 0 and c.max() > c.min() else None
                sc = ax.scatter(x, y, c=c, s=12, cmap="viridis", norm=norm,
                                label="event-triggered")  # fmt: skip
                fig.colorbar(sc, ax=ax, label="c1 (s)")
        ax.set_xscale("log")
        ax.set_xlabel("messages sent per flight (events and keepalives)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Messages against coordination: event trigger and periodic baseline")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
