"""Graph utilities of the communication digraph, in the paper's conventions.

An edge (i, j) means i receives from j (information flows j → i); A_ij = 1 for it;
L = Δ − A with Δ_ii = Σ_j A_ij (in-degree). Vehicle ids 1..n map to rows 0..n−1.
With a directed spanning tree, L has one zero eigenvalue and the rest in the open right half
plane; the smallest real part among those is the slowest disagreement rate of consensus.

Public API:
    adjacency(n, edges) -> (n, n) array,   laplacian(n, edges) -> (n, n) array
    q_matrix(n) -> (n−1, n) array with Q·1 = 0 and Q·Qᵀ = I (the paper's recursion)
    reduced_laplacian(L) -> Q L Qᵀ          (Lemma 1: spectrum of L without the 0)
    spectrum(L) -> eigenvalues sorted by real part, then imaginary part
    has_spanning_tree(n, edges) -> bool,   spanning_tree_roots(n, edges) -> list of ids
    strongly_connected(n, edges) -> bool
    disagreement_rate(n, edges) -> min Re λ over the nonzero eigenvalues (0 if no tree)
    remaining_has_spanning_tree(ids, edges, lost) -> bool   the digraph without `lost`
        (the fault policy's test at run time, `agent.runtime.policy`)
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from protocol.mission import reachable_from
from protocol.mission import spanning_tree_roots as _roots


def adjacency(n: int, edges: Iterable[tuple[int, int]]) -> np.ndarray:
    a = np.zeros((n, n))
    for i, j in edges:
        if i != j:
            a[i - 1, j - 1] = 1.0
    return a


def laplacian(n: int, edges: Iterable[tuple[int, int]]) -> np.ndarray:
    a = adjacency(n, edges)
    return np.diag(a.sum(axis=1)) - a


def q_matrix(n: int) -> np.ndarray:
    """Q_n of the paper's remark: Q_2 = [1/√2, −1/√2], Q_k = [[√((k−1)/k), −1ᵀ/√(k(k−1))],
    [0, Q_{k−1}]]."""
    if n < 2:
        return np.zeros((0, max(n, 0)))
    q = np.array([[1.0, -1.0]]) / np.sqrt(2.0)
    for k in range(3, n + 1):
        top = np.concatenate(([np.sqrt((k - 1) / k)], -np.ones(k - 1) / np.sqrt(k * (k - 1))))
        q = np.vstack([top, np.hstack([np.zeros((k - 2, 1)), q])])
    return q


def reduced_laplacian(lap: np.ndarray) -> np.ndarray:
    q = q_matrix(lap.shape[0])
    return q @ lap @ q.T


def spectrum(mat: np.ndarray) -> np.ndarray:
    ev = np.linalg.eigvals(mat) if mat.size else np.zeros(0, dtype=complex)
    ev = np.where(np.abs(ev) < 1e-12, 0.0, ev).astype(complex)
    order = np.lexsort((np.round(ev.imag, 9), np.round(ev.real, 9)))
    return ev[order]


def spanning_tree_roots(n: int, edges: Iterable[tuple[int, int]]) -> list[int]:
    return _roots(tuple(range(1, n + 1)), tuple(edges))


def has_spanning_tree(n: int, edges: Iterable[tuple[int, int]]) -> bool:
    return bool(spanning_tree_roots(n, edges))


def strongly_connected(n: int, edges: Iterable[tuple[int, int]]) -> bool:
    edges = tuple(edges)
    return all(reachable_from(r, edges) >= set(range(1, n + 1)) for r in range(1, n + 1))


def disagreement_rate(n: int, edges: Iterable[tuple[int, int]]) -> float:
    edges = tuple(edges)
    if n < 2 or not has_spanning_tree(n, edges):
        return 0.0
    return float(spectrum(reduced_laplacian(laplacian(n, edges))).real.min())


def remaining_has_spanning_tree(
    ids: Iterable[int], edges: Iterable[tuple[int, int]], lost: Iterable[int]
) -> bool:
    """Whether the digraph of the vehicles not in `lost` (and the edges between them) still
    has a directed spanning tree; True for one vehicle left, False for none."""
    gone = set(lost)
    rest = tuple(i for i in ids if i not in gone)
    kept = tuple((i, j) for i, j in edges if i not in gone and j not in gone)
    return bool(rest) and (len(rest) == 1 or bool(_roots(rest, kept)))
