"""Graph utilities: the paper's Laplacian convention, Q, Lemma 1, spanning trees."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core import graph


def test_laplacian_follows_the_paper_convention():
    # Edge (2, 1): vehicle 2 receives from 1, so row 2 carries the coupling.
    lap = graph.laplacian(3, [(2, 1), (3, 2)])
    assert lap.tolist() == [[0, 0, 0], [-1, 1, 0], [0, -1, 1]]
    assert graph.spanning_tree_roots(3, [(2, 1), (3, 2)]) == [1]
    assert not graph.strongly_connected(3, [(2, 1), (3, 2)])
    assert graph.strongly_connected(3, [(2, 1), (3, 2), (1, 3)])


def test_two_sinks_have_no_spanning_tree():
    assert not graph.has_spanning_tree(3, [(2, 1), (2, 3)])
    assert graph.disagreement_rate(3, [(2, 1), (2, 3)]) == 0.0


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 12))
def test_q_matrix_is_orthonormal_and_annihilates_ones(n):
    q = graph.q_matrix(n)
    assert q.shape == (n - 1, n)
    assert np.allclose(q @ np.ones(n), 0.0, atol=1e-12)
    assert np.allclose(q @ q.T, np.eye(n - 1), atol=1e-12)
    assert np.allclose(q.T @ q, np.eye(n) - np.ones((n, n)) / n, atol=1e-12)


@st.composite
def digraphs_with_spanning_tree(draw):
    n = draw(st.integers(2, 8))
    order = draw(st.permutations(range(1, n + 1)))
    edges = {(order[k], order[draw(st.integers(0, k - 1))]) for k in range(1, n)}  # a tree
    pairs = [(i, j) for i in range(1, n + 1) for j in range(1, n + 1) if i != j]
    edges |= set(draw(st.lists(st.sampled_from(pairs), max_size=2 * n)))
    return n, sorted(edges), order[0]


@settings(max_examples=80, deadline=None)
@given(digraphs_with_spanning_tree())
def test_lemma_1_reduced_laplacian_has_the_spectrum_of_l_without_zero(g):
    n, edges, root = g
    lap = graph.laplacian(n, edges)
    reduced_lap = graph.reduced_laplacian(lap)
    # Repeated eigenvalues of a digraph Laplacian may be defective, so compare characteristic
    # polynomials (well conditioned) rather than eigenvalues: det(sI − L) = s·det(sI − L̄).
    assert np.allclose(np.poly(lap), np.polymul([1.0, 0.0], np.poly(reduced_lap)), atol=1e-6)
    reduced = np.linalg.eigvals(reduced_lap)
    # With a spanning tree the rest lies in the open right half plane.
    assert reduced.real.min() > 1e-9
    assert root in graph.spanning_tree_roots(n, edges)
    assert np.isclose(graph.disagreement_rate(n, edges), reduced.real.min())
