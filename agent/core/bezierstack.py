"""N Bezier trajectories on one [0, t_f] evaluated at one time each, as arrays: the vectorised
fleet's p_d,i(γ_i), ṗ_d,i, p̈_d,i (`agent.core.fleetcore`), equal to `Bezier`'s per curve.

Public API:
    BezierStack(trajectories): .all(γ (N,)) -> (pos, vel, acc), .position, .velocity,
        .acceleration -> (N, 3), .all_chain(γ) -> (pos, vel, acc, [vel, acc, vel] | None)
"""

from __future__ import annotations

import numpy as np

from agent.core.bezier import Bezier, _binomials
from agent.core.npcalls import clip as _clip
from agent.core.npcalls import einsum


class BezierStack:
    """N Bezier curves on the same [0, t_f], evaluated at one time per curve: one batched
    Bernstein evaluation per degree present (the paper's missions have one)."""

    def __reduce__(self) -> tuple:
        """Copied or pickled as its curves: its scratch arrays are views of one another, which
        a copy would part."""
        return (type(self), (self.trajectories,))

    def __init__(self, trajectories: list[Bezier] | tuple[Bezier, ...]) -> None:
        self.t_f_s = float(trajectories[0].t_f_s)
        self.n = len(trajectories)
        self.trajectories = tuple(trajectories)
        degrees = sorted({b.degree for b in trajectories})
        self._groups = []
        for m in degrees:
            idx = np.array([k for k, b in enumerate(trajectories) if b.degree == m])
            sel = [trajectories[k] for k in idx]
            self._groups.append(
                (
                    idx,
                    np.stack([b.points for b in sel]),
                    np.stack([b._d1 for b in sel]),
                    np.stack([b._d2 for b in sel]),
                )
            )
        self._one = len(self._groups) == 1
        # The last call's γ bytes, its result and the chain rule's operand (`all_chain`).
        self._last: tuple = (b"", None, None)
        if self._one:  # `all`'s three bases side by side, the points in blocks of (N, K, 3, 3)
            qs = self._groups[0][1:]
            bases = [_binomials(q.shape[1] - 1) for q in qs]
            exp, rest, binom = (np.concatenate([c[w] for c in bases]) for w in (1, 2, 0))
            self._binom = np.broadcast_to(binom[:, None], (binom.size, self.n)).copy()  # (K, N)
            k = len(bases[0][0])  # the powers 0..d of τ and of 1 − τ
            self._sides = np.repeat([0, 1], k)  # rows of [τ, 1 − τ] that the powers take
            self._powers = np.tile(np.arange(k, dtype=float), (self.n, 2)).T.copy()  # (2K, N)
            self._pick = np.concatenate([exp, rest + k])  # rows of the powers
            self._consts = tuple(np.array(x) for x in (0.0, 1.0, self.t_f_s))  # fast 0-d
            # `all`'s scratch (never returned): [τ, 1 − τ] (2, N) written in place, its rows
            # taken K times each (2K, N; the powers' bases, of the exponents' shape: numpy's
            # broadcasting costs more than the take), their powers and the rows taken of them,
            # τ^k then (1 − τ)^(d − k), each with its views made once (a view costs a third of
            # an operation).
            sides = np.zeros((2, self.n))
            bases_2k, powers = np.zeros((2, 2 * k, self.n))
            taken = np.zeros((self._pick.size, self.n))
            m = len(self._binom)
            self._scratch = (sides[0], sides[1], sides, bases_2k, powers, taken, taken[:m],
                             taken[m:])  # fmt: skip
            # The blocks of p, ṗ, p̈ and ṗ again: the sums give [ṗ, p̈, ṗ] side by side, the
            # chain rule's operand (`all_chain`), the fourth the second's sums bit for bit.
            self._blocks = np.zeros((self.n, exp.size, 4, 3))
            at = 0
            for j, q in enumerate(qs):
                self._blocks[:, at : at + q.shape[1], j, :] = q
                at += q.shape[1]
            self._blocks[:, :, 3, :] = self._blocks[:, :, 1, :]

    def _eval(self, which: int, t_s: np.ndarray) -> np.ndarray:
        tau_all = np.minimum(np.maximum(np.asarray(t_s, float) / self.t_f_s, 0.0), 1.0)
        out: np.ndarray | None = None
        for group in self._groups:
            idx, pts = group[0], group[which]
            tau = (tau_all if self._one else tau_all[idx])[:, None]
            c, k, rest = _binomials(pts.shape[1] - 1)
            val = np.einsum("nk,nkd->nd", c * tau**k * (1.0 - tau) ** rest, pts)
            if self._one:
                return val
            if out is None:
                out = np.empty((self.n, pts.shape[2]))
            out[idx] = val
        assert out is not None, "a fleet has at least one vehicle, so one group"
        return out

    def all(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at once: the powers of τ and 1 − τ shared, the
        three sums in one (the other blocks' zeros add nothing); the position contiguous, ṗ and
        p̈ views of one sum laid out (N, 4, 3). Several degrees: the three evaluations. Either
        kept for the next call at the same γ (read-only: a caller may not edit it)."""
        t_s = np.asarray(t_s, float)
        key = t_s.tobytes()  # once every vehicle has arrived, each tick asks for γ = t_f again
        if key == self._last[0]:
            return self._last[1]
        if not self._one:
            got = (self.position(t_s), self.velocity(t_s), self.acceleration(t_s))
            for a in got:
                a.flags.writeable = False
            self._last = (key, got, None)
            return got
        zero, one, t_f = self._consts
        tau, rest, sides, bases_2k, powers, taken, lo, hi = self._scratch
        _clip(t_s / t_f, zero, one, tau)  # as Bezier's min(max(τ, 0.0), 1.0), also at −0.0
        np.subtract(one, tau, rest)
        # "clip": the default "raise" takes into a buffer first (no index is out of range)
        sides.take(self._sides, 0, bases_2k, "clip")  # (2K, N): τ K times, then 1 − τ
        np.power(bases_2k, self._powers, powers)  # τ^k, then (1 − τ)^k, k = 0..d
        powers.take(self._pick, 0, taken, "clip")  # τ^k, (1 − τ)^(d − k) of each term
        out = einsum("kn,nkqd->qnd", self._binom * lo * hi, self._blocks)
        out.setflags(False)  # returned again for the same γ: a caller may not edit it
        # (setflags positionally: a third of the cost of `flags.writeable = False`)
        # The sums are laid out as the blocks, (N, 4, 3): each (N, 3) is strided, and numpy
        # operates on a strided (N, 3) at over twice the cost. The position (the setpoint the
        # fleet adds to and subtracts from) copied contiguous; the derivatives go on as
        # they are (into einsum and the chain rule's product, which take them as fast).
        pos = out[0].copy()
        pos.setflags(False)
        self._last = (key, (pos, out[1], out[2]), out[1:])
        return self._last[1]

    def all_chain(self, t_s: np.ndarray) -> tuple:
        """`all` and the chain rule's operand [ṗ, p̈, ṗ] (3, N, 3) of the same γ (None with
        several degrees): a setpoint's ṗ·γ̇, p̈·γ̇² and ṗ·γ̈ as one product."""
        return *self.all(t_s), self._last[2]

    def position(self, t_s: np.ndarray) -> np.ndarray:
        return self._eval(1, t_s)

    def velocity(self, t_s: np.ndarray) -> np.ndarray:
        return self._eval(2, t_s)

    def acceleration(self, t_s: np.ndarray) -> np.ndarray:
        return self._eval(3, t_s)
