"""`cpf mission status MISSION --connect EP`: the operator's view of a fleet, live over the bus.

It listens to what every agent publishes anyway: STATUS/READY on `cpf/<m>/<id>/status` (about
once a second: lifecycle phase, γ, γ̇, mission time, arrived/holding flags), the event-triggered
state on `cpf/<m>/<id>/state` (fresher γ while coordinating) and the liveliness tokens. Records
are authenticated with the mission's key like an agent does (a wrong key shows as refused
records, never as data). One row per vehicle of the mission: phase, γ, γ̇, mission time,
last-heard age, messages heard, the longest silence between two messages (a link cut shows
there), and whether its liveliness token is held; under the table the γ spread of the
coordinating vehicles, each γ carried forward to now with its γ̇. A warning line when a vehicle
goes quiet (nothing for `--quiet-s`), drops out (token gone: agent exited or its link to the
bus broke), or comes back. The path-following error e_PF is not on the wire (STATUS carries
no such field); it is in each agent's flight log.

Live: the table every `--every-s` until Ctrl-C. `--once`: listen `--watch-s`, print one table
and exit 0 if every vehicle was heard within `--quiet-s`, else 1.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from dataclasses import dataclass, field

from agent import logs
from agent.runtime.bus import ZenohBus, ZenohSettings
from agent.runtime.tls import refused_at_start
from protocol import keys
from protocol.errors import ConfigError
from protocol.lifecycle import Phase
from protocol.wire import FLAG_ARRIVED, FLAG_HOLDING, Kind, Message, Receiver

PROG = "cpf mission status"
log = logs.get("mission.status")  # on the terminal as `cpf mission status: ...`


def add_status_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("status")
    group.add_argument(
        "--once", action="store_true", help="listen --watch-s, print one table and exit"
    )
    group.add_argument(
        "--watch-s", type=float, default=3.0, help="how long --once listens (default 3)"
    )
    group.add_argument(
        "--quiet-s",
        type=float,
        default=3.0,
        help="a vehicle not heard for this long is reported quiet (default 3)",
    )
    group.add_argument("--every-s", type=float, default=1.0, help="live table period")


def phase_code(message: Message) -> int:
    """The lifecycle code a STATUS/READY record carries (READY records: Phase.READY)."""
    return int(Phase.READY) if message.kind is Kind.READY else message.state_code


def phase_name(message: Message) -> str:
    try:
        return Phase(phase_code(message)).name
    except ValueError:
        return f"state {message.state_code}"


@dataclass
class VehicleView:
    """What the operator knows about one vehicle."""

    vehicle: int
    phase: str = "-"
    code: int | None = None  # the lifecycle code of `phase` (protocol.lifecycle.Phase)
    flags: int = 0
    gamma: float | None = None
    gamma_dot: float | None = None
    t_s: float | None = None
    heard_s: float | None = None  # monotonic time of the last accepted record
    messages: int = 0
    events: int = 0  # event-triggered (γ, γ̇) records heard from it
    max_gap_s: float = 0.0
    alive: bool = False
    quiet: bool = False
    ever_alive: bool = False

    def heard(self, message: Message, now_s: float) -> None:
        if self.heard_s is not None:
            self.max_gap_s = max(self.max_gap_s, now_s - self.heard_s)
        self.heard_s = now_s
        self.messages += 1
        self.events += message.kind is Kind.EVENT
        if message.kind in (Kind.STATUS, Kind.READY):
            self.phase, self.flags = phase_name(message), message.flags
            self.code = phase_code(message)
        if message.t_s >= 0:  # before START a STATUS carries t_s = -1 and no γ yet
            self.gamma, self.gamma_dot, self.t_s = message.gamma, message.gamma_dot, message.t_s
        elif message.kind in (Kind.STATUS, Kind.READY):
            self.gamma = self.gamma_dot = self.t_s = None


@dataclass
class FleetView:
    ids: tuple[int, ...]
    quiet_s: float
    vehicles: dict[int, VehicleView] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    logger: logging.Logger = field(default=log, repr=False)  # where warnings are logged

    def __post_init__(self) -> None:
        self.vehicles = {v: VehicleView(v) for v in self.ids}

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        self.logger.warning(f"warning: {text}")

    def on_record(self, message: Message, now_s: float) -> None:
        view = self.vehicles.get(message.sender)
        if view is None:
            return
        if view.quiet:
            self._warn(f"vehicle {view.vehicle} heard again (phase {view.phase})")
            view.quiet = False
        view.heard(message, now_s)

    def on_alive(self, vehicle: int, alive: bool) -> None:
        view = self.vehicles.get(vehicle)
        if view is None or view.alive == alive:
            return
        view.alive = alive
        if alive:
            if view.ever_alive:
                self._warn(f"vehicle {vehicle} is back on the bus")
            view.ever_alive = True
        else:
            self._warn(
                f"vehicle {vehicle} dropped out (its agent exited or its link to the bus "
                f"broke; last phase {view.phase})"
            )

    def check_quiet(self, now_s: float) -> None:
        for view in self.vehicles.values():
            if view.heard_s is None or view.quiet:
                continue
            if now_s - view.heard_s >= self.quiet_s:
                view.quiet = True
                self._warn(
                    f"vehicle {view.vehicle} quiet for {now_s - view.heard_s:.1f} s "
                    f"(last phase {view.phase})"
                )

    def all_heard(self, now_s: float) -> bool:
        return all(
            v.heard_s is not None and now_s - v.heard_s < self.quiet_s
            for v in self.vehicles.values()
        )


def gamma_spread(view: FleetView, now_s: float) -> float | None:
    """Largest minus smallest γ of the coordinating vehicles now, each vehicle's last γ
    carried forward with its γ̇ over its age; None for fewer than two."""
    now = [
        v.gamma + v.gamma_dot * (now_s - v.heard_s)
        for v in view.vehicles.values()
        if v.phase == "COORDINATING" and not v.quiet and v.heard_s is not None
        and v.gamma is not None and v.gamma_dot is not None
    ]  # fmt: skip
    return max(now) - min(now) if len(now) >= 2 else None


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def render(
    view: FleetView, now_s: float, title: str, refused: dict[str, int], keyed: bool = True
) -> str:
    """The table, one row per vehicle."""
    head = ("id", "phase", "γ [s]", "dγ/dt", "t [s]", "heard [s ago]", "msgs", "max gap [s]",
            "alive")  # fmt: skip
    rows = [head]
    for v in view.vehicles.values():
        phase = v.phase
        if v.flags & FLAG_HOLDING:
            phase += " (holding)"
        elif v.flags & FLAG_ARRIVED and "ARRIVED" not in phase:
            phase += " (arrived)"
        age = "never" if v.heard_s is None else f"{now_s - v.heard_s:.1f}"
        if v.quiet:
            age += " QUIET"
        rows.append(
            (
                str(v.vehicle),
                phase,
                _num(v.gamma, ".2f"),
                _num(v.gamma_dot, ".2f"),
                _num(v.t_s, ".1f"),
                age,
                str(v.messages),
                "-" if v.messages < 2 else f"{v.max_gap_s:.1f}",
                "yes" if v.alive else "no",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = [title]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    spread = gamma_spread(view, now_s)
    if spread is not None:
        lines.append(f"γ spread now ≈ {spread:.2f} s (each γ carried forward with its γ̇)")
    bad = {k: n for k, n in refused.items() if n}
    if bad:
        what = ", ".join(f"{k} {n}" for k, n in bad.items())
        hint = " (different key or mission file?)" if "bad_tag" in bad else ""
        if not keyed and "malformed" in bad:
            hint = " (the fleet signs its records: give --key-file)"
        lines.append(f"refused records: {what}{hint}")
    return "\n".join(lines)


async def _watch(args: argparse.Namespace, settings: ZenohSettings, mission, mid: int, key):
    view = FleetView(tuple(mission.ids), args.quiet_s)
    rx = Receiver(mid, key=key)
    title = f"{PROG}: {mission.name} ({keys.mission_segment(mid)})"

    def on_record(key_str: str, payload: bytes) -> None:
        message = rx.accept(payload)
        if message is not None and keys.vehicle_of(key_str) == message.sender:
            view.on_record(message, time.monotonic())

    def on_alive(key_str: str, alive: bool) -> None:
        vehicle = keys.vehicle_of(key_str)
        if vehicle is not None:
            view.on_alive(vehicle, alive)

    bus = ZenohBus(settings)
    try:
        await refused_at_start(bus.session, settings)  # a peer's session opens regardless
        bus.subscribe(keys.all_status(mid), on_record)
        bus.subscribe(keys.all_states(mid), on_record)
        bus.watch_alive(keys.all_alive(mid), on_alive)
        t0 = time.monotonic()
        log.info(f"listening for vehicles {', '.join(map(str, mission.ids))}" +
                 (f" for {args.watch_s:g} s" if args.once else ""))  # fmt: skip
        last_table = t0
        while True:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            view.check_quiet(now)
            if args.once:
                if now - t0 >= args.watch_s:
                    print(render(view, now, title, rx.drops, key is not None), flush=True)
                    never = [v.vehicle for v in view.vehicles.values() if v.heard_s is None]
                    if never:
                        log.warning(f"vehicles never heard in {args.watch_s:g} s: "
                                    f"{', '.join(map(str, never))}")  # fmt: skip
                    return 0 if view.all_heard(now) else 1
            elif now - last_table >= args.every_s:
                last_table = now
                stamp = time.strftime("%H:%M:%S")
                table = render(view, now, f"{title} at {stamp}", rx.drops, key is not None)
                print(table + "\n", flush=True)
    finally:
        bus.close()


def watch(args: argparse.Namespace, settings: ZenohSettings, mid: int, key: bytes | None) -> int:
    from protocol.mission import load_mission

    for name in ("watch_s", "quiet_s", "every_s"):
        value = getattr(args, name)
        if not (0 < value <= 3600):
            raise ConfigError(f"--{name.replace('_', '-')} must be above 0 and at most 3600")
    mission = load_mission(args.mission)
    try:
        return asyncio.run(_watch(args, settings, mission, mid, key))
    except KeyboardInterrupt:
        return 0
