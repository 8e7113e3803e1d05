"""The planner's inequality constraints g(x) ≥ 0 stacked as one, for scipy's SLSQP.

SLSQP sees the rows of every block in the order they were added, exactly as it would see the
blocks given as separate constraints (it concatenates their values and Jacobians in order), so
the iterates are the same bit for bit. What changes is the Jacobian's cost: it lives in one
buffer laid out as SLSQP's own copy of it (column-major, so copying it there is one contiguous
pass), a constant block (a linear constraint) is written into it once, and at each call a
nonlinear block writes only its nonzeros, at index arrays computed once; every other entry
stays the +0.0 the per-block Jacobians had. `jac` returns that buffer each time (SLSQP copies
it at once); it is not the caller's to keep.

Public API:
    Stack(n_x): .dense(fun, jac_rows), .sparse(fun, fill, where), .rows, .constraint() -> dict
        fun(x) -> (rows,) values of a block; jac_rows (rows, n_x) its constant Jacobian;
        fill(x) -> tuple of arrays, the block's nonzero Jacobian entries, each array at the
        (row within the block, column) index arrays of `where` of the same position and shape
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
        self._sparse: list[tuple[Callable[[np.ndarray], tuple], list]] = []  # (fill, [(r, c)])

    def dense(self, fun: Fun, jac_rows: np.ndarray) -> None:
        """A block with a constant Jacobian (its rows, (rows, n_x))."""
        self._dense.append((self.rows, jac_rows))
        self._funs.append(fun)
        self.rows += jac_rows.shape[0]

    def sparse(
        self, fun: Fun, fill: Callable[[np.ndarray], tuple], rows: int,
        where: Sequence[tuple[np.ndarray, np.ndarray]],
    ) -> None:  # fmt: skip
        """A block of `rows` rows whose Jacobian is zero but at `where` (row within the block,
        column) index arrays, where `fill(x)` puts its arrays."""
        self._sparse.append((fill, [(self.rows + r, c) for r, c in where]))
        self._funs.append(fun)
        self.rows += rows

    def constraint(self) -> dict:
        """The stack as one SLSQP inequality constraint (type, fun, jac)."""
        m = self.rows
        flat = np.zeros(m * self.n_x)
        buf = flat.reshape(self.n_x, m).T  # (m, n_x), column-major like SLSQP's copy
        for r0, jac_rows in self._dense:
            buf[r0 : r0 + jac_rows.shape[0]] = jac_rows
        fills = [(fill, [np.asarray(c * m + r, dtype=np.intp) for r, c in where])
                 for fill, where in self._sparse]  # fmt: skip
        funs = self._funs

        def fun(x: np.ndarray) -> np.ndarray:
            return np.concatenate([f(x) for f in funs])

        def jac(x: np.ndarray) -> np.ndarray:
            for fill, index in fills:
                for at, values in zip(index, fill(x), strict=True):
                    flat[at] = values
            return buf

        return {"type": "ineq", "fun": fun, "jac": jac}
