"""`cpf simulate MISSION --out DIR`: fly a mission headless, faster than real time.

Runs `agent.headless.run_fleet` (real coordinators with the agent's guidance: the run-up
before t = 0, the e_PF integral correction and the braking after arrival; an in-memory bus;
the point-mass quadrotor or, with `--model rigidbody`, the bundled simulator's rigid-body
model) and `agent.report.write_report` on the flight logs it wrote: DIR gets summary.json,
flight-<id>.csv and the PNG figures. `--trigger`, `--h`, `--loss`, `--delay-s` and `--seed`
override the mission / bus so the event-triggered flight and the periodic baseline can be
compared; all of them are recorded in the summary. `--keepalive off` sends no keepalives (the
behaviour before them: a lost event is never repaired); `--keepalive FIRST_S:MAX_S[/L:LMAX]`
sets the backing-off repeats of the last event sample (agent.core.keepalive). Vehicles
reach p_d,i(0) + offset_i at t = 0 flying at the desired velocity after the agent's run-up
(the paper's mid-mission disturbance), or hovering there with `--start-at-rest` (the agent's
run_up_accel_m_s2 = 0). `--airframe` names the vehicles' airframe (sim.airframe; default PX4's
SIH quad) for either model.
wall_time_s counts the flight only: not writing the logs, nor the figures (`agent.figures`,
drawn from the same logs in memory by a worker process forked before the flight,
`agent.figureworker`, which imports matplotlib on the other core meanwhile and then draws on
both cores, with a helper of its own, while this one writes the logs and the summary; the
command waits for them). `--no-figures` imports neither matplotlib nor multiprocessing;
`cpf report MISSION DIR` draws the figures of such a run later.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

from agent.core.keepalive import (
    KEEPALIVE_BOUNDS_S,
    KEEPALIVE_FIRST_S,
    KEEPALIVE_LOSSY_FIRST_S,
    KEEPALIVE_LOSSY_MAX_INTERVAL_S,
    KEEPALIVE_MAX_INTERVAL_S,
    KEEPALIVE_OFF,
    KeepaliveSchedule,
    schedule_for,
)
from agent.options import add_renamed
from protocol.errors import ConfigError
from protocol.mission import Mission, load_mission


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--trigger", choices=("event", "periodic"), help="override trigger kind")
    add_renamed(
        parser, "--threshold-s", "--h", type=float, metavar="H", dest="threshold_s",
        help="a constant event-trigger threshold h in seconds (sets c1 = h, c2 = 0)",
    )  # fmt: skip
    parser.add_argument("--loss", type=float, default=0.0, help="message loss probability")
    parser.add_argument("--delay-s", type=float, default=0.0, help="bus delay (s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bus's random losses")
    parser.add_argument(
        "--keepalive",
        metavar="SCHEDULE",
        type=str,
        default=None,
        help="off (no repeats: a lost event is never repaired), FIRST_S:MAX_S (repeat each "
        "vehicle's last event sample FIRST_S after the event, then at doubling gaps up to MAX_S) "
        "or FIRST_S:MAX_S/LOSSY_FIRST_S:LOSSY_MAX_S (the second while the vehicle has seen a "
        f"loss); default {KEEPALIVE_FIRST_S:g}:{KEEPALIVE_MAX_INTERVAL_S:g}/"
        f"{KEEPALIVE_LOSSY_FIRST_S:g}:{KEEPALIVE_LOSSY_MAX_INTERVAL_S:g}",
    )
    parser.add_argument(
        "--start-at-rest",
        action="store_true",
        help="vehicles start from the hover at p_d(0) + offset instead of a run-up onto it",
    )
    parser.add_argument(
        "--model",
        choices=tuple(MODELS),
        default="pointmass",
        help="vehicle model: PX4-like translational point mass (fast) or the bundled "
        "simulator's rigid-body quadrotor",
    )
    parser.add_argument(
        "--airframe",
        metavar="NAME",
        help="the vehicles' airframe (as `cpf sim --airframe`; default px4-sih-quad, PX4's SIH "
        "quad; lowdrag: the earlier airframe that outruns PX4, for the paper's own geometry)",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _pointmass(airframe: str | None):
    from sim.pointmass import PointMass, PointMassParams

    return PointMass(PointMassParams.for_airframe(airframe))


def _rigidbody(airframe: str | None):
    from sim.rigidbody import RigidBodyModel

    return RigidBodyModel(airframe=airframe)


MODELS = {"pointmass": _pointmass, "rigidbody": _rigidbody}


def apply_overrides(mission: Mission, trigger: str | None, h: float | None) -> Mission:
    trig = mission.trigger
    if trigger is not None:
        trig = dataclasses.replace(trig, kind=trigger)
    if h is not None:
        if not (math.isfinite(h) and h > 0):
            raise ConfigError(f"--threshold-s: must be a positive number of seconds, got {h!r}")
        trig = dataclasses.replace(trig, c1=h, c2=0.0)
    return dataclasses.replace(mission, trigger=trig)


def parse_keepalive(text: str | None) -> KeepaliveSchedule | None:
    """--keepalive's value: None (the mission's schedule), "off", "FIRST_S:MAX_S" (one schedule
    whatever the loss) or "FIRST_S:MAX_S/LOSSY_FIRST_S:LOSSY_MAX_S" (the sparse and the dense
    schedule, the default hold and miss factor)."""
    if text is None:
        return None
    if text.strip().lower() == "off":
        return KEEPALIVE_OFF
    lo, hi = KEEPALIVE_BOUNDS_S
    try:
        pairs = [tuple(float(x) for x in part.split(":")) for part in text.split("/")]
    except ValueError:
        pairs = []
    if not (1 <= len(pairs) <= 2 and all(len(p) == 2 and lo <= p[0] <= p[1] <= hi
                                         for p in pairs)):  # fmt: skip
        raise ConfigError(
            f"--keepalive: off, FIRST_S:MAX_S or FIRST_S:MAX_S/LOSSY_FIRST_S:LOSSY_MAX_S "
            f"seconds, each {lo:g} <= FIRST_S <= MAX_S <= {hi:g}; got {text!r}"
        )
    if len(pairs) == 1:
        return KeepaliveSchedule.fixed(*pairs[0])
    return KeepaliveSchedule(*pairs[0], *pairs[1])


def keepalive_summary(schedule: KeepaliveSchedule) -> dict | None:
    """How a summary records the schedule: its parameters, None when off."""
    if not schedule.enabled:
        return None
    out = {f.name: float(getattr(schedule, f.name)) for f in dataclasses.fields(schedule)}
    return {k: (v if math.isfinite(v) else None) for k, v in out.items()}


def _checked(loss: float, delay_s: float, seed: int, airframe: str | None) -> str:
    if not (math.isfinite(loss) and 0.0 <= loss < 1.0):
        raise ConfigError(f"--loss: must be within [0, 1), got {loss!r}")
    if seed < 0:
        raise ConfigError(f"--seed: must be a non-negative integer, got {seed}")
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ConfigError(f"--delay-s: must be a non-negative number of seconds, got {delay_s!r}")
    from sim.airframe import airframe as named_airframe

    try:
        return named_airframe(airframe).name
    except ConfigError as exc:
        raise ConfigError(f"--airframe: {exc}") from None


def _fly(mission, out, loss, delay_s, seed, start_moving, model, airframe, keep_logs=False,
         keepalive=None):  # fmt: skip
    """(the run, the summary's extras) of one headless flight."""
    from agent.headless import run_fleet
    from agent.runtime.config import FlightTuning

    airframe_name = _checked(loss, delay_s, seed, airframe)
    keepalive = schedule_for(mission.trigger) if keepalive is None else keepalive
    run = run_fleet(
        mission,
        out,
        loss=loss,
        delay_s=delay_s,
        seed=seed,
        model=MODELS[model](airframe),
        tuning=FlightTuning() if start_moving else FlightTuning(run_up_accel_m_s2=0.0),
        keep_logs=keep_logs,
        keepalive=keepalive,
    )
    return run, _extra(mission, run, model, airframe_name, start_moving, keepalive)


def _extra(mission: Mission, run, model: str, airframe_name: str, start_moving: bool,
           keepalive: KeepaliveSchedule) -> dict:  # fmt: skip
    t = mission.trigger
    return {
        "seed": run.seed,
        "loss": run.loss,
        "delay_s": run.delay_s,
        "messages_lost": run.messages_lost,
        "h": {"c1": t.c1, "c2": t.c2, "c3": t.c3} if t.kind == "event" else None,
        "rate_hz": mission.rate_hz,
        "vehicle_model": model,
        "airframe": airframe_name,
        "start": "moving" if start_moving else "rest",
        "keepalive": keepalive_summary(keepalive),
    }


def simulate_batch_in_memory(
    missions: list[Mission],
    buses: list[tuple[float, float, int]],
    keepalives: list[KeepaliveSchedule | None] | None = None,
) -> list[dict]:
    """`simulate_in_memory` of each (mission, (loss, delay_s, seed)), flown as one batch
    (agent.headless.run_batch: one geometry; the point mass, the default airframe, moving
    start); each summary is that of the run alone but its wall time, the batch's shared."""
    from agent.headless import run_batch

    name = ""
    for loss, delay_s, seed in buses:
        name = _checked(loss, delay_s, seed, None)
    kas = [schedule_for(m.trigger) if ka is None else ka
           for m, ka in zip(missions, keepalives or [None] * len(missions), strict=True)]
    runs = run_batch(missions, buses, model=MODELS["pointmass"](None), keepalives=kas)
    return [_summary(m, r, _extra(m, r, "pointmass", name, True, ka))
            for m, r, ka in zip(missions, runs, kas, strict=True)]  # fmt: skip


def simulate(
    mission: Mission,
    out: Path,
    *,
    loss: float = 0.0,
    delay_s: float = 0.0,
    seed: int = 0,
    start_moving: bool = True,
    figures: bool = True,
    model: str = "pointmass",
    airframe: str | None = None,
    keepalive: KeepaliveSchedule | None = None,
) -> dict:
    Path(out).mkdir(parents=True, exist_ok=True)
    # The figure worker starts first (before this process imports the flight's modules), so
    # that it imports matplotlib on the other core while this process flies; it draws from
    # the logs it is sent while this one writes them and the summary, and this function
    # returns only once it has drawn (or failed).
    painter = None
    if figures:
        from agent.figureworker import Painter

        painter = Painter(mission, Path(out))
    try:
        from agent.headless_guidance import write_flight_logs
        from agent.report import TRUTH_FILE, truth_separation

        run, extra = _fly(mission, None, loss, delay_s, seed, start_moving, model, airframe,
                          True, keepalive)  # fmt: skip
        if painter is not None:
            painter.draw(run.logs)
        write_flight_logs(Path(out), run.logs)
        truth = Path(out) / TRUTH_FILE
        if truth.is_file():
            extra = {**truth_separation(truth, mission), **extra}
        summary = _summary(mission, run, extra)
        if painter is not None:
            drawn = painter.drawn()
            if isinstance(drawn, str):
                raise ConfigError(f"--out {out}: could not draw the figures: {drawn}")
            summary["figures"] = drawn
    finally:
        if painter is not None:
            painter.close()
    (Path(out) / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _summary(mission: Mission, run, extra: dict) -> dict:
    from agent.report import summarize

    return summarize(
        mission,
        run.logs,
        trigger=mission.trigger.kind,
        sim_time_s=run.sim_time_s,
        wall_time_s=run.wall_time_s,
        extra=extra,
    )


def simulate_in_memory(
    mission: Mission,
    *,
    loss: float = 0.0,
    delay_s: float = 0.0,
    seed: int = 0,
    start_moving: bool = True,
    model: str = "pointmass",
    airframe: str | None = None,
    keepalive: KeepaliveSchedule | None = None,
) -> dict:
    """The summary `simulate` would write, from the logs in memory (nothing written)."""
    run, extra = _fly(mission, None, loss, delay_s, seed, start_moving, model, airframe, True,
                      keepalive)  # fmt: skip
    return _summary(mission, run, extra)


def run(args: argparse.Namespace) -> int:
    mission = apply_overrides(load_mission(args.mission), args.trigger, args.threshold_s)
    keepalive = parse_keepalive(args.keepalive)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot create directory: {exc.strerror}") from None
    s = simulate(
        mission,
        args.out,
        loss=args.loss,
        delay_s=args.delay_s,
        seed=args.seed,
        start_moving=not args.start_at_rest,
        figures=not args.no_figures,
        model=args.model,
        airframe=args.airframe,
        keepalive=keepalive,
    )
    print(
        f"{s['mission']} ({s['trigger']}): arrival mean {s['arrival_mean_s']} s, "
        f"spread {s['arrival_spread_s']} s, messages {s['messages_sent']} "
        f"({100 * (s['message_ratio'] or 0):.2f} % of periodic) + keepalives "
        f"{s['keepalives_sent']} ({100 * (s['keepalive_ratio'] or 0):.2f} %), "
        f"{s['realtime_factor']}x real time"
    )
    print(f"wrote {args.out}/summary.json, flight-<id>.csv" + (
        ", *.png" if "figures" in s else f" (figures: cpf report {args.mission} {args.out})"))
    return 0
