"""The desired pace γ̇_d(t) and the exact propagation of γ̈ = −b(γ̇ − γ̇_d(t)) + u.

γ̇_d is piecewise linear in t: constant levels joined by steps, or by ramps of slope
±ramp_per_s2 when the mission asks for a rate-limited pace (a ramp starts at its step time and
runs until it reaches the new level, or until the next step starts a new ramp from wherever the
pace has got to). Before t = 0 the pace is its initial value.

Because γ̇_d is linear on each segment, the second-order system

    ẍ = −b (ẋ − γ̇_d(t)) + u,   u constant

has a closed form on each segment: with r(t) = γ̇_d(t) + u/b = r0 + s·τ on the segment,
    ẋ(τ) = r(τ) − s/b + C e^(−bτ),             C = ẋ0 − r0 + s/b
    x(τ) = x0 + r0 τ + s τ²/2 − s τ/b + C (1 − e^(−bτ))/b.
`propagate` chains the segments between two times, so the neighbour estimator (u = 0) and one
control tick of the coordination law (u held over the tick) are both exact, not Euler.

Public API:
    PaceSchedule.from_spec(spec: protocol.mission.PaceSpec)
    PaceSchedule(initial, steps=((t_s, rate), ...), ramp_per_s2=None)
    .rate(t_s) -> γ̇_d,  .accel(t_s) -> γ̈_d,  .integral(t0_s, t1_s) -> ∫ γ̇_d dt
    .knots -> tuple of segment start times
    propagate(pace, b, x0, v0, t0_s, t1_s, u=0.0) -> (x1, v1)     for t1_s >= t0_s
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class _Segment:
    t0_s: float
    rate0: float
    slope: float  # d rate / dt on the segment, 1/s

    def rate_at(self, t_s: float) -> float:
        return self.rate0 + self.slope * (t_s - self.t0_s) if self.slope else self.rate0


class PaceSchedule:
    def __init__(
        self,
        initial: float,
        steps: tuple[tuple[float, float], ...] | list[tuple[float, float]] = (),
        ramp_per_s2: float | None = None,
    ) -> None:
        self.initial = float(initial)
        self.steps = tuple((float(t), float(r)) for t, r in steps)
        self.ramp_per_s2 = None if ramp_per_s2 is None else float(ramp_per_s2)
        segs = [_Segment(-math.inf, self.initial, 0.0)]
        for k, (t_s, target) in enumerate(self.steps):
            here = self._rate_on(segs, t_s)
            if self.ramp_per_s2 is None or here == target:
                segs.append(_Segment(t_s, target, 0.0))
                continue
            slope = math.copysign(self.ramp_per_s2, target - here)
            t_reach = t_s + (target - here) / slope
            segs.append(_Segment(t_s, here, slope))
            next_t = self.steps[k + 1][0] if k + 1 < len(self.steps) else math.inf
            if t_reach < next_t:
                segs.append(_Segment(t_reach, target, 0.0))
        self._segs = tuple(segs)
        self._starts = [s.t0_s for s in segs]

    @classmethod
    def from_spec(cls, spec) -> PaceSchedule:
        return cls(spec.initial, tuple((s.t_s, s.rate) for s in spec.steps), spec.ramp_per_s2)

    @staticmethod
    def _rate_on(segs: list[_Segment], t_s: float) -> float:
        return segs[-1].rate_at(t_s)

    @property
    def knots(self) -> tuple[float, ...]:
        return tuple(self._starts[1:])

    def _seg(self, t_s: float) -> _Segment:
        return self._segs[bisect.bisect_right(self._starts, t_s) - 1]

    def rate(self, t_s: float) -> float:
        # `_seg` written out (the coordination step asks this every tick); the rate is the
        # segment's own `rate_at`, not a copy of its formula
        return self._segs[_bisect_right(self._starts, t_s) - 1].rate_at(t_s)

    def accel(self, t_s: float) -> float:
        return self._seg(t_s).slope

    def pieces(self, t0_s: float, t1_s: float):
        """(start, end, segment) for each segment overlapping [t0_s, t1_s]."""
        k = bisect.bisect_right(self._starts, t0_s) - 1
        t = t0_s
        while True:
            seg = self._segs[k]
            end = self._starts[k + 1] if k + 1 < len(self._segs) else math.inf
            stop = min(end, t1_s)
            yield t, stop, seg
            if stop >= t1_s:
                return
            t, k = stop, k + 1

    def integral(self, t0_s: float, t1_s: float) -> float:
        """∫_{t0}^{t1} γ̇_d(t) dt (negative if t1 < t0)."""
        if t1_s < t0_s:
            return -self.integral(t1_s, t0_s)
        total = 0.0
        for a, c, seg in self.pieces(t0_s, t1_s):
            ra = seg.rate_at(a)
            total += ra * (c - a) + 0.5 * seg.slope * (c - a) ** 2
        return total


_bisect_right, _exp = bisect.bisect_right, math.exp


def _segment_step(x, v, r0, s, b, tau, exp=math.exp):
    """One segment's closed form; floats with math.exp, arrays over vehicles with np.exp."""
    decay = exp(-b * tau)
    c = v - r0 + s / b
    x1 = x + r0 * tau + 0.5 * s * tau * tau - s * tau / b + c * (1.0 - decay) / b
    v1 = r0 + s * tau - s / b + c * decay
    return x1, v1


def propagate(
    pace: PaceSchedule,
    b: float,
    x0: float,
    v0: float,
    t0_s: float,
    t1_s: float,
    u: float = 0.0,
) -> tuple[float, float]:
    """Exact (x, ẋ) at t1 of ẍ = −b(ẋ − γ̇_d(t)) + u from (x0, v0) at t0.

    For t1 < t0 the closed form of the segment holding t0 is run backwards (exact unless a
    pace knot lies in between; used only for samples stamped slightly in the future).
    """
    if t1_s < t0_s:
        seg = pace._seg(t0_s)
        r0 = pace.rate(t0_s) + u / b
        return _segment_step(x0, v0, r0, seg.slope, b, t1_s - t0_s)
    starts = pace._starts
    k = _bisect_right(starts, t0_s) - 1
    if k + 1 == len(starts) or t1_s <= starts[k + 1]:  # within t0's segment
        # `_segment_step` from `seg.rate_at(t0_s) + u / b`, written out (the same operations
        # in the same order): the coordination step propagates four times a tick.
        seg = pace._segs[k]
        s = seg.slope
        r0 = (seg.rate0 + s * (t0_s - seg.t0_s) if s else seg.rate0) + u / b
        tau = t1_s - t0_s
        decay = _exp(-b * tau)
        c = v0 - r0 + s / b
        return (x0 + r0 * tau + 0.5 * s * tau * tau - s * tau / b + c * (1.0 - decay) / b,
                r0 + s * tau - s / b + c * decay)  # fmt: skip
    x, v = x0, v0
    for a, c, seg in pace.pieces(t0_s, t1_s):
        x, v = _segment_step(x, v, seg.rate_at(a) + u / b, seg.slope, b, c - a)
    return x, v
