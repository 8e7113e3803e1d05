"""The agent's lifecycle as data: phase codes (they travel in STATUS), abort kinds, and the
transition table.

    CONNECT → HEALTH → ARM → TAKEOFF → STAGING → READY → COORDINATING → ARRIVED → LAND → DONE
    HEALTH ──(already armed and in the air: a restart)──→ REJOIN ──(the mission under way: γ
        from the vehicle's place on its path)──→ COORDINATING;  REJOIN ──(not started)──→ STAGING
    any phase but DONE ──(operator, safety limit, link, stall, shutdown, vehicle, error,
                         fleet fault policy)──→ ABORT
    ABORT → LAND (held, now landing) → DONE;  ABORT → DONE (never flying, or left to failsafe)

Each phase runs one activity that ends with an `Event`; `step(phase, event)` gives the next
phase and the `Action`s the agent performs on that edge, before the next phase's activity.
Anything the table does not list raises `IllegalTransition`: the phase order is this table,
not the order of statements in a coroutine. Pure: no clock, no I/O.
"""

from __future__ import annotations

import enum
from typing import NamedTuple


class Phase(enum.IntEnum):
    """Lifecycle codes, as carried in the STATUS flags (`protocol.wire.with_state`)."""

    CONNECT = 1
    HEALTH = 2
    ARM = 3
    TAKEOFF = 4
    STAGING = 5
    READY = 6
    COORDINATING = 7
    ARRIVED = 8
    LAND = 9
    DONE = 10
    ABORT = 11
    REJOIN = 12  # restarted in the air: hovering in offboard, learning the mission's clock


class AbortKind(enum.StrEnum):
    """Why the nominal flight ended (the `kind` of the ABORT transition in the event log)."""

    OPERATOR = "operator"  # an ABORT on the command key
    SAFETY = "safety"  # geofence, min altitude, e_PF limit
    LINK = "link"  # no telemetry for link_loss_timeout_s
    STALL = "stall"  # the watchdog caught a stalled control loop
    SHUTDOWN = "shutdown"  # SIGINT/SIGTERM: land cleanly
    VEHICLE = "vehicle"  # the vehicle refused a command or did not do it in time
    PREFLIGHT = "preflight"  # the plan or the autopilot's limits refused before arming
    FATAL = "fatal"  # an unexpected error
    FLEET = "fleet"  # the fault policy: a vehicle lost and no coordinating without it
    BUS = "bus"  # the fault policy: nothing from the fleet for faults.bus_lost_s
    REJOIN = "rejoin"  # restarted mid-mission: too far from the path, mission over, on ground


class Event(enum.Enum):
    """What ends a phase's activity."""

    CONNECTED = "connected"  # CONNECT: the autopilot answered
    ON_GROUND = "on_ground"  # HEALTH: healthy, plan checked, needs arming
    IN_AIR = "in_air"  # HEALTH: healthy, plan checked, already armed and flying
    REJOINED = "rejoined"  # REJOIN: the mission under way, γ and γ̇ taken from the fleet
    NOT_STARTED = "not_started"  # REJOIN: no mission under way: stage and wait for START
    ARMED = "armed"  # ARM: the arm was acknowledged
    TAKEN_OFF = "taken_off"  # TAKEOFF: climbed into the takeoff band
    STAGED = "staged"  # STAGING: at the staging (or run-up) point
    START_DUE = "start_due"  # READY: the START epoch is one tick (plus the run-up) away
    ARRIVED = "arrived"  # COORDINATING: γ reached t_f
    HOLD_DONE = "hold_done"  # ARRIVED: braked and held for arrival_hold_s
    LANDED = "landed"  # LAND: landed and disarmed (or not awaited), per telemetry
    ABORT = "abort"  # any phase: the nominal flight must end now
    HELD = "held"  # ABORT: stream stopped and hold sent (or tried); land next
    SETTLED = "settled"  # ABORT: nothing to land (never armed) or left to the failsafe


class Action(enum.Enum):
    """What the agent does on an edge, after logging the transition."""

    START_OFFBOARD = "start_offboard"  # stream a hold-here setpoint, OFFBOARD, watchdog on
    DECLARE_ALIVE = "declare_alive"  # the liveliness token of a READY vehicle
    OPEN_FLIGHT_LOG = "open_flight_log"  # flight-<id>.csv, from the first coordinating tick
    DESCEND = "descend"  # offboard down to land_handover_m before the autopilot's LAND


class IllegalTransition(ValueError):
    """An event the phase does not expect: a bug in the agent, never a flight condition."""


class Edge(NamedTuple):
    phase: Phase
    actions: tuple[Action, ...] = ()


NOMINAL: tuple[Phase, ...] = (
    Phase.CONNECT, Phase.HEALTH, Phase.ARM, Phase.TAKEOFF, Phase.STAGING, Phase.READY,
    Phase.COORDINATING, Phase.ARRIVED, Phase.LAND, Phase.DONE,
)  # fmt: skip

TABLE: dict[tuple[Phase, Event], Edge] = {
    (Phase.CONNECT, Event.CONNECTED): Edge(Phase.HEALTH),
    (Phase.HEALTH, Event.ON_GROUND): Edge(Phase.ARM),
    (Phase.HEALTH, Event.IN_AIR): Edge(Phase.REJOIN, (Action.START_OFFBOARD,)),
    (Phase.REJOIN, Event.NOT_STARTED): Edge(Phase.STAGING),
    (Phase.REJOIN, Event.REJOINED): Edge(
        Phase.COORDINATING, (Action.DECLARE_ALIVE, Action.OPEN_FLIGHT_LOG)
    ),
    (Phase.ARM, Event.ARMED): Edge(Phase.TAKEOFF),
    (Phase.TAKEOFF, Event.TAKEN_OFF): Edge(Phase.STAGING, (Action.START_OFFBOARD,)),
    (Phase.STAGING, Event.STAGED): Edge(Phase.READY, (Action.DECLARE_ALIVE,)),
    (Phase.READY, Event.START_DUE): Edge(Phase.COORDINATING, (Action.OPEN_FLIGHT_LOG,)),
    (Phase.COORDINATING, Event.ARRIVED): Edge(Phase.ARRIVED),
    (Phase.ARRIVED, Event.HOLD_DONE): Edge(Phase.LAND, (Action.DESCEND,)),
    (Phase.LAND, Event.LANDED): Edge(Phase.DONE),
    (Phase.ABORT, Event.HELD): Edge(Phase.LAND),
    (Phase.ABORT, Event.SETTLED): Edge(Phase.DONE),
    **{(p, Event.ABORT): Edge(Phase.ABORT) for p in Phase if p not in (Phase.DONE, Phase.ABORT)},
}

TERMINAL = frozenset({Phase.DONE})


def step(phase: Phase, event: Event) -> Edge:
    """The next phase and the actions on the edge; `IllegalTransition` if the table has none."""
    try:
        return TABLE[(phase, event)]
    except KeyError:
        expected = sorted(e.name for (p, e) in TABLE if p is phase)
        raise IllegalTransition(
            f"{event.name} in phase {phase.name}: expected one of {expected or 'nothing'}"
        ) from None


def successors(phase: Phase) -> frozenset[Phase]:
    """Every phase reachable from `phase` in one step."""
    return frozenset(edge.phase for (p, _), edge in TABLE.items() if p is phase)


def name_of(code: int) -> str:
    """A phase code's name, or `?<code>` for one this version does not know."""
    try:
        return Phase(code).name
    except ValueError:
        return f"?{code}"
