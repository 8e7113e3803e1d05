"""What the agent commanded its vehicle, combined with what telemetry says: pure values.

PX4 refreshes `armed` and the flight mode from its HEARTBEAT, strictly 1 Hz: after an ARM is
acknowledged the armed flag shows up 0–1 s later, and a flag read just after a command tells
what the vehicle was before it. So the agent's belief starts from the commands:

- an ARM sent (acknowledged or not: its ACK may be in flight when an abort cancels the wait)
  means armed and possibly flying; a TAKEOFF sent means flying; only the autopilot's own
  refusal (a denied COMMAND_ACK) undoes a command, not a timeout;
- telemetry may confirm it at any time (armed is armed), and may contradict it only with a
  sample that arrived `FRESH_AFTER_S` after the newest command it is about (a heartbeat that
  crossed the ACK on the wire, or whose callback ran late on MAVSDK's threads, is not fresh);
- landed and disarmed after a LAND are believed only from samples newer than that LAND.

Times are seconds of one monotonic clock (the telemetry adapter's stamps and the agent's).

    cmd = CommandedState().sent("arm", t).acked("arm", t2)
    tel = TelemetryFlags.of(vehicle.state)
    armed(cmd, tel) -> Belief          # may the vehicle be armed (and so flying)?
    on_ground(cmd, tel) -> Belief      # landed and disarmed after our LAND, per fresh telemetry?
    takeoff_done(cmd, tel, height_m, altitude_m) -> Belief
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

FRESH_AFTER_S = 0.3  # telemetry counts as "after a command" only this long after it
TAKEOFF_BAND = 0.8  # PX4 ends its takeoff at ~82 % of the altitude and settles near it
CLIMB_SETTLED_M_S = 0.3  # |climb rate| below this: the climb is over
COMMANDS = ("arm", "takeoff", "land")


class Belief(NamedTuple):
    holds: bool
    why: str


@dataclass(frozen=True)
class TelemetryFlags:
    """The flags the belief needs and when each last arrived (monotonic seconds)."""

    armed: bool = False
    armed_at_s: float = -math.inf
    landed: str = "unknown"  # on_ground, in_air, taking_off, landing, unknown
    landed_at_s: float = -math.inf
    flight_mode: str = "unknown"
    mode_at_s: float = -math.inf
    climb_m_s: float = math.nan

    @classmethod
    def of(cls, state) -> TelemetryFlags:
        """From a `vehicle.VehicleState` (its fields are read once each)."""
        vel = state.vel_ned_m_s
        return cls(
            armed=bool(state.armed),
            armed_at_s=state.armed_monotonic_s,
            landed=state.landed,
            landed_at_s=state.landed_monotonic_s,
            flight_mode=state.flight_mode,
            mode_at_s=state.mode_monotonic_s,
            climb_m_s=math.nan if vel is None else -float(vel[2]),
        )


@dataclass(frozen=True)
class CommandedState:
    """When each command was sent and acknowledged (None: never)."""

    arm_sent_s: float | None = None
    arm_acked_s: float | None = None
    takeoff_sent_s: float | None = None
    takeoff_acked_s: float | None = None
    land_sent_s: float | None = None
    land_acked_s: float | None = None

    def sent(self, command: str, t_s: float) -> CommandedState:
        return replace(self, **{f"{_name(command)}_sent_s": t_s})

    def acked(self, command: str, t_s: float) -> CommandedState:
        return replace(self, **{f"{_name(command)}_acked_s": t_s})

    def denied(self, command: str) -> CommandedState:
        """The autopilot answered no: the command did not take effect, forget it."""
        name = _name(command)
        return replace(self, **{f"{name}_sent_s": None, f"{name}_acked_s": None})

    def last(self, *commands: str) -> float | None:
        """The newest send or ACK of any of `commands`."""
        times = [
            t
            for c in commands
            for t in (getattr(self, f"{_name(c)}_sent_s"), getattr(self, f"{_name(c)}_acked_s"))
            if t is not None
        ]
        return max(times) if times else None


def _name(command: str) -> str:
    if command not in COMMANDS:
        raise ValueError(f"unknown command {command!r}; expected one of {COMMANDS}")
    return command


def fresh(sample_s: float, command_s: float | None) -> bool:
    """True if a sample stamped `sample_s` arrived well after a command at `command_s`."""
    return command_s is not None and sample_s > command_s + FRESH_AFTER_S


def armed(cmd: CommandedState, tel: TelemetryFlags) -> Belief:
    """May the vehicle be armed (and so flying)? Telemetry saying armed is believed at once;
    a commanded arm or takeoff is undone only by a disarmed heartbeat newer than both."""
    if tel.armed:
        return Belief(True, "telemetry says armed")
    last = cmd.last("arm", "takeoff")
    if last is None:
        return Belief(False, "never armed by the agent, and telemetry says disarmed")
    what = "takeoff" if cmd.takeoff_sent_s is not None else "arm"
    if fresh(tel.armed_at_s, last):
        age = tel.armed_at_s - last
        return Belief(False, f"disarmed per a heartbeat {age:.1f} s after the {what} command")
    return Belief(True, f"{what} commanded; no heartbeat since says otherwise")


def on_ground(cmd: CommandedState, tel: TelemetryFlags) -> Belief:
    """Landed and disarmed after our LAND, both from samples newer than it."""
    land = cmd.land_acked_s if cmd.land_acked_s is not None else cmd.land_sent_s
    if land is None:
        return Belief(False, "no LAND commanded")
    if not fresh(tel.armed_at_s, land) or not fresh(tel.landed_at_s, land):
        return Belief(False, "no telemetry since the LAND command yet")
    if tel.armed:
        return Belief(False, f"still armed (landed state {tel.landed})")
    if tel.landed != "on_ground":
        return Belief(False, f"disarmed but landed state is {tel.landed}")
    return Belief(True, "landed and disarmed per telemetry after the LAND command")


def takeoff_done(
    cmd: CommandedState, tel: TelemetryFlags, height_m: float, altitude_m: float
) -> Belief:
    """Is the commanded takeoff over? Either the height is within the band PX4 ends its
    takeoff in, or telemetry newer than the TAKEOFF says the autopilot left its TAKEOFF mode,
    is in the air and no longer climbing (PX4's home may move at arming, so the height above
    home alone can stay short of the band)."""
    if height_m >= TAKEOFF_BAND * altitude_m:
        return Belief(True, f"{height_m:.2f} m above home, at least {TAKEOFF_BAND:g} × "
                      f"{altitude_m:g} m")  # fmt: skip
    takeoff = cmd.takeoff_acked_s
    if not (fresh(tel.mode_at_s, takeoff) and fresh(tel.landed_at_s, takeoff)):
        return Belief(False, "no telemetry since the TAKEOFF command yet")
    if tel.flight_mode == "TAKEOFF" or tel.landed != "in_air":
        return Belief(False, f"mode {tel.flight_mode}, landed state {tel.landed}")
    if not abs(tel.climb_m_s) < CLIMB_SETTLED_M_S:
        return Belief(False, f"climbing at {tel.climb_m_s:.2f} m/s")
    return Belief(True, f"autopilot left TAKEOFF ({tel.flight_mode}), in the air, climb "
                  f"{tel.climb_m_s:.2f} m/s at {height_m:.2f} m above home")  # fmt: skip
