"""When a vehicle repeats its last event sample as a KEEPALIVE: backing-off repeats, denser
while the vehicle sees loss.

The event trigger sends (γ_i, γ̇_i) once, when the self-estimate drifts past h; a receiver that
lost that one message keeps propagating the previous sample until the sender's next event,
which on the paper mission can be 15 s away. A keepalive re-sends the LAST event sample
unchanged (its own t_s, γ, γ̇: receivers propagate it exactly as the original; only the
message's sequence number is new), so a receiver that holds it already learns nothing and
treats it as a no-op (`coordination._receive`: a sample replaces the held one only if it is
stamped later), and one that missed it is repaired.

Schedule. After each event (or the initial transmission) at t_e the sample is repeated at
t_e + first_s·2^k, k = 0, 1, 2, …, the gaps doubling until they reach max_interval_s and then
staying there; the next event starts over. In one rule over t_e and the time of the last
keepalive t_k (t_k < t_e: none since that event):

    ref = max(t_e, t_k),   due when  t − ref ≥ clip(ref − t_e, first_s, max_interval_s)

Two such schedules: a sparse one (first_s, max_interval_s) while the vehicle has seen no loss,
and a dense one (lossy_first_s, lossy_max_interval_s) for lossy_hold_s after it last saw one.
A vehicle sees a loss on its own in-links, without any acknowledgement on the wire: when a
sample replaces the one it holds of neighbour j, its estimate of j jumps by |γ̂_new − γ̂_old|.
Without loss that jump is the sender's own self-estimate error at its event, just past h (the
receiver propagates the same sample the sender's self-estimator does): ≤ 1.25 h on the paper
mission, ≤ 1.8 h with 0.1 s of delay. A receiver that missed an event jumps by the error it
carried, 2–7 h at 30–60 % loss. So a jump > miss_factor·h (`missed`) means "I lost something";
the vehicle takes the network to be lossy and repeats its own samples densely.

Why (figures from `cpf simulate configs/missions/paper.toml --loss L --seed S`; the defaults are the
module constants below; the mission fields proposed for them, shared by every vehicle as h is,
are in [trigger]: keepalive_first_s (0: off), keepalive_max_interval_s,
keepalive_lossy_first_s, keepalive_lossy_max_interval_s, keepalive_lossy_hold_s,
keepalive_miss_factor):
- An event is sent because receivers' estimates are about to be wrong by more than h; right
  after it the sender cannot know who missed it. Backing off puts the repeats where a miss is
  most likely still uncorrected and costs log2(T/first_s) per silence of length T, not T·rate;
  while the trigger fires more often than first_s (the transient, the pace step) it costs
  nothing, because events repair by themselves.
- Without loss the paper mission's events are 0.2–1.5 s apart: a repeat 0.5 s after each one
  would double the traffic (1.41 % + 1.84 % of a 50 Hz broadcast). The sparse schedule (2 s,
  doubling to 8 s) costs 0.41 % there and repairs the long silences.
- At 60 % loss no fixed schedule within 2 % keeps the coordination error at arrival below
  0.05 s on every seed (the undisturbed fleet's own is 0.039 s); a dense repeat does, but
  costs as much without loss. Detecting loss gives each regime its schedule:

  schedule (`--keepalive`)   no loss: total   60 %: error at arrival     30 %: spread
                             (events 1.41 %)  max s1-5 / s1-20, total %   max s1-5
  off                        1.41 %           0.094 / 0.118, 1.31 %      0.031 s
  0.5:4 (fixed)              3.24 %           0.062 / -,     3.03 %      0.039 s
  1:4                        2.36 %           0.055 / -,     2.24 %      0.043 s
  2:8                        1.82 %           0.119 / -,     1.71 %      0.041 s
  0.5:0.5 (2 Hz repeat)      4.59 %           0.033 / 0.058, 4.56 %      0.032 s
  2:8/0.5:4                  1.82 %           0.046 / 0.114, 2.88 %      0.039 s
  2:8/0.5:1                  1.82 %           0.048 / 0.096, 3.06 %      0.035 s
  2:8/0.5:0.5 (default)      1.82 %           0.040 / 0.054, 3.74 %      0.039 s
  2:8/0.1:0.5                1.82 %           - / 0.062,     5.39 %      (s1-20) 0.042 s
  (the default's hold and factor: seeds 1-5, hold 5 s 0.059, 20 s 0.060; seeds 1-20, hold
  30 s 0.060, miss factor 1.5 0.061, 3 0.147)
  `cpf sweep` with a `keepalive = [...]` axis re-measures any of these.
- Delay is not loss as long as a delivered event's jump stays below miss_factor·h: at 0.2 s
  of delay without loss vehicles take delay for loss (keepalives 0.90 % instead of 0.41 %).
- A vehicle with no in-neighbour never sees a loss and keeps the sparse schedule.

Pure and array-friendly: `due` and `missed` take floats or (N,) arrays (parameters may be
per-lane arrays too, a batch of fleets); "off" is first_s = lossy_first_s = inf.

Public API:
    KeepaliveSchedule(first_s, max_interval_s, lossy_first_s, lossy_max_interval_s,
        lossy_hold_s, miss_factor): .due(t_s, last_event_t_s, last_keepalive_t_s,
        loss_seen_t_s) -> bool or (N,) bool; .missed(jump, h) -> bool or (N,) bool;
        .earliest_due_t_s(same arguments) (a lower bound of the next due time);
        KeepaliveSchedule.off(); .enabled
    DEFAULT_KEEPALIVE (the module constants), KEEPALIVE_OFF
    schedule_for(trigger) -> the mission's schedule (its [trigger] fields, once the schema has
        them; until then DEFAULT_KEEPALIVE)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KEEPALIVE_FIRST_S = 2.0  # first repeat after an event while no loss has been seen
KEEPALIVE_MAX_INTERVAL_S = 8.0  # longest gap between repeats, no loss seen
KEEPALIVE_LOSSY_FIRST_S = 0.5  # the same while loss has been seen
KEEPALIVE_LOSSY_MAX_INTERVAL_S = 0.5
KEEPALIVE_LOSSY_HOLD_S = 10.0  # how long one seen loss keeps the dense schedule
KEEPALIVE_MISS_FACTOR = 2.0  # an estimate jump > factor·h means a sample was lost
KEEPALIVE_BOUNDS_S = (0.02, 60.0)  # proposed bounds of the intervals (0 or absent: off)
_EPS_S = 1e-9  # ticks land on k·dt in floating point


@dataclass(frozen=True)
class KeepaliveSchedule:
    first_s: float | np.ndarray = KEEPALIVE_FIRST_S
    max_interval_s: float | np.ndarray = KEEPALIVE_MAX_INTERVAL_S
    lossy_first_s: float | np.ndarray = KEEPALIVE_LOSSY_FIRST_S
    lossy_max_interval_s: float | np.ndarray = KEEPALIVE_LOSSY_MAX_INTERVAL_S
    lossy_hold_s: float | np.ndarray = KEEPALIVE_LOSSY_HOLD_S
    miss_factor: float | np.ndarray = KEEPALIVE_MISS_FACTOR

    @classmethod
    def off(cls) -> KeepaliveSchedule:
        return cls(math.inf, math.inf, math.inf, math.inf, 0.0)  # misses still counted

    @classmethod
    def fixed(cls, first_s: float, max_interval_s: float) -> KeepaliveSchedule:
        """One backing-off schedule whatever the loss (the detector unused)."""
        return cls(first_s, max_interval_s, first_s, max_interval_s, 0.0, math.inf)

    @property
    def enabled(self) -> bool:
        return bool(np.any(np.isfinite(self.first_s)) or np.any(np.isfinite(self.lossy_first_s)))

    def due(self, t_s, last_event_t_s, last_keepalive_t_s, loss_seen_t_s=-math.inf):
        """Whether a keepalive is due at `t_s`, given the time of the last event (or initial
        transmission), of the last keepalive (−inf or anything before the event: none) and of
        the last loss seen (−inf: none)."""
        lossy = t_s - loss_seen_t_s <= self.lossy_hold_s
        if isinstance(lossy, bool):  # one vehicle: the same rule on floats, no array calls
            first = self.lossy_first_s if lossy else self.first_s
            longest = self.lossy_max_interval_s if lossy else self.max_interval_s
            arr = np.ndarray  # (a generator over the four: ~8 % of a vehicle's step)
            if not (isinstance(first, arr) or isinstance(longest, arr)
                    or isinstance(last_event_t_s, arr) or isinstance(last_keepalive_t_s, arr)):
                ref = max(last_event_t_s, last_keepalive_t_s)
                return bool(t_s - ref >= min(max(ref - last_event_t_s, first), longest) - _EPS_S)
        first = np.where(lossy, self.lossy_first_s, self.first_s)
        longest = np.where(lossy, self.lossy_max_interval_s, self.max_interval_s)
        ref = np.maximum(last_event_t_s, last_keepalive_t_s)
        gap = np.minimum(np.maximum(ref - last_event_t_s, first), longest)
        due = t_s - ref >= gap - _EPS_S
        return bool(due) if np.ndim(due) == 0 else due

    def earliest_due_t_s(self, t_s, last_event_t_s, last_keepalive_t_s, loss_seen_t_s):
        """A time before which `due` is False as long as neither an event, a keepalive nor a
        new loss seen changes its arguments (the vectorised fleet asks `due` only from then
        on): the sparse gap, or the smaller of both while loss is seen (its hold may end)."""
        ref = np.maximum(last_event_t_s, last_keepalive_t_s)
        since = ref - last_event_t_s
        quiet = np.minimum(np.maximum(since, self.first_s), self.max_interval_s)
        lossy = np.minimum(np.maximum(since, self.lossy_first_s), self.lossy_max_interval_s)
        return ref + np.where(t_s - loss_seen_t_s <= self.lossy_hold_s,
                              np.minimum(quiet, lossy), quiet)  # fmt: skip

    def missed(self, jump, h, lanes=None):
        """Whether an estimate's jump at a new sample says the receiver had lost one (`lanes`:
        the receivers' indices into per-lane parameters, for arrays of jumps)."""
        factor = self.miss_factor
        if lanes is not None and np.ndim(factor):
            factor = np.asarray(factor)[lanes]
        out = jump > factor * h
        return bool(out) if np.ndim(out) == 0 else out


DEFAULT_KEEPALIVE = KeepaliveSchedule()
KEEPALIVE_OFF = KeepaliveSchedule.off()
_FIELDS = ("first_s", "max_interval_s", "lossy_first_s", "lossy_max_interval_s", "lossy_hold_s",
           "miss_factor")  # fmt: skip


def schedule_for(trigger: object) -> KeepaliveSchedule:
    """The schedule a mission's [trigger] asks for: its keepalive_<field> values where the
    schema has them (keepalive_first_s = 0: off), the module constants for the others."""
    values = {f: getattr(trigger, f"keepalive_{f}", getattr(DEFAULT_KEEPALIVE, f))
              for f in _FIELDS}  # fmt: skip
    if values["first_s"] == 0:
        return KEEPALIVE_OFF
    return DEFAULT_KEEPALIVE if values == {f: getattr(DEFAULT_KEEPALIVE, f) for f in _FIELDS} \
        else KeepaliveSchedule(**values)  # fmt: skip
