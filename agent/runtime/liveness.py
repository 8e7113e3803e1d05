"""Who is still flying: the agent's view of the other vehicles and of the bus, while
COORDINATING, and the fault policy's decisions (`agent.runtime.policy`).

Every agent watches every vehicle (not just its in-neighbours, so all decide alike):

- its liveliness token (`keys.alive`, declared at READY; Zenoh undeclares it when the process
  dies): gone → lost, how "liveliness", judged `GRACE_S` after it went;
- its authenticated STATUS (own `Receiver`, independent of the intake's): phase ABORT, or
  LAND/DONE without FLAG_ARRIVED → lost, how "aborted"; a STATUS with FLAG_ARRIVED marks it
  finished (never lost: its estimate is clamped at t_f anyway);
- silence: no authenticated record (STATUS; from an in-neighbour also EVENT or KEEPALIVE,
  which come densely under loss, `agent.core.keepalive`) for `faults.silent_after_s` → left
  out of the consensus (`vehicle_silent`) until heard again (`vehicle_back`); silent for
  `silent_after_s + bus_lost_s` (by then its own agent is landing on its bus-loss rule) → lost,
  how "silent".

A vehicle lost by its token or by silence whose token is back and whose STATUS says
COORDINATING again (its agent restarted and rejoined, `agent.runtime.rejoin`) is taken back:
one `vehicle_back` event with how "rejoined"; its estimate is used again.

A lost vehicle is one `vehicle_lost` event with the policy's action and why; anything but
"continue" is an `Abort` of kind fleet (abort_all first publishes ABORT on the command key).
The bus is lost when no record came from any other vehicle for `silent_after_s`, or every
other token went at once (Zenoh drops a client's remote tokens when its router dies): one
`bus_lost` event; no vehicle is judged while it lasts; heard again → `bus_back`; after
`bus_lost_s` an `Abort` of kind bus (hold and land). With one other vehicle, its death and
the router's look the same and count as the bus. Bus callbacks record the clock's time;
`check(now)` judges; `excluded` is the set the coordination tick leaves out.
"""

from __future__ import annotations

import math
from typing import Any

from agent.runtime import policy
from agent.runtime.clock import Clock
from agent.runtime.safety import Abort
from protocol import keys
from protocol.lifecycle import AbortKind, Phase
from protocol.wire import FLAG_ARRIVED, FLAG_HOLDING, STATE_KINDS, Kind, Receiver

GRACE_S = 0.25  # a token's loss is judged this long after it went (all gone at once: the bus)
ENDED = (Phase.LAND, Phase.DONE)
_NONE: frozenset[int] = frozenset()


class Liveness:
    def __init__(
        self,
        mission,  # protocol.mission.Mission
        vehicle_id: int,
        clock: Clock,
        events: Any,  # agent.runtime.events.EventLog
        *,
        key: bytes | None = None,
        outbox: Any = None,  # agent.runtime.outbox.Outbox: abort_all's ABORT goes out on it
    ) -> None:
        self.faults = mission.faults
        self.mid, self.vid, self.clock, self.events = mission.mission_id, vehicle_id, clock, events
        self.ids, self.edges = mission.ids, mission.edges
        self.neighbours = frozenset(mission.in_neighbours(vehicle_id))
        self.others = tuple(i for i in mission.ids if i != vehicle_id)
        self.outbox = outbox
        self.rx = Receiver(mission.mission_id, key=key)
        self.heard: dict[int, float] = {}  # last authenticated record, clock monotonic
        self.last_any = -math.inf
        self.tokens: dict[int, bool] = {}  # seen: True while declared
        self.gone_at: dict[int, float] = {}  # tokens gone, not yet judged
        self.aborted: dict[int, str] = {}  # the phase its STATUS said
        self.finished: set[int] = set()  # arrived: never lost
        self.lost: dict[int, str] = {}  # how
        self.silent: set[int] = set()
        self.coordinating: dict[int, float] = {}  # last STATUS saying COORDINATING, when
        self.lost_at: dict[int, float] = {}
        self.started_at: float | None = None
        self.bus_lost_at: float | None = None
        self.action = policy.CONTINUE

    def subscribe(self, bus) -> None:
        """Every token. The records (each other vehicle's status, each in-neighbour's state:
        exact keys, behind the intake's admission) come from the intake's own subscriptions
        to them (`intake.Inbox.subscribe(also=...)`), not from a second one."""
        bus.watch_alive(keys.all_alive(self.mid), self.on_alive)

    @property
    def excluded(self) -> frozenset[int]:
        """In-neighbours left out of the consensus: lost, or silent."""
        if not self.lost and not self.silent:  # nearly every tick
            return _NONE
        return self.neighbours & (self.lost.keys() | self.silent)

    def on_alive(self, key: str, alive: bool) -> None:
        vid = keys.vehicle_of(key)
        if vid is None or vid not in self.others:
            return
        if alive:
            self.tokens[vid] = True
            self.gone_at.pop(vid, None)
        elif self.tokens.get(vid):
            self.tokens[vid] = False
            self.gone_at[vid] = self.clock.monotonic_s()

    def on_state(self, key: str, payload: bytes) -> None:
        m = self.rx.accept(payload)
        if (m is not None and m.kind in STATE_KINDS and m.sender in self.others
                and keys.vehicle_of(key) == m.sender):  # fmt: skip
            self.heard[m.sender] = self.last_any = self.clock.monotonic_s()

    def on_status(self, key: str, payload: bytes) -> None:
        m = self.rx.accept(payload)
        if (m is None or m.kind not in (Kind.STATUS, Kind.READY) or m.sender not in self.others
                or keys.vehicle_of(key) != m.sender):  # fmt: skip
            return
        self.heard[m.sender] = self.last_any = self.clock.monotonic_s()
        code = Phase.READY if m.kind is Kind.READY else m.state_code
        if code == Phase.COORDINATING:
            self.coordinating[m.sender] = self.heard[m.sender]
        if m.flags & FLAG_ARRIVED:
            self.finished.add(m.sender)
        elif code == Phase.ABORT or m.flags & FLAG_HOLDING or code in ENDED:
            self.aborted.setdefault(m.sender, Phase(code).name)

    def begin(self, now: float) -> None:
        """COORDINATING starts: every vehicle counts as heard now."""
        self.started_at = now
        f = self.faults
        self.events.write("fleet_policy", on_vehicle_lost=f.on_vehicle_lost, fallback=f.fallback,
                          silent_after_s=f.silent_after_s, bus_lost_s=f.bus_lost_s,
                          policy=policy.describe(f))  # fmt: skip

    def _quiet_s(self, now: float, last: float) -> float:
        assert self.started_at is not None
        return now - max(last, self.started_at)

    def check(self, now: float) -> Abort | None:
        """Judge what was heard (module docstring): the `Abort` the policy asks for, or None."""
        if self.started_at is None or not self.others or self.action != policy.CONTINUE:
            return None
        if self._bus(now):
            return self._bus_abort(now)
        f, new = self.faults, []
        self._rejoined()
        for j, t in list(self.gone_at.items()):
            if now - t >= GRACE_S:
                del self.gone_at[j]
                new.append((j, "liveliness", f"its liveliness token went {now - t:.2f} s ago"))
        for j, phase in self.aborted.items():
            new.append((j, "aborted", f"its STATUS says {phase} without arriving"))
        for j in self.others:
            if j not in self.heard:  # never heard (not flying with us): nothing to lose
                continue
            silent_s = self._quiet_s(now, self.heard[j])
            if j in self.lost or j in self.finished or j in self.aborted:
                continue  # (an aborted one is lost below, not back)
            if silent_s > f.silent_after_s + f.bus_lost_s:
                new.append((j, "silent", f"nothing from it for {silent_s:.2f} s"))
            elif silent_s > f.silent_after_s and j not in self.silent:
                self.silent.add(j)
                self.events.write("vehicle_silent", peer=j, silent_s=round(silent_s, 3),
                                  in_neighbour=j in self.neighbours,
                                  action="left out of the consensus until heard again")  # fmt: skip
            elif silent_s <= f.silent_after_s and j in self.silent:
                self.silent.discard(j)
                self.events.write("vehicle_back", peer=j, in_neighbour=j in self.neighbours)
        return self._lose(new)

    def _lose(self, new: list[tuple[int, str, str]]) -> Abort | None:
        for j, how, what in new:
            if j in self.lost or j in self.finished:
                continue
            self.lost[j] = how
            self.lost_at[j] = self.clock.monotonic_s()
            self.silent.discard(j)
            decision = policy.on_vehicle_lost(self.faults, self.ids, self.edges, self.lost)
            self.action = decision.action
            self.events.write("vehicle_lost", peer=j, how=how, in_neighbour=j in self.neighbours,
                              what=what, action=decision.action, why=decision.why)  # fmt: skip
            if decision.action != policy.CONTINUE:
                if decision.action == "abort_all" and self.outbox is not None:
                    self.outbox.publish(keys.cmd(self.mid), Kind.ABORT, self.clock.wall_s())
                return Abort(AbortKind.FLEET, f"vehicle {j} lost ({how}): {decision.why}")
        return None

    def _rejoined(self) -> None:
        """Take back a vehicle lost by token or silence that rejoined (module docstring)."""
        for j, how in list(self.lost.items()):
            if (how in ("liveliness", "silent") and self.tokens.get(j)
                    and self.coordinating.get(j, -math.inf) > self.lost_at[j]):  # fmt: skip
                del self.lost[j]
                self.gone_at.pop(j, None)
                self.events.write("vehicle_back", peer=j, how="rejoined",
                                  in_neighbour=j in self.neighbours, was_lost=how)  # fmt: skip

    def _bus(self, now: float) -> bool:
        """Whether the bus is lost now (logging `bus_lost` / `bus_back` as it changes)."""
        f = self.faults
        quiet_s = self._quiet_s(now, self.last_any)
        live = [j for j in self.others
                if j in self.heard and j not in self.finished and j not in self.lost]  # fmt: skip
        if not live:  # nobody left to hear from: silence says nothing about the bus
            return False
        if self.bus_lost_at is not None:
            if self.last_any > self.bus_lost_at:
                self.events.write("bus_back", after_s=round(now - self.bus_lost_at, 3))
                self.bus_lost_at = None
                self.gone_at.clear()  # the tokens of the living come back with the bus
            return self.bus_lost_at is not None
        seen = [j for j in live if j in self.tokens]
        all_gone = bool(seen) and bool(self.gone_at) and not any(self.tokens[j] for j in seen)
        if quiet_s > f.silent_after_s or all_gone:
            self.bus_lost_at = now
            how = "liveliness" if all_gone and quiet_s <= f.silent_after_s else "silent"
            why = ("every other vehicle's liveliness token went at once" if how == "liveliness"
                   else f"nothing from any other vehicle for {quiet_s:.2f} s")  # fmt: skip
            self.events.write("bus_lost", how=how, why=why, quiet_s=round(quiet_s, 3),
                              action=f"continue on estimates for faults.bus_lost_s = "
                              f"{f.bus_lost_s:g} s, then hold and land")  # fmt: skip
        return self.bus_lost_at is not None

    def _bus_abort(self, now: float) -> Abort | None:
        assert self.bus_lost_at is not None
        if now - self.bus_lost_at < self.faults.bus_lost_s:
            return None
        self.action = "land_all"
        lost_s, most_s = now - self.bus_lost_at, self.faults.bus_lost_s
        why = f"bus lost for {lost_s:.2f} s (faults.bus_lost_s = {most_s:g}): hold and land"
        return Abort(AbortKind.BUS, why)
