"""The vectorised fleet's estimator lanes (`agent.core.fleetcore`) carried to each tick.

Every tick propagates, from its own time to t_s, each vehicle's own (γ, γ̇) under its held u
and the *fixed lanes*: each held sample (one per edge) and each vehicle's own last transmission
(its self-estimator), under u = 0. The fixed lanes change only at an event or a delivery, so
they are gathered once per change (`fixed_lanes`), with what their closed form needs that does
not depend on t_s; while they hold in a flat segment, their values at the next ticks are
computed at once and kept by exact tick time (`_ahead`, the look-ahead).

Inside one flat pace segment (slope 0: every segment of a step schedule) the closed form of
`agent.core.pace._segment_step` reduces to
    x1 = x + r0·τ + c·(1 − e^(−bτ))/b,   v1 = r0 + c·e^(−bτ),   c = v − r0
bit for bit: its slope terms are +0.0 there, and adding or subtracting +0.0 changes only a
−0.0, which no lane's r0·τ or γ̇ − r0 can be (γ̇_d > 0, τ ≥ 0). Elsewhere (a ramp, a lane from
before the segment or stamped in the future) `propagate_many` runs every lane.

Public API (pure):
    Lanes (x, v, t_s, t_lo, t_hi, k, flat, ahead)
    fixed_lanes(params, held (t, γ, γ̇), own (t, γ, γ̇), k) -> Lanes
    propagate_lanes(params, state, lanes | None, held, t_s, own=True)
        -> (γ, γ̇, x, v, lanes, clamped): own lanes (if `own`) and fixed lanes at t_s
    propagate_fixed(params, b, x, v, t, t_s) -> (x, v): `propagate_many` of lanes under u = 0
"""

from __future__ import annotations

import bisect
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from agent.core.npcalls import count_nonzero as _count
from agent.core.pacelanes import propagate_many, to_segment_start

if TYPE_CHECKING:
    from agent.core.fleetcore import FleetParams, FleetState


class Lanes(NamedTuple):
    x: np.ndarray  # (E + N,) γ of each held sample, then of each own last transmission
    v: np.ndarray
    t_s: np.ndarray  # moved on to pace segment k's start if older
    t_lo: float
    t_hi: float
    k: int  # the pace segment they were gathered for
    flat: tuple | None  # segment k is flat: (its rate r0, c = v − r0); None: it ramps
    # In a flat segment, the lanes at the next ticks (`_ahead`): {t_s: row j}, and under None
    # the rows: (x, v) arrays (K, E + N) and, per row, whether a lane is at t_f (fleet_step
    # clamps such a row); {None: None}: propagated once, alone (new lanes), no rows yet; {}:
    # not yet used.
    ahead: dict


def fixed_lanes(params: FleetParams, held: tuple, own: tuple, k: int) -> Lanes:
    """The fixed lanes ((t, γ, γ̇) arrays each of the held samples and own transmissions),
    moved on to pace segment k's start if older."""
    x, v, t = (np.concatenate([held[c], own[c]]) for c in (1, 2, 0))
    c = params._consts
    x, v, t = to_segment_start(params.pace, c.b_fixed, x, v, t, k)
    seg = params.pace._segs[k]
    r = np.array(seg.rate0)  # 0-d: numpy combines it with arrays faster than a float
    flat = (r, v - r) if seg.slope == 0.0 else None
    ts = t.tolist()
    return Lanes(x, v, t, min(ts), max(ts), k, flat, {})


def propagate_fixed(params: FleetParams, b, x: np.ndarray, v: np.ndarray, t: np.ndarray,
                    t_s: float):  # fmt: skip
    """`propagate_many(params.pace, b, x, v, t, t_s)` (u = 0), by the flat segment's form
    when every lane lies in t_s's segment and it is flat."""
    pace = params.pace
    seg = pace._segs[bisect.bisect_left(pace._starts, t_s) - 1]
    ts = t.tolist()
    if ts and seg.slope == 0.0 and seg.t0_s <= min(ts) and max(ts) <= t_s:
        r, tau = seg.rate0, t_s - t
        decay = np.exp(-b * tau)
        return _flat_step(x, r, v - r, b, tau, decay, 1.0 - decay)
    return propagate_many(pace, b, x, v, t, t_s)


def _flat_step(x, r0, c, b, tau, decay, fade):
    """(x1, v1) of the flat segment's form (module docstring): rate r0, c = v − r0, decay =
    e^(−bτ), fade = 1 − decay (given: the callers have them at hand, or remembered)."""
    return x + r0 * tau + c * fade / b, r0 + c * decay


def _own_decay(c, tau: float) -> tuple:
    """(e^(−bτ), [τ, 1 − e^(−bτ)] (2, N)) of the own lanes' step τ, remembered: τ = t_k −
    t_(k−1) takes a dozen values (k·dt − (k − 1)·dt in floating point)."""
    got = c.decay.get(tau)
    if got is None:
        if len(c.decay) >= 256:
            c.decay.clear()
        decay = np.exp(c.neg_b * np.array(tau))
        n = c.no.size
        got = c.decay[tau] = (decay, np.stack([np.full(n, tau), np.broadcast_to(1.0 - decay, n)]))
    return got


def _own_step(c, gamma, gamma_dot, u, r, t_s: float, t0: float) -> tuple:
    """`_flat_step` of the own lanes (rate r + u/b) from t0 to t_s: r0·τ and c·(1 − e^(−bτ))
    as one product of [r0, c] (scratch rows) and [τ, 1 − e^(−bτ)]; the same operations."""
    decay, tau_fade = c.decay.get(t_s - t0) or _own_decay(c, t_s - t0)
    both, r0, cv, prod, r0_tau, c_fade = c.own
    np.add(r, u / c.b, r0)
    np.subtract(gamma_dot, r0, cv)
    np.multiply(both, tau_fade, prod)
    return gamma + r0_tau + c_fade / c.b, r0 + cv * decay


# Fixed lanes propagated for the next ticks at once: lanes last from one tick to hundreds (half
# of the paper's five vehicles' under 8 ticks; most of a 50-vehicle fleet's one or two), and a
# row is cheap only where the lanes are few. So new lanes are propagated for their first tick
# alone, as one tick does, and when they are still there at the next tick, for about
# _LANE_TICKS lane-ticks at once (16 ticks of the paper's 13 lanes, 4 of 150).
AHEAD_TICKS = 16
_LANE_TICKS = 600


def ahead_times(t_s: float, period_s: float | None, budget: int, width: int) -> list[float]:
    """t_s and, if it is a tick k·period_s, the next ticks (k + j)·period_s, computed as the
    callers compute their times: about `budget` element-ticks of `width` elements a tick,
    1 to AHEAD_TICKS ticks. A time off that grid (or no period): t_s alone."""
    k = round(t_s / period_s) if period_s else 0
    if not period_s or k * period_s != t_s:
        return [t_s]
    return [(k + j) * period_s for j in range(max(1, min(AHEAD_TICKS, budget // width)))]


def _ahead(params: FleetParams, lanes: Lanes, t_s: float) -> int:
    """Fill `lanes.ahead` and give t_s's row in it (always 0: t_s is the first): the rows
    (x, v, whether a lane is at t_f) kept in `lanes.ahead[None]`, at the `ahead_times` of
    t_s; the flat segment's form over (K, E + N) arrays, element by element what one tick
    computes (unclamped, as one tick's: fleet_step clamps a row with a lane at t_f)."""
    c, memo = params._consts, lanes.ahead
    times = ahead_times(t_s, params.period_s, _LANE_TICKS, lanes.x.size)
    tf = np.array(times)[:, None] - lanes.t_s
    df = np.exp(c.neg_b_fixed * tf)
    assert lanes.flat is not None, "the flat segment's form: the caller's condition"
    r, cf = lanes.flat
    x, v = _flat_step(lanes.x, r, cf, c.b_fixed, tf, df, c.one - df)
    done = x >= c.t_f_s
    flags = np.logical_or.reduce(done, axis=1).tolist() if _count(done) else [False] * len(times)
    memo.clear()
    memo.update(zip(times, range(len(times)), strict=True))
    memo[None] = (x, v, flags)
    return 0


def propagate_lanes(params: FleetParams, state: FleetState, lanes: Lanes | None, held: list,
                    t_s: float, own: bool = True):  # fmt: skip
    """(γ, γ̇) of every vehicle, and (x, v) of every fixed lane, at t_s (`propagate_many` of
    all lanes; the flat segment's form when it applies; not clamped at t_f), the fixed lanes,
    and whether a fixed lane is at t_f (None: not known). `own` False: (γ, γ̇) not needed
    (every vehicle has arrived), None in the flat segment's form."""
    pace, c = params.pace, params._consts
    k = bisect.bisect_left(pace._starts, t_s) - 1
    if lanes is None or lanes.k != k:
        lanes = fixed_lanes(params, (held[0], held[2], held[3]), state[6:9], k)
    t0 = state.t_s
    if lanes.flat is not None and pace._segs[k].t0_s <= min(t0, lanes.t_lo) \
            and lanes.t_hi <= t_s:  # fmt: skip
        r, cf = lanes.flat
        g = gd = None
        if own:
            g, gd = _own_step(c, state.gamma, state.gamma_dot, state.u, r, t_s, t0)
        memo = lanes.ahead
        j = memo.get(t_s)
        if j is None:
            if not memo:  # new lanes: this tick alone, as one tick does
                memo[None] = None
                tf = t_s - lanes.t_s
                df = np.exp(c.neg_b_fixed * tf)
                return (g, gd, *_flat_step(lanes.x, r, cf, c.b_fixed, tf, df, c.one - df),
                        lanes, None)  # fmt: skip
            j = _ahead(params, lanes, t_s)
        x, v, clamped = memo[None]
        return g, gd, x[j], v[j], lanes, clamped[j]
    n = params.n
    x, v = propagate_many(pace, c.b_lanes, np.concatenate([state.gamma, lanes.x]),
                          np.concatenate([state.gamma_dot, lanes.v]),
                          np.concatenate([np.full(n, t0), lanes.t_s]), t_s,
                          np.concatenate([state.u, c.zeros]))  # fmt: skip
    return x[:n], v[:n], x[n:], v[n:], lanes, None
