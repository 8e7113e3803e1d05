"""The held samples of the vectorised fleet (`agent.core.fleetcore`) after a delivery: what
`agent.core.coordination._receive` does for one receiver, for every edge at once.

A sample is believable when its time is within the clock skew of now (and not before the
mission), its γ within [−t_f, 2·t_f] and its γ̇ within MAX_GAMMA_DOT (each range is False for
NaN and ±inf); a believable sample replaces its edge's held one if it is newer (or the held
one is the initial placeholder, seq < 0), else it counts as stale. Several samples for one
edge are taken in delivery order.

Public API (pure):
    receive(params, state, received, t_s) -> (held, ignored_stale, ignored_malformed)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from agent.core.coordination import MAX_CLOCK_SKEW_S, MAX_GAMMA_DOT
from agent.core.npcalls import count_nonzero as _count

if TYPE_CHECKING:
    from agent.core.fleetcore import FleetParams, FleetState, Received


def receive(params: FleetParams, state: FleetState, rx: Received | None, t_s: float):
    """(held [t_s, seq, γ, γ̇] (E,) each, ignored_stale, ignored_malformed) after `rx`: each
    believable sample newer than its edge's replaces it, one per edge per round in delivery
    order; new arrays, the state's shared when nothing is received."""
    held = [state.held_t_s, state.held_seq, state.held_gamma, state.held_gamma_dot]
    stale, bad = state.ignored_stale, state.ignored_malformed
    if rx is None or len(rx) == 0:  # states are never changed in place: share the arrays
        return held, stale, bad
    held = [a.copy() for a in held]
    t, g, gd = rx.t_s, rx.gamma, rx.gamma_dot
    # Believable (each range is False for NaN and ±inf, so finite too).
    ok = (t <= t_s + MAX_CLOCK_SKEW_S) & (t >= -MAX_CLOCK_SKEW_S) & (g >= -params.t_f_s) \
        & (g <= 2.0 * params.t_f_s) & (np.abs(gd) <= MAX_GAMMA_DOT)  # fmt: skip
    edges = rx.edge.tolist()
    if _count(ok) == ok.size and len(set(edges)) == len(edges):  # the usual delivery
        e, seq = rx.edge, rx.seq
        newer = (t > held[0][e]) | ((t == held[0][e]) & (held[1][e] < 0))
        if _count(newer) != newer.size:
            stale = stale + np.bincount(params.recv[e[~newer]], minlength=params.n)
            e, t, seq, g, gd = e[newer], t[newer], seq[newer], g[newer], gd[newer]
        for a, src in zip(held, (t, seq, g, gd), strict=True):
            a[e] = src
        return held, stale, bad
    stale = stale.copy()
    bad = bad + np.bincount(params.recv[rx.edge[~ok]], minlength=params.n)
    rest = np.flatnonzero(ok)
    while rest.size:  # one sample per edge per round, in delivery order
        edges = rx.edge[rest].tolist()
        if len(set(edges)) == len(edges):
            now, rest = rest, rest[:0]
        else:
            _, first = np.unique(rx.edge[rest], return_index=True)
            now, rest = rest[first], np.delete(rest, first)
        e = rx.edge[now]
        newer = (t[now] > held[0][e]) | ((t[now] == held[0][e]) & (held[1][e] < 0))
        stale += np.bincount(params.recv[e[~newer]], minlength=params.n)
        e, now = e[newer], now[newer]
        for a, src in zip(held, (t, rx.seq, g, gd), strict=True):
            a[e] = src[now]
    return held, stale, bad
