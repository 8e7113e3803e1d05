"""Progress of a fleet run as the operator sees it, from what the agents publish on the bus
anyway: each vehicle's STATUS/READY (lifecycle phase, γ, γ̇, mission time, arrived flag) and
its event-triggered state records (fresher γ, and how many events it sent), authenticated with
the mission's key like `cpf mission status` (`agent.commands.status.FleetView`, the same view).
The path-following error e_PF is not on the wire; it is in each agent's flight log.

`FleetWatch` also answers what the supervisor waits for: every vehicle READY (START is gated on
it), every vehicle past READY (START taken), every running vehicle holding or landing (ABORT
taken). START is gated on authenticated STATUS only (never on liveliness tokens): a vehicle
flying with another key or mission file is never READY here, and `unheard_line` names it
("no authenticated message from vehicles [3]: different key or mission file?") — as a warning
once `UNHEARD_AFTER_S` have passed without a word from it, and in the line of a READY
timeout."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable, Iterable

from agent import logs
from agent.commands.status import FleetView, VehicleView
from protocol import keys
from protocol.lifecycle import Phase
from protocol.wire import FLAG_ARRIVED, Receiver

UNHEARD_AFTER_S = 10.0  # no authenticated record from a vehicle this long: say so


def phase_name(code: int | None) -> str:
    """The agent's lifecycle phase for the state code its STATUS carries ("-" if unknown)."""
    if code is None:
        return "-"
    try:
        return Phase(code).name
    except ValueError:
        return "-"


class FleetWatch:
    """What the bus says about every vehicle of `mission`; `changed` is set on every record."""

    def __init__(self, mission, key: bytes | None, quiet_s: float = 3.0) -> None:
        self.mission = mission
        self.rx = Receiver(mission.mission_id, key=key)
        self.view = FleetView(tuple(mission.ids), quiet_s, logger=logs.get("fleet"))
        self.changed = asyncio.Event()
        self.exit_codes: dict[int, int] = {}  # agents whose process is gone
        self.since_s = time.monotonic()  # when the watch began (for `unheard_warning`)
        # When each vehicle's agent was started (`agent_started`), for a supervisor that starts
        # them a few at a time; None: every agent started when the watch began.
        self.started_s: dict[int, float] | None = None
        self._unheard_said: tuple[int, ...] = ()
        self.admissions: list = []  # agent.runtime.admit.Admission per subscription

    def agent_exited(self, vid: int, code: int) -> None:
        """Its agent's process is gone: its silence from now on is no news (no warning), and
        its last phase is not where its vehicle is."""
        self.exit_codes[vid] = code
        self.view.vehicles[vid].quiet = True
        self.changed.set()

    def agent_started(self, vid: int) -> None:
        """Its agent's process was started now: its silence counts from here."""
        if self.started_s is None:
            self.started_s = {}
        self.started_s[vid] = time.monotonic()

    async def until(self, ok: Callable[[], bool]) -> None:
        """Returns once `ok()` holds, asked again on every record (cleared before it is
        asked, so a record arriving meanwhile is not missed)."""
        while True:
            self.changed.clear()
            if ok():
                return
            await self.changed.wait()

    def starting(self, vids: Iterable[int]) -> list[int]:
        """Of `vids`, the agents still starting: never heard, or heard in CONNECT (importing,
        starting MAVSDK, connecting to the autopilot and asking its streams: the CPU-heavy
        part of an agent's start). An agent whose process is gone is not starting."""
        return [v for v in vids if v not in self.exit_codes
                and self.vehicle(v).code in (None, Phase.CONNECT)]  # fmt: skip

    def subscribe(self, bus) -> None:
        """Every vehicle's status and state, behind the cheap checks of `admit.Admission`
        (junk is refused on Zenoh's thread, before it is queued for this loop)."""
        from agent.runtime.admit import Admission

        mid, key = self.mission.mission_id, self.rx.key
        for expr in (keys.all_status(mid), keys.all_states(mid)):
            self.admissions.append(admission := Admission(mid, key, channel=expr))
            bus.subscribe(expr, self.on_record, admission)

    def on_record(self, key_str: str, payload: bytes) -> None:
        message = self.rx.accept(payload)  # refused records are counted in rx.drops
        if message is not None and keys.vehicle_of(key_str) == message.sender:
            self.view.on_record(message, time.monotonic())
            self.changed.set()

    def vehicle(self, vid: int) -> VehicleView:
        return self.view.vehicles[vid]

    def phases(self) -> dict[int, int]:
        """Vehicle id → lifecycle code, for the vehicles whose STATUS was heard (0 for one gone
        quiet: a dead agent's last phase is not where its vehicle is)."""
        return {
            v: 0 if w.quiet else w.code for v, w in self.view.vehicles.items() if w.code is not None
        }

    def all_ready(self) -> bool:
        return all(w.code == Phase.READY for w in self.view.vehicles.values())

    def started(self, vids: Iterable[int] | None = None) -> bool:
        """Every one of `vids` (default: all) has left READY or sent an event: START taken."""
        ready = Phase.READY
        return all(
            (w.code is not None and w.code > ready) or w.events > 0
            for w in (self.vehicle(v) for v in (self.mission.ids if vids is None else vids))
        )

    def aborting(self, vids: Iterable[int]) -> bool:
        """Every one of `vids` says it is holding, landing or done: ABORT taken."""
        after = {Phase.ABORT, Phase.LAND, Phase.DONE}
        return all(self.vehicle(v).code in after for v in vids)

    def unheard(self) -> list[int]:
        """The vehicles from which no authenticated record was ever heard."""
        return [v for v, w in self.view.vehicles.items() if w.messages == 0]

    def unheard_line(self, unheard: list[int] | None = None) -> str | None:
        """Names the vehicles never heard from (or those of `unheard`), with the count of
        records that failed authentication (their sender cannot be trusted, so it is not
        named); None if every vehicle was heard."""
        unheard = self.unheard() if unheard is None else unheard
        if not unheard:
            return None
        line = f"no authenticated message from vehicles {unheard}: different key or mission file?"
        failed = self.rx.drops["bad_tag"] + self.rx.drops["wrong_mission"] + sum(
            a.drops["tag"] + a.drops["mission"] for a in self.admissions
        )
        if failed:
            line += f" ({failed} records failed authentication or named another mission)"
        return line

    def unheard_warning(self, now_s: float) -> str | None:
        """`unheard_line` once `UNHEARD_AFTER_S` have passed since the watch began (or, for
        agents started one by one, since each one's start: one not yet started is not named),
        again when the set changes."""
        started = self.started_s
        if started is None and now_s - self.since_s < UNHEARD_AFTER_S:
            return None
        unheard = tuple(v for v in self.unheard()
                        if started is None or now_s - started.get(v, now_s) >= UNHEARD_AFTER_S)
        if unheard == self._unheard_said:
            return None
        self._unheard_said = unheard
        return self.unheard_line(list(unheard))

    def not_ready_line(self) -> str:
        """Why not every vehicle is READY: the phases heard, and who was never heard."""
        line = f"{self.waiting()}"
        unheard = self.unheard_line()
        return f"{line}; {unheard}" if unheard else line

    def waiting(self) -> dict[int, str]:
        return {v: phase_name(w.code) for v, w in self.view.vehicles.items()}


def progress_line(mission, watch: FleetWatch) -> str:
    """One line, per vehicle: phase, and while it coordinates γ, γ̇ − γ̇_d and events sent."""
    from agent.core.pace import PaceSchedule

    pace = PaceSchedule.from_spec(mission.pace)
    parts = []
    for vid in mission.ids:
        w = watch.vehicle(vid)
        phase = phase_name(w.code)
        if vid in watch.exit_codes:
            parts.append(f"{vid}:{phase} (agent exited {watch.exit_codes[vid]})")
        elif w.quiet:
            parts.append(f"{vid}:{phase} (quiet)")
        elif w.gamma is None or phase not in ("COORDINATING", "ARRIVED"):
            parts.append(f"{vid}:{phase}")
        elif w.flags & FLAG_ARRIVED or phase == "ARRIVED":
            parts.append(f"{vid}:{phase} γ=t_f (arrived) events={w.events}")
        else:
            rate = w.gamma_dot if w.gamma_dot is not None else math.nan
            d_rate = rate - pace.rate(w.t_s if w.t_s is not None else 0.0)
            parts.append(f"{vid}:{phase} γ={w.gamma:.2f} γ̇−γ̇d={d_rate:+.3f} events={w.events}")
    return " | ".join(parts)


class Progress:
    """When to print a progress line: whenever a vehicle's phase changes, and every
    `every_s` seconds while some vehicle is COORDINATING; never just because time passed
    while everyone sits in one phase (a plain terminal and a CI log stay readable)."""

    def __init__(self, every_s: float = 3.0) -> None:
        self.every_s = every_s
        self.last_phases: dict[int, int] | None = None
        self.last_t_s = -math.inf

    def due(self, phases: dict[int, int], now_s: float) -> bool:
        changed = phases != self.last_phases
        coordinating = any(code == Phase.COORDINATING for code in phases.values())
        if changed or (coordinating and now_s - self.last_t_s >= self.every_s):
            self.last_phases = dict(phases)
            self.last_t_s = now_s
            return True
        return False


async def show_progress(args, mission, watch: FleetWatch) -> None:
    """A progress line on every phase change, and every 3 s while some vehicle coordinates."""
    progress = Progress()
    while True:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await watch.changed.wait()
        watch.changed.clear()
        watch.view.check_quiet(time.monotonic())
        if (unheard := watch.unheard_warning(time.monotonic())) is not None:
            logs.get("fleet").warning(unheard)
        phases = watch.phases()
        if not args.quiet and phases and progress.due(phases, time.monotonic()):
            logs.get("fleet").info(progress_line(mission, watch))
