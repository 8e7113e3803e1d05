"""START negotiation while READY: which START epoch the vehicle flies, and when it begins.

- The first acceptable START wins. One whose epoch is more than `MAX_START_AHEAD_S` ahead of
  the wall clock is refused (a wrong clock or a typo); a later START with another epoch is
  logged as a conflict and ignored (each distinct epoch once: repeats are normal).
- While hovering, a START whose epoch is more than `max_late_start_s` in the past is refused
  (joining late would jump γ); a repeat of that same epoch is ignored. The vehicle begins one
  tick (plus its run-up) before the epoch. A START that comes too late for the run-up skips
  it: the vehicle starts from the hover at the epoch.
- With `auto_start`, the lowest vehicle id publishes a START `auto_start_delay_s` ahead once
  every vehicle of the mission is READY (READY or a READY status heard within three status
  periods plus a second), repeated every `AUTO_START_REPEAT_S`, and adopts it itself.
- Every `waiting_report_s` it says which vehicles are not READY and that no START has
  arrived, or when the START it has is due.
- After `UNHEARD_AFTER_S` in READY, vehicles from which no authenticated STATUS was ever
  heard are named once (`unheard_vehicles`: "no authenticated message from vehicles [3]:
  different key or mission file?"), with the count of records that failed authentication
  (`auth_failures`, kept up to date by the intake: a record whose tag fails cannot be trusted
  to say who sent it), and again whenever that set changes. Such a vehicle is never READY, so
  the auto-start leader never starts without it.

- A restarted agent learns the epoch of a mission under way (`under_way`): from a START it
  heard, else from the authenticated STATUS of vehicles whose mission clock runs (t_s ≥ 0 at
  sending, in any phase from COORDINATING to DONE: epoch = wall at receipt − t_s, the smallest
  over the records, as delivery only ever adds delay); `peer_clock` keeps the newest STATUS
  (t_s, γ, γ̇, flags) of each vehicle COORDINATING or ARRIVED.

Pure but for its own state: every method takes the time (`now`, monotonic seconds; `wall`,
Unix seconds) and returns what to log as (event, fields) records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from protocol.lifecycle import Phase
from protocol.wire import Message

MAX_START_AHEAD_S = 60.0  # a START epoch further ahead is refused (a wrong clock or a typo)
AUTO_START_REPEAT_S = 0.2  # the leader repeats its START this often (the bus is lossy)
SAME_EPOCH_S = 1e-3  # START epochs closer than this are the same START
UNHEARD_AFTER_S = 10.0  # in READY this long without a word from a vehicle: name it

Record = tuple[str, dict[str, Any]]  # one event-log line: (event, fields)


class StartTuning(Protocol):
    """The tuning read (`agent.runtime.config.FlightTuning` has it)."""

    @property
    def max_late_start_s(self) -> float: ...
    @property
    def auto_start_delay_s(self) -> float: ...
    @property
    def waiting_report_s(self) -> float: ...
    @property
    def status_period_s(self) -> float: ...


@dataclass
class Decision:
    """What one READY tick decided."""

    records: list[Record] = field(default_factory=list)
    publish_epoch_s: float | None = None  # publish START with this epoch now
    begin: bool = False  # the START is due: leave READY now, flying `run_up_s`
    run_up_s: float = 0.0


class StartNegotiation:
    def __init__(
        self,
        vehicle_id: int,
        ids: tuple[int, ...] | list[int],
        tuning: StartTuning,
        period_s: float,
        *,
        auto_start: bool = False,
        cmd_key: str = "cmd",
    ) -> None:
        self.vid = vehicle_id
        self.ids = tuple(ids)
        self.tuning = tuning
        self.period_s = period_s
        self.auto_start = auto_start
        self.cmd_key = cmd_key
        self.leader = vehicle_id == min(self.ids)
        self.epoch_s: float | None = None
        self.start_from: int | None = None
        self.peer_phase: dict[int, tuple[int, float]] = {}  # vehicle → (phase code, now)
        self._seen: set[float] = set()  # epochs already refused or reported
        self._auto_epoch: float | None = None
        self._next_auto_publish = 0.0
        self._origin: float | None = None
        self._next_report = 0.0
        self.auth_failures = 0  # records refused for their tag (set by the intake)
        self._unheard_said: tuple[int, ...] = ()
        self.peer_clock: dict[int, Message] = {}  # newest STATUS of a vehicle under way
        self._status_epochs: dict[int, float] = {}  # vehicle → smallest wall − t_s

    # --- from the bus ----------------------------------------------------------------------

    def on_start(self, epoch_s: float, sender: int, wall: float) -> list[Record]:
        """A START on the command key."""
        if epoch_s in self._seen and self.epoch_s is None:
            return []  # refused before: a repeat of it is refused again, silently
        if self.epoch_s is not None:
            if abs(epoch_s - self.epoch_s) > SAME_EPOCH_S and epoch_s not in self._seen:
                self._seen.add(epoch_s)
                why = (f"ignored: already starting at epoch {self.epoch_s:.3f} "
                       f"(from {self.start_from})")  # fmt: skip
                return [("start_conflict", {"epoch_s": epoch_s, "sender": sender, "why": why})]
            return []
        ahead_s = epoch_s - wall
        if ahead_s > MAX_START_AHEAD_S:
            self._seen.add(epoch_s)
            why = (f"START epoch is {ahead_s:.1f} s ahead, more than {MAX_START_AHEAD_S:g} s; "
                   "check the sender's clock and send a new START.")  # fmt: skip
            return [("start_refused", {"epoch_s": epoch_s, "sender": sender, "why": why})]
        self.epoch_s, self.start_from = epoch_s, sender
        return [("start_received", {"epoch_s": epoch_s, "sender": sender, "in_s": ahead_s})]

    def on_peer(
        self, sender: int, code: int, now: float, message: Message | None = None,
        wall: float | None = None,
    ) -> None:  # fmt: skip
        """A STATUS or READY from another vehicle (`message` itself, received at `wall`)."""
        self.peer_phase[sender] = (code, now)
        if message is None or wall is None:
            return
        if message.t_s >= 0.0:  # its mission clock runs: the mission started
            epoch = wall - message.t_s
            self._status_epochs[sender] = min(epoch, self._status_epochs.get(sender, epoch))
        if code in (Phase.COORDINATING, Phase.ARRIVED) and message.t_s >= 0.0:
            self.peer_clock[sender] = message
        else:
            self.peer_clock.pop(sender, None)

    def under_way(self) -> tuple[float, str] | None:
        """The epoch of a mission under way and where it was learnt, if known (module
        docstring); the START heard wins."""
        if self.epoch_s is not None:
            return self.epoch_s, f"START from {self.start_from}"
        if not self._status_epochs:
            return None
        who = sorted(self._status_epochs)
        return min(self._status_epochs.values()), f"STATUS of vehicles {who}"

    def ready_vehicles(self, now: float) -> set[int]:
        fresh_s = 3 * self.tuning.status_period_s + 1.0
        return {self.vid} | {
            vid
            for vid, (code, seen) in self.peer_phase.items()
            if code == Phase.READY and now - seen < fresh_s
        }

    # --- while hovering --------------------------------------------------------------------

    def begin_waiting(self, now: float) -> None:
        """The hover began at `now`: the first waiting report is one `waiting_report_s` on."""
        self._origin = now
        self._next_report = now + self.tuning.waiting_report_s

    def poll(self, now: float, wall: float, run_up_s: float) -> Decision:
        """One READY tick, the vehicle needing `run_up_s` before the epoch."""
        if self._origin is None:
            self.begin_waiting(now)
        out = Decision(run_up_s=run_up_s)
        if self.epoch_s is not None:
            late_s = wall - self.epoch_s
            if late_s > self.tuning.max_late_start_s:
                why = (f"START epoch is {late_s:.1f} s in the past; joining late would jump "
                       "γ. Send a new START.")  # fmt: skip
                out.records.append(("start_refused", {"epoch_s": self.epoch_s, "why": why}))
                self._seen.add(self.epoch_s)
                self.epoch_s = None
            elif late_s >= -self.period_s - out.run_up_s:
                if out.run_up_s and late_s > 2 * self.period_s - out.run_up_s:
                    why = (f"START came {-late_s:.2f} s before its epoch; the run-up "
                           f"needs {out.run_up_s:.2f} s, so the vehicle starts from the hover")
                    out.records.append(("run_up_skipped", {"why": why}))
                    out.run_up_s = 0.0
                    if late_s < -self.period_s:
                        return out  # hover on until one tick before the epoch
                out.begin = True
                return out
        assert self._origin is not None
        if now - self._origin >= UNHEARD_AFTER_S:
            out.records.extend(self._unheard())
        ready = self.ready_vehicles(now)
        missing = sorted(set(self.ids) - ready)
        if self.auto_start and self.leader and not missing and self._auto_epoch is None:
            self._auto_epoch = wall + self.tuning.auto_start_delay_s
            out.records.append(("auto_start", {"epoch_s": self._auto_epoch}))
        if self._auto_epoch is not None and now >= self._next_auto_publish:
            out.publish_epoch_s = self._auto_epoch
            self._next_auto_publish = now + AUTO_START_REPEAT_S
            if self.epoch_s is None and self._auto_epoch not in self._seen:
                self.epoch_s, self.start_from = self._auto_epoch, self.vid
        if now < self._next_report:
            return out
        self._next_report = now + self.tuning.waiting_report_s
        if self.epoch_s is not None:
            in_s = self.epoch_s - wall
            why = f"START at {self.epoch_s:.3f} (from {self.start_from}), in {in_s:.1f} s"
            out.records.append(
                ("start_pending", {"epoch_s": self.epoch_s, "in_s": in_s, "why": why})
            )
        else:
            why = "no START received on " + self.cmd_key
            if missing:
                why += f"; vehicles not READY: {missing}"
            elif self.auto_start and not self.leader:
                why += f"; vehicle {min(self.ids)} starts the mission"
            fields = {"why": why, "ready": sorted(ready), "hovering_s": now - self._origin}
            out.records.append(("waiting_for_start", fields))
        return out

    def _unheard(self) -> list[Record]:
        """The vehicles never heard from, once per distinct set (module docstring)."""
        unheard = tuple(v for v in self.ids if v != self.vid and v not in self.peer_phase)
        if unheard == self._unheard_said:
            return []
        self._unheard_said = unheard
        if not unheard:
            return []
        why = (f"no authenticated message from vehicles {list(unheard)}: different key or "
               "mission file?")  # fmt: skip
        if self.auth_failures:
            why += f" ({self.auth_failures} records failed authentication)"
        fields = {"vehicles": list(unheard), "auth_failures": self.auth_failures, "why": why}
        return [("unheard_vehicles", fields)]
