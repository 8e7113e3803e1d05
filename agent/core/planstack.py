"""The planner's inequality constraints g(x) ≥ 0 stacked as one, for scipy's SLSQP.

SLSQP sees the rows of every block in the order they were added, exactly as it would see the
blocks given as separate constraints (it concatenates their values and Jacobians in order), so
the iterates are the same bit for bit. What changes is the Jacobian's cost: it lives in one
buffer laid out as SLSQP's own copy of it (column-major, so copying it there is one contiguous
pass), a constant block (a linear constraint) is written into it once, and at each call a
nonlinear block writes only its nonzero rectangles (a vehicle's samples by that vehicle's
points), each one slice assignment; every other entry stays the +0.0 the per-block Jacobians
had. `jac` returns that buffer each time (SLSQP copies it at once): not the caller's to keep.

Public API:
    Stack(n_x): .dense(fun, jac_rows), .sparse(fun, fill, rows, where, shapes), .rows,
        .constraint() -> {"type": "ineq", "fun", "jac"}
        fun(x) -> (rows,) values of a block; jac_rows (rows, n_x) its constant Jacobian;
        fill(x) -> tuple of (B, h, w) arrays, shapes[k] = (h, w) of the k-th: B rectangles
        of the block's Jacobian, the b-th with its corner at where[k][b] = (row within the
        block, column)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

Fun = Callable[[np.ndarray], np.ndarray]


class Stack:
    def __init__(self, n_x: int) -> None:
        self.n_x = n_x
        self.rows = 0
        self._funs: list[Fun] = []
        self._dense: list[tuple[int, np.ndarray]] = []  # (first row, constant rows)
        self._sparse: list[tuple[Callable[[np.ndarray], tuple], list]] = []

    def dense(self, fun: Fun, jac_rows: np.ndarray) -> None:
        """A block with a constant Jacobian (its rows, (rows, n_x))."""
        self._dense.append((self.rows, jac_rows))
        self._funs.append(fun)
        self.rows += jac_rows.shape[0]

    def sparse(
        self, fun: Fun, fill: Callable[[np.ndarray], tuple], rows: int,
        where: Sequence[Sequence[tuple[int, int]]], shapes: Sequence[tuple[int, int]],
    ) -> None:  # fmt: skip
        """A block of `rows` rows whose Jacobian is zero but in the rectangles `fill(x)`
        gives: its k-th array's b-th (h, w) = shapes[k] rectangle at where[k][b]."""
        spots = [[(slice(self.rows + r, self.rows + r + h), slice(c, c + w)) for r, c in corners]
                 for corners, (h, w) in zip(where, shapes, strict=True)]  # fmt: skip
        self._sparse.append((fill, spots))
        self._funs.append(fun)
        self.rows += rows

    def constraint(self) -> dict:
        """The stack as one SLSQP inequality constraint (type, fun, jac)."""
        buf = np.zeros((self.n_x, self.rows)).T  # (rows, n_x), column-major like SLSQP's copy
        for r0, jac_rows in self._dense:
            buf[r0 : r0 + jac_rows.shape[0]] = jac_rows
        funs, sparse = self._funs, self._sparse

        def fun(x: np.ndarray) -> np.ndarray:
            return np.concatenate([f(x) for f in funs])

        def jac(x: np.ndarray) -> np.ndarray:
            for fill, spots in sparse:
                for rects, values in zip(spots, fill(x), strict=True):
                    for spot, value in zip(rects, values, strict=True):
                        buf[spot] = value
            return buf

        return {"type": "ineq", "fun": fun, "jac": jac}
