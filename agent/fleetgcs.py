"""`cpf fleet`'s own ground-station link to every vehicle (`agent.gcs`): no orphan left in the
air, and final lines from telemetry.

From before the agents start, the fleet listens to each autopilot's ground-station MAVLink
link (the bundled simulator's "gcs" socket of its ready line; PX4 SITL instance k on UDP
`--gcs-base-port` + k, PX4's 18570 + k by default). When an agent dies mid-flight, or freezes
(its process runs but no STATUS from it for `FREEZE_S` while the others are heard: it is
killed by its PID first, so it cannot fight the landing when it wakes), the fleet commands its
vehicle LAND over that link and follows it until telemetry says landed and disarmed (at most
`ORPHAN_LAND_WAIT_S`), one progress line every 5 s and one outcome line. Before the simulator
is stopped at the end, `sweep` lands any vehicle whose agent is gone while the last telemetry
heard from it, however old, says it is armed in the air (an agent that could not land it):
telemetry that stopped may be a link too busy to be read (datagrams dropped) while the vehicle
flies on, so it is landed, not skipped; nor does old or missing telemetry clear a vehicle
(the sweep judges what it hears again each second while it waits, `UNSURE_WATCH_S` at least).
A vehicle that cannot hear (its simulator or PX4 gone) costs only the LAND's own bounded
tries (`agent.gcs.TRIES` x `ACK_WAIT_S`, all vehicles at once; it is followed only once
acknowledged) and is reported as not seen landed. "Landed" is
only ever what telemetry after the LAND said. `telemetry()` says, per vehicle, where it is and
in which mode as its autopilot last reported, for the final lines.
"""

from __future__ import annotations

import asyncio
import time

from agent import logs
from agent.gcs import PX4_GCS_BASE_PORT, GroundStation, Seen, land_and_follow
from agent.repeat import repeat_until
from agent.supervise import LAND_WAIT_S
from protocol.errors import CpfError

log = logs.get("fleet")
ABORT_REPEAT_S = 5.0  # ABORT is repeated until every running agent holds, at most this long
ORPHAN_LAND_WAIT_S = 90.0  # LAND to landed and disarmed, from up to ~60 m at PX4's speeds
FREEZE_S = 5.0  # a running agent silent this long on a working bus is frozen (STATUS: 1 Hz)
LANDED_BY_FLEET = "landed by cpf fleet after its agent {why}"
# An orphan's telemetry older than this (HEARTBEAT: 1 Hz) may hide a vehicle in the air: the
# sweep watches it for at least UNSURE_WATCH_S (50 agents overloading two cores left one armed
# in the air, which the sweep's one look had not judged flying, while it landed the other 49).
UNSURE_S = 2.0
UNSURE_WATCH_S = 10.0


def gcs_addresses(args, mission, sim_ready: dict | None, instances: dict[int, int]):
    """Vehicle id → (host, port) of its autopilot's ground-station link."""
    if sim_ready is not None:
        out = {}
        for sysid, v in sim_ready["vehicles"].items():
            host, _, port = v["gcs"].removeprefix("udp://").rpartition(":")
            out[int(sysid)] = (host, int(port))
        return out
    base = getattr(args, "gcs_base_port", PX4_GCS_BASE_PORT)
    if not base:
        return {}
    host = args.mavlink_host if args.mavlink_host not in ("0.0.0.0", "") else "127.0.0.1"
    return {vid: (host, base + k) for vid, k in instances.items()}


class FleetGround:
    """The fleet's ground station (module docstring)."""

    def __init__(self, addresses: dict[int, tuple[str, int]]) -> None:
        self.addresses = addresses
        self.gcs: GroundStation | None = None
        self.results: dict[int, dict] = {}  # vehicle id → how its orphan landing ended
        self.tasks: dict[int, asyncio.Task] = {}

    async def open(self) -> None:
        try:
            self.gcs = GroundStation()
            await self.gcs.__aenter__()
        except Exception as exc:  # no ground-station link is no reason not to fly
            log.warning(f"no ground-station MAVLink link ({exc}); an orphaned vehicle is then "
                        "left to its autopilot's failsafe")  # fmt: skip
            self.gcs = None
            return
        for vid, addr in self.addresses.items():
            self.gcs.add(vid, addr)

    def close(self) -> None:
        if self.gcs is not None:
            self.gcs.close()

    def seen(self, vid: int) -> Seen | None:
        return None if self.gcs is None else self.gcs.seen.get(vid)

    def land(self, vid: int, why: str) -> asyncio.Task | None:
        """Land vehicle `vid`'s orphan (once): a task ending with its result."""
        if vid in self.tasks:
            return self.tasks[vid]
        if self.gcs is None:
            return None
        self.tasks[vid] = task = asyncio.create_task(self._land(vid, why), name=f"land-{vid}")
        return task

    async def _land(self, vid: int, why: str) -> dict:
        gcs = self.gcs
        assert gcs is not None
        t0 = time.monotonic()
        log.warning(f"vehicle {vid}: its agent {why}; LAND over its ground-station link")

        def progress(seen: Seen) -> None:
            log.info(f"vehicle {vid}: landing (by cpf fleet): {seen.describe(gcs.now())}")

        try:
            down, line = await land_and_follow(gcs, vid, ORPHAN_LAND_WAIT_S, progress)
        except CpfError as exc:
            down, line = False, str(exc)
        took_s = time.monotonic() - t0
        outcome = f"{line} ({LANDED_BY_FLEET.format(why=why)})" if down else line
        (log.info if down else log.error)(f"vehicle {vid}: {outcome}; {took_s:.1f} s after LAND")
        self.results[vid] = result = {"on_ground": down, "outcome": outcome,
                                      "landed_after_s": round(took_s, 1)}  # fmt: skip
        return result

    async def sweep(self, agents: dict, hurry: asyncio.Event | None = None) -> None:
        """Land every vehicle whose agent (of `agents`, vehicle id → `Child`) is gone while
        the last telemetry heard from it, however long ago, shows it armed and flying; then
        wait for every orphan landing, at most ORPHAN_LAND_WAIT_S or until `hurry`. Old
        telemetry is no proof of a dead vehicle (an overloaded loop drops datagrams while the
        vehicle flies on); one that never acknowledges the LAND costs its TRIES x ACK_WAIT_S
        and ends "not acknowledged", never landed. Nor is old telemetry that says on the
        ground proof of a vehicle down: while landings are followed, and for at least
        UNSURE_WATCH_S while such a vehicle's telemetry is older than UNSURE_S (or was never
        heard), what is heard is judged again each second, and one now seen armed in the air
        is landed too."""
        if self.gcs is None:
            return
        t0 = time.monotonic()
        while True:
            unsure = self._land_orphans(agents)
            pending = [t for t in self.tasks.values() if not t.done()]
            waited_s = time.monotonic() - t0
            if hurry is not None and hurry.is_set() or waited_s >= ORPHAN_LAND_WAIT_S:
                return
            if not pending and (not unsure or waited_s >= UNSURE_WATCH_S):
                return
            waits: set[asyncio.Future] = set(pending)
            if hurry is not None:
                waits.add(asyncio.ensure_future(hurry.wait()))
            try:
                if waits:
                    await asyncio.wait(waits, timeout=1.0, return_when=asyncio.FIRST_COMPLETED)
                else:
                    await asyncio.sleep(1.0)
            finally:
                for w in waits - set(pending):
                    w.cancel()

    def _land_orphans(self, agents: dict) -> list[int]:
        """`sweep`'s LAND of each orphan seen armed in the air (once each); the vehicles whose
        agent is gone and whose telemetry is too old, or missing, to say (`UNSURE_S`)."""
        assert self.gcs is not None
        now, unsure = self.gcs.now(), []
        for vid, seen in self.gcs.seen.items():
            child = agents.get(vid)
            if child is None or child.running() or vid in self.tasks:
                continue
            if seen.armed_in_air():
                self.land(vid, f"exited ({child.returncode}) leaving it armed in the air")
            elif now - seen.heard_s > UNSURE_S:
                unsure.append(vid)
        return unsure

    def telemetry(self) -> dict[int, str]:
        """Vehicle id → where its autopilot last said it is, and in which mode."""
        if self.gcs is None:
            return {}
        now = self.gcs.now()
        return {vid: s.describe(now) for vid, s in self.gcs.seen.items()}

    def frozen(self, watch, running: list[int]) -> list[int]:
        """The running agents not heard on the bus for FREEZE_S while another one was."""
        now = time.monotonic()
        heard = {v: watch.vehicle(v).heard_s for v in watch.mission.ids}
        recent = [v for v, h in heard.items() if h is not None and now - h < FREEZE_S]
        if not recent:
            return []  # nobody heard: the bus is the problem, not an agent
        return [v for v in running if heard[v] is not None and now - heard[v] >= FREEZE_S]


async def abort_and_land(
    bus, sender, command_key: str, watch, sup, interrupts, ground: FleetGround | None = None
) -> list[int]:
    """A part failed mid-flight: ABORT to every agent (they hold, then land), repeated until
    every agent still running says it holds or lands, then a bounded wait for them (and for
    the orphans `ground` is landing) to finish before everything is stopped by PID. Returns
    the vehicles never seen to take it."""
    from protocol.wire import Kind

    log.warning("a process failed; ABORT sent, waiting for the vehicles to land")

    def running() -> list[int]:
        return [c.vehicle_id for c in sup.agents() if c.running()]

    taken = await repeat_until(
        lambda: bus.publish(command_key, sender.encode(Kind.ABORT, time.time())),
        lambda: watch.aborting(running()),
        max_s=ABORT_REPEAT_S,
        stop=interrupts.hurry,
    )
    silent = [] if taken else [v for v in running() if not watch.aborting([v])]
    if silent:
        log.warning(f"ABORT not acknowledged on the bus by vehicles {silent}")
    await sup.wait_all(sup.agents(), LAND_WAIT_S, interrupts.hurry)
    if ground is not None:
        agents = {c.vehicle_id: c for c in sup.agents()}
        await ground.sweep(agents, interrupts.hurry)
    return silent
