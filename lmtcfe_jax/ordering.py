"""Leaf orderings: which leaves to search first for a state's counterfactual.

* ``tree``: the paper's tree distance, the number of branch nodes on the path from the
  state's leaf ``a`` to leaf ``l``, ``depth(a) + depth(l) - 2 depth(lca) - 1`` (0 for
  ``l = a``). Ties follow the paper's traversal order (Algorithm "Leaf node ordering"):
  leaves under a nearer ancestor first, then depth-first, left-first order.
* ``box``: the weighted L1 distance ``sum_j w_j dist(x_j, [lo_j, hi_j])`` from the state
  to each leaf's box (within the input bounds): the cheapest move into that leaf.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lmtcfe_jax.tree import FlatTree


def _lca_depth(tree: FlatTree, leaf: jax.Array) -> jax.Array:
    """Depth of the lowest common ancestor of each state's leaf and every leaf: (B, L)."""
    path_a = tree.leaf_path[leaf]                                   # (B, D+1)
    common = (path_a[:, None, :] == tree.leaf_path[None, :, :]) & (path_a[:, None, :] >= 0)
    return jnp.sum(common, axis=-1) - 1


def tree_distance(tree: FlatTree, leaf: jax.Array, lca_depth: jax.Array | None = None) -> jax.Array:
    """Branch nodes between each state's leaf and every leaf. leaf: (B,) -> (B, L) int32."""
    if lca_depth is None:
        lca_depth = _lca_depth(tree, leaf)
    depth_a = tree.leaf_depth[leaf][:, None]
    distance = depth_a + tree.leaf_depth[None, :] - 2 * lca_depth - 1
    return jnp.where(leaf[:, None] == jnp.arange(tree.num_leaves)[None, :], 0, distance)


def tree_order_key(tree: FlatTree, leaf: jax.Array) -> jax.Array:
    """Sort key (smaller first) of the paper's ordering: tree distance, then the level of
    the common ancestor, then depth-first leaf order. leaf: (B,) -> (B, L) int32."""
    L, levels = tree.num_leaves, tree.max_depth + 1
    lca_depth = _lca_depth(tree, leaf)
    distance = tree_distance(tree, leaf, lca_depth)
    climb = tree.leaf_depth[leaf][:, None] - lca_depth
    return (distance * levels + climb) * L + jnp.arange(L)[None, :]


def box_distance(x: jax.Array, lower: jax.Array, upper: jax.Array, weight: jax.Array) -> jax.Array:
    """Weighted L1 distance from states to boxes. x: (B, m); lower, upper: (B, L, m) or
    (L, m); weight: (m,) -> (B, L)."""
    gap = jnp.maximum(jnp.maximum(lower - x[:, None, :], x[:, None, :] - upper), 0.0)
    return jnp.sum(gap * weight, axis=-1)
