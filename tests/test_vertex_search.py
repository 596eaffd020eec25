"""Contrast mode above max_enumeration_dim: the coordinate vertex search against the
exhaustive 3^m enumeration on the same tree and states."""

import numpy as np

from lmtcfe_jax import SolverOptions, explain
from lmtcfe_jax.synthetic import fit_tree, make_function


def test_vertex_search_matches_exhaustive_enumeration():
    m, n = 7, 3
    tree = fit_tree(make_function(m, n, seed=4), m, 24, num_samples=6000, seed=4)
    states = np.random.default_rng(5).uniform(-1, 1, (96, m)).astype(np.float32)
    search = explain(tree, states, alpha=10.0, solver=SolverOptions(max_enumeration_dim=6))
    exhaustive = explain(tree, states, alpha=10.0, solver=SolverOptions(max_enumeration_dim=7))
    j_search, j_exact = np.asarray(search.objective[:, 0]), np.asarray(exhaustive.objective[:, 0])
    np.testing.assert_array_equal(np.isfinite(j_search), np.isfinite(j_exact))
    found = np.isfinite(j_exact)
    assert found.mean() > 0.3
    gap = (j_search[found] - j_exact[found]) / (1 + np.abs(j_exact[found]))
    assert np.all(gap >= -1e-6), "the search cannot beat exhaustive enumeration"
    assert np.mean(gap <= 1e-4) >= 0.99, f"search misses the optimum on {np.mean(gap > 1e-4):.1%} of states"
