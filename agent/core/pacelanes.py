"""The pace propagation of `agent.core.pace` over arrays of lanes (the vectorised fleet's
estimates, `agent.core.fleetcore`): the same segments, the same closed form
(`pace._segment_step`) and so the same floating-point operations, element by element.

Public API (pure):
    propagate_many(pace, b, x0, v0, t0_s, t1_s, u=0.0) -> (x1, v1)    arrays, as pace.propagate
    to_segment_start(pace, b, x, v, t_s, k) -> (x, v, t_s): lanes stamped before segment k's
        start propagated to it (u = 0), so that one pass of segment k goes on from there
"""

from __future__ import annotations

import bisect
import contextlib
import math
from functools import lru_cache

import numpy as np

from agent.core.npcalls import count_nonzero as _count
from agent.core.pace import PaceSchedule, _segment_step, propagate


@lru_cache(maxsize=32)
def _table(pace: PaceSchedule):
    """The schedule's segments as arrays: start, end, rate at start, slope, finite start, and
    whether any segment ramps."""
    starts = np.asarray(pace._starts, dtype=float)
    ends = np.append(starts[1:], math.inf)
    rate0 = np.array([s.rate0 for s in pace._segs])
    slope = np.array([s.slope for s in pace._segs])
    return (starts, ends, rate0, slope, np.where(np.isfinite(starts), starts, 0.0),
            bool(slope.any()))  # fmt: skip


def propagate_many(pace: PaceSchedule, b, x0, v0, t0_s, t1_s: float, u=0.0):
    """`pace.propagate` for (n,) arrays from their times `t0_s` to the common time `t1_s`: the
    same segments in the same order, element by element (pass j runs every element's j-th
    segment of [t0, t1]; usually one pass)."""
    starts, ends, rate0, slope, start_fin, ramps = _table(pace)
    x, v = np.array(x0, dtype=float), np.array(v0, dtype=float)
    t0 = np.asarray(t0_s, dtype=float)
    if t0.shape != x.shape:
        t0 = np.broadcast_to(t0, x.shape)
    t1 = float(t1_s)
    ub = np.asarray(u, dtype=float) / b
    k = bisect.bisect_left(pace._starts, t1) - 1
    if x.size and starts[k] <= t0.min() and t0.max() <= t1:  # all in t1's segment: one pass
        sl = slope[k] if ramps else 0.0
        ra = rate0[k] + sl * (t0 - start_fin[k]) if sl != 0.0 else rate0[k]
        return _segment_step(x, v, ra + ub, sl, b, t1 - t0, np.exp)
    back = t0 > t1
    some_back = bool(back.any())
    k0 = np.searchsorted(starts, t0, side="right") - 1
    k1 = np.maximum(k0, bisect.bisect_left(pace._starts, t1) - 1)
    span = k1 - k0  # 0 where back
    passes = int(span.max(initial=0)) + 1
    top = len(starts) - 1
    # Lanes past their last segment compute garbage, unused; so may the back lanes.
    with np.errstate(all="ignore") if passes > 1 or some_back else contextlib.nullcontext():
        for j in range(passes):
            k = k0 if j == 0 else np.minimum(k0 + j, top)  # type: ignore[assignment]  # int, then per lane
            a = t0 if j == 0 else starts[k]
            c = np.where(k == k1, t1, ends[k]) if passes > 1 else t1
            sl = slope[k] if ramps else 0.0
            ra = np.where(sl != 0.0, rate0[k] + sl * (a - start_fin[k]), rate0[k]) if ramps \
                else rate0[k]  # fmt: skip
            xs, vs = _segment_step(x, v, ra + ub, sl, b, c - a, np.exp)
            if j == 0:  # every lane has a first segment (the back lanes are redone below)
                x, v = xs, vs
            else:
                live = j <= span
                x, v = np.where(live, xs, x), np.where(live, vs, v)
    for n in np.flatnonzero(back) if some_back else ():  # stamped in the future: rare, scalar
        uu = float(np.broadcast_to(u, x.shape)[n])
        bb = float(np.broadcast_to(b, x.shape)[n])
        x[n], v[n] = propagate(pace, bb, float(x0[n]), float(v0[n]), float(t0[n]), t1, uu)
    return x, v


def to_segment_start(pace: PaceSchedule, b, x, v, t_s, k: int):
    """Lanes (u = 0) stamped before pace segment k's start, propagated to it by the passes
    `propagate_many` would run on them up to there: going on from the start, in segment k, it
    computes what it would from their own stamps. `b` is 0-d or per lane; new arrays."""
    start = pace._starts[k]
    old = t_s < start
    if not _count(old):
        return x, v, t_s
    x, v, t_s = x.copy(), v.copy(), t_s.copy()
    x[old], v[old] = propagate_many(pace, b if np.ndim(b) == 0 else b[old], x[old], v[old],
                                    t_s[old], start)  # fmt: skip
    t_s[old] = start
    return x, v, t_s
