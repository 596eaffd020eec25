"""A built-in smooth multi-output function and linear model trees fitted to it, for
demos, tests and benchmarks that need a realistic tree without an environment."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from sklearn.tree import DecisionTreeRegressor

from lmtcfe_jax.tree import FlatTree, leaf_support


def make_function(num_features: int, num_outputs: int, seed: int = 0):
    """A fixed random smooth function R^m -> R^n: sums of tanh ridges, jit-able.
    Returns f with f(x: (B, m)) -> (B, n)."""
    rng = np.random.default_rng(seed)
    directions = jnp.asarray(rng.normal(size=(num_outputs, 4, num_features)), jnp.float32)
    offsets = jnp.asarray(rng.uniform(-0.5, 0.5, size=(num_outputs, 4)), jnp.float32)
    gains = jnp.asarray(rng.uniform(0.5, 2.0, size=(num_outputs, 4)), jnp.float32)

    def f(x):
        z = jnp.einsum("okm,bm->bok", directions, jnp.asarray(x, jnp.float32)) + offsets
        return jnp.sum(gains * jnp.tanh(z), axis=-1)

    return f


def fit_tree(f, num_features: int, num_leaves: int, *, num_samples: int = 20000,
             seed: int = 0, min_samples_leaf: int = 20) -> FlatTree:
    """A linear model tree approximating f on [-1, 1]^m: the structure of a CART tree
    with ``num_leaves`` leaves, then a least-squares linear model in every leaf."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(num_samples, num_features)).astype(np.float32)
    Y = np.asarray(f(X), np.float64)
    cart = DecisionTreeRegressor(max_leaf_nodes=num_leaves, min_samples_leaf=min_samples_leaf,
                                 random_state=seed).fit(X, Y)
    t = cart.tree_
    node_of_sample = cart.apply(X)
    coef = np.zeros((t.node_count, Y.shape[1], num_features))
    intercept = np.zeros((t.node_count, Y.shape[1]))
    for node in np.flatnonzero(t.children_left == -1):
        rows = node_of_sample == node
        design = np.c_[X[rows], np.ones(rows.sum())]
        solution = np.linalg.lstsq(design, Y[rows], rcond=None)[0]  # (m + 1, n)
        coef[node], intercept[node] = solution[:-1].T, solution[-1]
    nodes = dict(children_left=t.children_left, children_right=t.children_right, feature=t.feature,
                 threshold=t.threshold)
    support = dict(zip(("support_lower", "support_upper", "support_count"), leaf_support(**nodes, X=X)))
    return FlatTree.from_arrays(**nodes, leaf_coef=coef, leaf_intercept=intercept,
                                data_lower=X.min(axis=0), data_upper=X.max(axis=0), **support)
