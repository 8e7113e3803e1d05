"""When a vehicle repeats its last event sample as a KEEPALIVE: repeats that back off.

The event trigger sends (γ_i, γ̇_i) once, when the self-estimate drifts past h; a receiver that
lost that one message keeps propagating the previous sample until the sender's next event,
which on the paper mission can be 15 s away. A keepalive re-sends the LAST event sample
unchanged (its own t_s, γ, γ̇: receivers propagate it exactly as the original; only the
message's sequence number is new), so a receiver that holds it already learns nothing and
treats it as a no-op (`coordination._receive`: a sample replaces the held one only if it is
stamped later), and one that missed it is repaired.

Schedule: after each event (or the initial transmission) the sample is repeated at
t_e + first_s·2^k, k = 0, 1, 2, …, the gaps doubling until they reach max_interval_s and then
staying there; the next event starts over. In one rule over the time of the last event t_e
and of the last keepalive t_k (t_k < t_e: none since that event):

    ref = max(t_e, t_k),   due when  t − ref ≥ clip(ref − t_e, first_s, max_interval_s)

Why this one (figures from `cpf simulate configs/missions/paper.toml`, seeds 1–5; the module
constants below are the defaults, the mission fields proposed for them are
[coordination] keepalive_first_s and keepalive_max_interval_s):
- An event is sent because receivers' estimates are about to be wrong by more than h, and
  right after it the sender does not know who missed it; the error of a receiver that missed
  it grows with the time since the event, so the repair is worth most soon after the event
  and the repeats thin out later: with loss p a receiver is still unrepaired after k repeats
  with probability p^(k+1), while the cost per silent stretch of length T is about
  log2(T / first_s) messages, not T·rate.
- While the trigger fires often (the transient, the pace step) events are closer than
  first_s and no keepalive is sent at all: repair costs nothing where events repair by
  themselves. The cost is paid in the long silences, where a missed sample hurts most.
- The cap bounds how long a loss can last late in a long silence.
Alternatives measured (see the report of the keepalive branch): a slow periodic repeat (every
P seconds) costs ≈ 1/(P·rate) of a broadcast (1 s: +2 %, over budget) and repairs late; a
single repeat after each event leaves p² unrepaired.

Pure and array-friendly: `due` takes floats or (N,) arrays (parameters may be per-lane
arrays too, a batch of fleets); "off" is first_s = inf (never due).

Public API:
    KeepaliveSchedule(first_s, max_interval_s): .due(t_s, last_event_t_s, last_keepalive_t_s)
        -> bool or (N,) bool;  KeepaliveSchedule.off();  .enabled
    DEFAULT_KEEPALIVE (the module constants), KEEPALIVE_OFF
    keepalive_due(schedule, t_s, last_event_t_s, last_keepalive_t_s)  (the same, a function)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KEEPALIVE_FIRST_S = 0.5  # the first repeat after an event ([coordination] keepalive_first_s)
KEEPALIVE_MAX_INTERVAL_S = 4.0  # the longest gap between repeats (keepalive_max_interval_s)
KEEPALIVE_FIRST_BOUNDS_S = (0.02, 60.0)  # proposed bounds of both fields (0 or absent: off)
_EPS_S = 1e-9  # ticks land on k·dt in floating point


@dataclass(frozen=True)
class KeepaliveSchedule:
    first_s: float | np.ndarray = KEEPALIVE_FIRST_S
    max_interval_s: float | np.ndarray = KEEPALIVE_MAX_INTERVAL_S

    @classmethod
    def off(cls) -> KeepaliveSchedule:
        return cls(math.inf, math.inf)

    @property
    def enabled(self) -> bool:
        return bool(np.any(np.isfinite(self.first_s)))

    def due(self, t_s, last_event_t_s, last_keepalive_t_s):
        """Whether a keepalive is due at `t_s`, given the time of the last event (or initial
        transmission) and of the last keepalive (−inf or anything before the event: none)."""
        return keepalive_due(self, t_s, last_event_t_s, last_keepalive_t_s)


DEFAULT_KEEPALIVE = KeepaliveSchedule()
KEEPALIVE_OFF = KeepaliveSchedule.off()


def keepalive_due(schedule: KeepaliveSchedule, t_s, last_event_t_s, last_keepalive_t_s):
    ref = np.maximum(last_event_t_s, last_keepalive_t_s)
    since = ref - last_event_t_s
    gap = np.minimum(np.maximum(since, schedule.first_s), schedule.max_interval_s)
    due = t_s - ref >= gap - _EPS_S
    return bool(due) if np.ndim(due) == 0 else due
