"""The arrays every tick of the vectorised fleet (`agent.core.fleetcore`) uses, built once per
`FleetParams` (its `_consts`): scalars as 0-d arrays (numpy combines those with arrays faster
than Python floats, to the same values), shared read-only arrays, memos and scratch.

Fields: b, k_pf, eta: 0-d, or (N,) in a batch of fleets; b_lanes: b of each propagation lane
(own, held samples, own transmissions), b_fixed of the fixed lanes (the last two); t_f_s: 0-d;
zeros: (E + N,); no: (N,) False; neg_*: −a, −b, −b_fixed; one: 0-d; h: the threshold if
constant, else None (h_0d: it 0-d); h_runs: in a batch, the distinct (c1, c2, c3) as floats
and each vehicle's index among them (the threshold is computed per distinct triple as
`agent.core.coordination.threshold` computes it, with math.exp: numpy's exp of an array differs
from libm's in the last bit on some machines (AVX-512), and a run of a batch must fly
bit for bit as alone), else None; decay: agent.core.fleetlanes' memo per τ of the own
lanes' (e^(−bτ), [τ, 1 − e^(−bτ)]); all_arrived: (N,) t_f, (N,) and (N, 3) zeros, the γ, γ̇
(u, γ̈) and (vel, acc) once all arrived; rates: γ̇_d 0-d per value (a schedule has a few, or
a ramp's many);
chain: scratch rows for γ̇, γ̇², γ̈ and the three as (3, N, 1) (BezierStack.all_chain);
dots: scratch (2, 2, N) for the dot products of [ṗ, e_PF] with themselves, its diagonal
(ṗ·ṗ, e_PF·e_PF: (2, N), a contiguous view) and ṗ·e_PF (N,): one einsum for the three;
own: scratch (2, N) [r0, c] of the own lanes' step, its rows, and (2, N) [r0·τ, c·(1 −
e^(−bτ))], its rows (agent.core.fleetlanes); ext: (E + N,) each edge's receiver, then each
vehicle (γ gathered to the held and own-transmission lanes).

Public API (pure): Consts, fleet_consts(params) -> Consts
"""

from __future__ import annotations

from collections import namedtuple
from typing import TYPE_CHECKING

import numpy as np
from numpy.lib.stride_tricks import as_strided

from agent.core.coordination import threshold

if TYPE_CHECKING:
    from agent.core.fleetcore import FleetParams

Consts = namedtuple("Consts", "b k_pf eta b_lanes t_f_s zeros no b_fixed neg_a neg_b neg_b_fixed "
                     "one h h_0d h_runs decay all_arrived rates chain dots own ext")  # fmt: skip


def fleet_consts(params: FleetParams) -> Consts:
    """`params`' constants (module docstring)."""
    per, n = params.per_vehicle, params.n
    g = params.gains
    a, b, k_pf, eta = (np.array(x) for x in (g.a, g.b, g.k_pf, g.eta)) if per is None \
        else per[:4]  # fmt: skip
    lanes = b if per is None else np.concatenate([b, b[params.recv], b])  # receiver's b
    fixed = b if per is None else lanes[n:]
    zeros, no = np.zeros(params.recv.size + n), np.zeros(n, bool)
    arrived = (np.full(n, float(params.t_f_s)), np.zeros(n), np.zeros((n, 3)))
    for c in (zeros, no, *arrived):
        c.flags.writeable = False  # shared by every tick
    trig = params.trigger  # h(t) = c1 + c2·e^(−c3·t) is c1 + c2 at every t if c2 or c3 is 0
    h = threshold(trig, 0.0) if per is None and 0.0 in (trig.c2, trig.c3) else None
    h_runs = None
    if per is not None:
        triples, which = np.unique(np.stack(per[4:7], axis=1), axis=0, return_inverse=True)
        h_runs = ([tuple(row) for row in triples.tolist()], which.ravel())
    grid = np.zeros((3, n))  # scratch: the chain rule's multipliers, (3, N, 1)
    # Scratch rows [ṗ·e_PF, ṗ·ṗ, e_PF·e_PF, e_PF·ṗ], written as the (2, 2, N) [[ṗ·ṗ, ṗ·e_PF],
    # [e_PF·ṗ, e_PF·e_PF]] (row 1 + 2k − j): the two norms² contiguous (numpy's sqrt of a
    # contiguous (2, N) costs less than of a strided one).
    rows = np.zeros((4, n))
    dots = as_strided(rows[1], (2, 2, n), (2 * rows.strides[0], -rows.strides[0], rows.strides[1]))
    own, prod = np.zeros((2, n)), np.zeros((2, n))  # scratch: [r0, c], [r0·τ, c·(1 − e^(−bτ))]
    return Consts(
        b=b, k_pf=k_pf, eta=eta, b_lanes=lanes, t_f_s=np.array(params.t_f_s), zeros=zeros,
        no=no, b_fixed=fixed, neg_a=-a, neg_b=-b, neg_b_fixed=-fixed, one=np.array(1.0),
        h=h, h_0d=None if h is None else np.array(h), h_runs=h_runs, decay={}, all_arrived=arrived,
        rates={}, chain=(*grid, grid[:, :, None]),
        dots=(dots, rows[1:3], rows[0]), own=(own, *own, prod, *prod),
        ext=np.concatenate([params.recv, np.arange(n)]),
    )
