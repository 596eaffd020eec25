"""FlatTree: a linear model tree as padded, static-shaped arrays.

A node ``i`` sends ``x`` to ``left[i]`` when ``x[feature[i]] <= threshold[i]`` and to
``right[i]`` otherwise (scikit-learn's convention). Leaf ``l`` therefore holds the box
``leaf_lower[l] < x <= leaf_upper[l]`` (lower bound exclusive, upper inclusive) and
predicts ``coef[l] @ x + intercept[l]``. Leaves are numbered in depth-first, left-first
order, which is the order the paper's leaf ordering visits a subtree in.

Shapes: N nodes, L leaves, D = max_depth, m input features, n outputs.

Every tree made by the constructors (``from_arrays`` and those built on it) and every tree
read by ``load`` has passed one validation (:meth:`FlatTree.validate`): the node arrays form
a tree whose every array agrees with its splits, and anything else raises
:class:`FlatTreeFormatError` naming the array.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.compilation import ordered_sum
from lmtcfe_jax.files import atomic_open, read_arrays

FORMAT_VERSION = 2  # 2: per-leaf data support (support_lower, support_upper, support_count)
_READ_VERSIONS = (1, 2)
_FORMAT_NAME = "lmtcfe_jax.FlatTree"
_SUPPORT_FIELDS = ("support_lower", "support_upper", "support_count")
_ARRAY_FIELDS = (
    "feature", "threshold", "left", "right", "node_leaf", "leaf_node", "leaf_depth",
    "leaf_path", "leaf_lower", "leaf_upper", "coef", "intercept", "leaf_mask",
    "data_lower", "data_upper", "feature_scale", "output_scale", *_SUPPORT_FIELDS,
)
# dtype and shape of every array; shapes in the dimensions N, L, P = max_depth + 1, m, n.
_LAYOUT = {
    "feature": (np.int32, "N"), "threshold": (np.float32, "N"), "left": (np.int32, "N"),
    "right": (np.int32, "N"), "node_leaf": (np.int32, "N"), "leaf_node": (np.int32, "L"),
    "leaf_depth": (np.int32, "L"), "leaf_path": (np.int32, "LP"),
    "leaf_lower": (np.float32, "Lm"), "leaf_upper": (np.float32, "Lm"),
    "coef": (np.float32, "Lnm"), "intercept": (np.float32, "Ln"), "leaf_mask": (np.bool_, "L"),
    "data_lower": (np.float32, "m"), "data_upper": (np.float32, "m"),
    "feature_scale": (np.float32, "m"), "output_scale": (np.float32, "n"),
    "support_lower": (np.float32, "Lm"), "support_upper": (np.float32, "Lm"),
    "support_count": (np.int32, "L"),
}


class FlatTreeFormatError(ValueError):
    """A FlatTree's arrays are not a valid tree, or a saved FlatTree file is corrupt,
    truncated, of another format or version. The message names the file (when read from
    one) and the array, and says what was expected."""


class FlatTreeFormatWarning(UserWarning):
    """A FlatTree file of an older format was read: what it lacks was filled in (see the
    message)."""


@flax.struct.dataclass
class FlatTree:
    """A (multi-output) linear model tree flattened into padded arrays.

    Attributes:
      feature: (N,) int32 split feature of each branch node (0 at leaves and padding nodes).
      threshold: (N,) float32; go left iff ``x[feature] <= threshold`` (0 at leaves).
      left, right: (N,) int32 children; a leaf (and a padding node) points to itself.
      node_leaf: (N,) int32 leaf index of a leaf node, -1 for a branch or padding node.
      leaf_node: (L,) int32 node index of each leaf (0 for padding leaves).
      leaf_depth: (L,) int32 depth of each leaf (root has depth 0).
      leaf_path: (L, D + 1) int32 node indices from the root to the leaf, -1 past it.
      leaf_lower, leaf_upper: (L, m) float32 box ``lower < x <= upper`` (+-inf where open;
        +inf, -inf for padding leaves: empty).
      coef: (L, n, m) float32 leaf linear models; intercept: (L, n) float32.
      leaf_mask: (L,) bool, False for padding leaves (which come after the real ones).
      data_lower, data_upper: (m,) float32 per-feature min and max of the fitting data.
      feature_scale: (m,) float32; output_scale: (n,) float32, the units in which
        distances are measured (weights ``1/feature_scale`` and ``1/output_scale**2``).
      support_lower, support_upper: (L, m) float32, the leaf's data support: the per-feature
        min and max of the fitting samples that the tree sends to the leaf (as ``apply``
        routes them, in float32), a closed box inside the leaf box and the data bounds.
        A leaf without samples (and every padding leaf) has the empty support +inf, -inf.
        Where the samples are unknown (``support_count`` -1) it is the leaf box clipped to
        the data bounds.
      support_count: (L,) int32 number of fitting samples in the leaf; -1 where unknown
        (trees read from format-1 files, or built by ``from_arrays`` without a support);
        0 for padding leaves.
      max_depth: static depth bound; ``apply`` takes this many steps.
    """

    feature: jax.Array
    threshold: jax.Array
    left: jax.Array
    right: jax.Array
    node_leaf: jax.Array
    leaf_node: jax.Array
    leaf_depth: jax.Array
    leaf_path: jax.Array
    leaf_lower: jax.Array
    leaf_upper: jax.Array
    coef: jax.Array
    intercept: jax.Array
    leaf_mask: jax.Array
    data_lower: jax.Array
    data_upper: jax.Array
    feature_scale: jax.Array
    output_scale: jax.Array
    support_lower: jax.Array
    support_upper: jax.Array
    support_count: jax.Array
    max_depth: int = flax.struct.field(pytree_node=False)

    # ----------------------------------------------------------------- shapes
    @property
    def num_nodes(self) -> int:
        return self.feature.shape[0]

    @property
    def num_leaves(self) -> int:
        """L, padding leaves included."""
        return self.leaf_mask.shape[0]

    @property
    def num_features(self) -> int:
        return self.data_lower.shape[0]

    @property
    def num_outputs(self) -> int:
        return self.output_scale.shape[0]

    # -------------------------------------------------------------- inference
    def apply(self, x: jax.Array) -> jax.Array:
        """Leaf index of each state. x: (B, m) -> (B,) int32."""
        x = jnp.asarray(x, jnp.float32)

        def step(_, node):
            value = jnp.take_along_axis(x, self.feature[node][:, None], axis=1)[:, 0]
            return jnp.where(value <= self.threshold[node], self.left[node], self.right[node])

        node = jax.lax.fori_loop(0, self.max_depth, step, jnp.zeros(x.shape[0], jnp.int32))
        return self.node_leaf[node]

    def predict_leaf(self, x: jax.Array, leaf: jax.Array) -> jax.Array:
        """Output of the given leaves' linear models. x: (..., m), leaf: (...) -> (..., n)."""
        x = jnp.asarray(x, jnp.float32)
        # The products apart (a barrier): fused into the sum, XLA contracts them into
        # multiply-adds as each program's fusions fall, and the same x and leaf would give
        # other last bits in another batch.
        terms = jax.lax.optimization_barrier(self.coef[leaf] * x[..., None, :])
        return ordered_sum(terms) + self.intercept[leaf]

    def predict(self, x: jax.Array) -> jax.Array:
        """Tree output. x: (B, m) -> (B, n)."""
        return self.predict_leaf(x, self.apply(x))

    # ---------------------------------------------------------------- padding
    def pad(self, num_nodes: int, num_leaves: int, max_depth: int | None = None) -> "FlatTree":
        """The same tree padded to at least ``num_nodes`` nodes, ``num_leaves`` leaves and
        ``max_depth``, so that trees of different sizes share one compiled program.
        Padding leaves have an empty box, an empty support with count 0 and ``leaf_mask``
        False: no state reaches them and the solver never proposes them. Padding nodes point
        to themselves and no node points to them."""
        max_depth = self.max_depth if max_depth is None else max_depth
        if num_nodes < self.num_nodes or num_leaves < self.num_leaves or max_depth < self.max_depth:
            raise ValueError(
                f"cannot pad a tree with {self.num_nodes} nodes, {self.num_leaves} leaves and "
                f"depth {self.max_depth} down to {num_nodes} nodes, {num_leaves} leaves, "
                f"depth {max_depth}")
        extra_nodes = num_nodes - self.num_nodes
        extra_leaves = num_leaves - self.num_leaves
        m, n = self.num_features, self.num_outputs
        pad_ids = jnp.arange(self.num_nodes, num_nodes, dtype=jnp.int32)

        def cat(a, b):
            return jnp.concatenate([a, b.astype(a.dtype)], axis=0)

        path = jnp.pad(self.leaf_path, ((0, 0), (0, max_depth - self.max_depth)), constant_values=-1)
        return self.replace(
            feature=cat(self.feature, jnp.zeros(extra_nodes)),
            threshold=cat(self.threshold, jnp.zeros(extra_nodes)),
            left=cat(self.left, pad_ids),
            right=cat(self.right, pad_ids),
            node_leaf=cat(self.node_leaf, -jnp.ones(extra_nodes)),
            leaf_node=cat(self.leaf_node, jnp.zeros(extra_leaves)),
            leaf_depth=cat(self.leaf_depth, jnp.zeros(extra_leaves)),
            leaf_path=cat(path, -jnp.ones((extra_leaves, max_depth + 1))),
            leaf_lower=cat(self.leaf_lower, jnp.full((extra_leaves, m), jnp.inf)),
            leaf_upper=cat(self.leaf_upper, jnp.full((extra_leaves, m), -jnp.inf)),
            coef=cat(self.coef, jnp.zeros((extra_leaves, n, m))),
            intercept=cat(self.intercept, jnp.zeros((extra_leaves, n))),
            leaf_mask=cat(self.leaf_mask, jnp.zeros(extra_leaves, bool)),
            support_lower=cat(self.support_lower, jnp.full((extra_leaves, m), jnp.inf)),
            support_upper=cat(self.support_upper, jnp.full((extra_leaves, m), -jnp.inf)),
            support_count=cat(self.support_count, jnp.zeros(extra_leaves)),
            max_depth=max_depth,
        )

    # ------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, *, children_left, children_right, feature, threshold, leaf_coef,
                    leaf_intercept, data_lower, data_upper, feature_scale=None,
                    output_scale=None, support_lower=None, support_upper=None,
                    support_count=None) -> "FlatTree":
        """Build a FlatTree from scikit-learn style node arrays.

        Args:
          children_left, children_right: (N,) child node indices, -1 at leaves; node 0 is
            the root, and every node must be reached from it.
          feature, threshold: (N,) split of each branch node (go left iff x <= threshold).
            Thresholds are rounded down to float32, which keeps the split exact for float32
            inputs.
          leaf_coef: (N, n, m) linear coefficients at leaf nodes (rows of branch nodes are
            ignored); leaf_intercept: (N, n).
          data_lower, data_upper: (m,) per-feature min and max of the fitting data.
          feature_scale: (m,) default ``data_upper - data_lower``; output_scale: (n,)
            default the spread of the leaf models' outputs over the data box corners.
          support_lower, support_upper: (N, m) and support_count: (N,), the data support of
            each leaf node (rows of branch nodes are ignored), as :func:`leaf_support` gives
            it for the fitting data; all three or none. None: each leaf's box clipped to the
            data bounds, count -1 (unknown).

        Raises ValueError naming the argument where the inputs have the wrong shapes or do
        not form a tree, and FlatTreeFormatError (a ValueError) naming the array where the
        built tree fails :meth:`validate` (a NaN threshold, a support outside its leaf...).
        """
        children_left = np.asarray(children_left, np.int64)
        children_right = np.asarray(children_right, np.int64)
        feature = np.asarray(feature, np.int64)
        threshold = _round_down_to_float32(np.asarray(threshold, np.float64))
        leaf_coef = np.asarray(leaf_coef, np.float64)
        leaf_intercept = np.asarray(leaf_intercept, np.float64)
        data_lower = np.asarray(data_lower, np.float32)
        data_upper = np.asarray(data_upper, np.float32)
        if children_left.ndim != 1 or children_left.shape[0] == 0:
            raise ValueError(f"expected children_left of shape (N,) with N >= 1 nodes, got {children_left.shape}")
        num_nodes = children_left.shape[0]
        if leaf_coef.ndim != 3 or leaf_coef.shape[0] != num_nodes:
            raise ValueError(f"expected leaf_coef of shape ({num_nodes}, n, m), got {leaf_coef.shape}")
        n, m = leaf_coef.shape[1:]
        for name, arr in (("children_right", children_right), ("feature", feature),
                          ("threshold", threshold)):
            if arr.shape != (num_nodes,):
                raise ValueError(f"expected {name} of shape ({num_nodes},), got {arr.shape}")
        if leaf_intercept.shape != (num_nodes, n):
            raise ValueError(f"expected leaf_intercept of shape ({num_nodes}, {n}), got {leaf_intercept.shape}")
        for name, arr in (("data_lower", data_lower), ("data_upper", data_upper)):
            if arr.shape != (m,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"expected finite {name} of shape ({m},), got {arr}")
        if np.any(data_lower > data_upper):
            raise ValueError(f"data_lower exceeds data_upper at features {np.flatnonzero(data_lower > data_upper).tolist()}")

        # scikit-learn children (-1 at both sides of a leaf) -> FlatTree's (a leaf points to
        # itself), then one walk from the root: leaf numbering, boxes and root paths.
        ids = np.arange(num_nodes)
        is_leaf = children_left == -1
        for name, child in (("children_left", children_left), ("children_right", children_right)):
            bad = np.flatnonzero(np.where(is_leaf, child != -1,
                                          (child < 1) | (child >= num_nodes) | (child == ids)))
            if bad.size:
                i = bad[0]
                raise ValueError(f"{name}[{i}] = {child[i]}: expected -1 where children_left is -1 "
                                 f"(a leaf), else another node in 1..{num_nodes - 1}")
        bad = np.flatnonzero(~is_leaf & ((feature < 0) | (feature >= m)))
        if bad.size:
            raise ValueError(f"node {bad[0]} splits on feature {feature[bad[0]]}, expected one of 0..{m - 1}")
        nodes = {
            "left": np.where(is_leaf, ids, children_left).astype(np.int32),
            "right": np.where(is_leaf, ids, children_right).astype(np.int32),
            "feature": np.where(is_leaf, 0, feature).astype(np.int32),
            "threshold": np.where(is_leaf, 0.0, threshold).astype(np.float32),
        }
        try:
            walk = _walk(nodes["left"], nodes["right"], nodes["feature"], nodes["threshold"], m)
        except FlatTreeFormatError as err:
            raise ValueError(f"children_left and children_right do not form a tree: {err}") from err
        if not walk.reached.all():
            raise ValueError(f"nodes {np.flatnonzero(~walk.reached)[:10].tolist()} are not reached "
                             f"from the root through children_left and children_right")

        leaf_nodes = walk.leaves
        num_leaves, max_depth = len(leaf_nodes), walk.path.shape[1] - 1
        node_leaf = np.full(num_nodes, -1, np.int32)
        node_leaf[leaf_nodes] = np.arange(num_leaves)
        coef = leaf_coef[leaf_nodes].astype(np.float32)
        intercept = leaf_intercept[leaf_nodes].astype(np.float32)
        if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(intercept))):
            raise ValueError("leaf coefficients and intercepts must be finite")
        support = (support_lower, support_upper, support_count)
        if all(a is None for a in support):
            support = _default_support(walk.lower, walk.upper, data_lower, data_upper,
                                       np.ones(num_leaves, bool))
        elif any(a is None for a in support):
            raise ValueError("give support_lower, support_upper and support_count together, or none of them")
        else:
            support = _leaf_rows_of_support(support, leaf_nodes, num_nodes, m)
        if feature_scale is None:
            feature_scale = _default_scale(data_upper - data_lower)
        if output_scale is None:
            box_lower = np.clip(walk.lower.astype(np.float64), data_lower, data_upper)
            box_upper = np.clip(walk.upper.astype(np.float64), data_lower, data_upper)
            output_scale = _default_output_scale(coef, intercept, box_lower, box_upper)
        feature_scale = _check_scale("feature_scale", feature_scale, m)
        output_scale = _check_scale("output_scale", output_scale, n)
        arrays = {
            **nodes, "node_leaf": node_leaf, "leaf_node": leaf_nodes.astype(np.int32),
            "leaf_depth": walk.depth, "leaf_path": walk.path, "leaf_lower": walk.lower,
            "leaf_upper": walk.upper, "coef": coef, "intercept": intercept,
            "leaf_mask": np.ones(num_leaves, bool), "data_lower": data_lower,
            "data_upper": data_upper, "feature_scale": feature_scale, "output_scale": output_scale,
            **dict(zip(_SUPPORT_FIELDS, support)),
        }
        return cls._from_valid(arrays, int(max_depth))

    @classmethod
    def from_sklearn(cls, model, X, *, feature_scale=None, output_scale=None) -> "FlatTree":
        """From a fitted ``sklearn.tree.DecisionTreeRegressor`` (constant leaves, any
        number of outputs). ``X`` is the data it was fitted on (or any array spanning the
        same region), from which the data bounds and each leaf's data support are taken;
        scikit-learn does not keep them."""
        tree = getattr(model, "tree_", None)
        if tree is None or not hasattr(tree, "children_left"):
            raise TypeError(f"expected a fitted sklearn DecisionTreeRegressor, got {type(model).__name__}")
        X = _check_data(X, model.n_features_in_)
        value = tree.value[:, :, 0]  # (N, n)
        n = value.shape[1]
        nodes = dict(children_left=tree.children_left, children_right=tree.children_right,
                     feature=tree.feature, threshold=tree.threshold)
        return cls.from_arrays(
            **nodes, leaf_coef=np.zeros((tree.node_count, n, X.shape[1])), leaf_intercept=value,
            data_lower=X.min(axis=0), data_upper=X.max(axis=0),
            feature_scale=feature_scale, output_scale=output_scale,
            **dict(zip(_SUPPORT_FIELDS, leaf_support(**nodes, X=X))))

    @classmethod
    def from_linear_tree(cls, model, X, *, feature_scale=None, output_scale=None) -> "FlatTree":
        """From a fitted ``lineartree.LinearTreeRegressor`` (linear leaves, any number of
        outputs, any linear base estimator with ``coef_`` and ``intercept_``). ``X`` is the
        data it was fitted on, for the data bounds and each leaf's data support."""
        if not (hasattr(model, "_nodes") and hasattr(model, "_leaves")):
            raise TypeError(f"expected a fitted lineartree.LinearTreeRegressor, got {type(model).__name__}")
        X = _check_data(X, model.n_features_in_)
        m = X.shape[1]
        linear_features = np.asarray(model._linear_features)
        nodes = {**model._nodes, **model._leaves}
        keys = sorted(nodes, key=lambda k: (len(k), k))
        index = {k: i for i, k in enumerate(keys)}
        num_nodes = len(keys)
        n = int(getattr(model, "n_targets_", 1))
        children_left = -np.ones(num_nodes, np.int64)
        children_right = -np.ones(num_nodes, np.int64)
        feature = np.zeros(num_nodes, np.int64)
        threshold = np.zeros(num_nodes)
        coef = np.zeros((num_nodes, n, m))
        intercept = np.zeros((num_nodes, n))
        for key in keys:
            i = index[key]
            if key in model._leaves:
                estimator = nodes[key].model
                coef[i][:, linear_features] = np.asarray(estimator.coef_, np.float64).reshape(n, -1)
                intercept[i] = np.asarray(estimator.intercept_, np.float64).reshape(n)
            else:
                col, _, split = nodes[key + "L"].threshold[-1]
                children_left[i], children_right[i] = index[key + "L"], index[key + "R"]
                feature[i], threshold[i] = col, split
        structure = dict(children_left=children_left, children_right=children_right,
                         feature=feature, threshold=threshold)
        return cls.from_arrays(
            **structure, leaf_coef=coef, leaf_intercept=intercept,
            data_lower=X.min(axis=0), data_upper=X.max(axis=0),
            feature_scale=feature_scale, output_scale=output_scale,
            **dict(zip(_SUPPORT_FIELDS, leaf_support(**structure, X=X))))

    # ------------------------------------------------------------- validation
    @classmethod
    def _from_valid(cls, arrays: dict[str, np.ndarray], max_depth: int, source: str = "") -> "FlatTree":
        """The tree of NumPy ``arrays`` (every field) after :func:`_check_arrays`."""
        _check_arrays(arrays, max_depth, source)
        return cls(**{k: jnp.asarray(arrays[k]) for k in _ARRAY_FIELDS}, max_depth=int(max_depth))

    def validate(self) -> "FlatTree":
        """Check that the arrays are a valid tree; return the tree itself.

        Valid: every array has its dtype and shape (see the class docstring); feature
        indices, children, ``node_leaf`` and ``leaf_node`` in range and consistent; the
        nodes a tree reached from the root within ``max_depth`` steps (no cycle, no shared
        child, every leaf reached; unreached nodes are padding nodes pointing to
        themselves); leaves numbered depth-first, left-first, the real ones before the
        padding; ``leaf_path``, ``leaf_depth``, ``leaf_lower`` and ``leaf_upper`` exactly
        what the splits imply; finite thresholds, coefficients, intercepts and data bounds,
        ``data_lower <= data_upper``; positive finite scales; each support empty or a box
        inside its leaf's box and the data bounds, with a count >= -1 that agrees with it.
        Raises FlatTreeFormatError naming the first array that is not, and what was
        expected. Needs concrete arrays (not inside ``jit``)."""
        arrays = {name: np.asarray(getattr(self, name)) for name in _ARRAY_FIELDS}
        _check_arrays(arrays, self.max_depth)
        return self

    # ------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, *, metadata: dict[str, Any] | None = None) -> None:
        """Write the tree to one ``.npz`` file (plain arrays, no pickle; the name is used as
        given, no suffix is added), with a format version and optional JSON-serialisable
        ``metadata`` dict (names, fidelity report).

        The write is atomic: a temporary file in the same folder is renamed onto ``path``
        once complete, so a failure (a full disk, an exception) leaves a previous file at
        ``path`` as it was. Raises FlatTreeFormatError for a tree that fails
        :meth:`validate`, TypeError for metadata that is not a dict or not serialisable."""
        if metadata is None:
            metadata = {}
        if not isinstance(metadata, dict):
            raise TypeError(f"metadata must be a dict (a JSON object), got {type(metadata).__name__}")
        arrays = {name: np.asarray(getattr(self, name)) for name in _ARRAY_FIELDS}
        _check_arrays(arrays, self.max_depth)
        arrays["format_name"] = np.array(_FORMAT_NAME)
        arrays["format_version"] = np.array(FORMAT_VERSION, np.int64)
        arrays["max_depth"] = np.array(self.max_depth, np.int64)
        arrays["metadata_json"] = np.array(json.dumps(metadata))
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FlatTree":
        """Read a tree written by :meth:`save` and validate it (see :meth:`validate`).
        Never executes code from the file.

        Files of format 1 (no data support) load with their support set to the leaf boxes
        clipped to the data bounds and count -1, and a :class:`FlatTreeFormatWarning`.
        A missing or unopenable file raises the OSError of opening it; anything else that
        is wrong with the file raises FlatTreeFormatError naming the file and the array."""
        arrays, max_depth, _ = _read(path, tree=True)
        return cls(**{k: jnp.asarray(arrays[k]) for k in _ARRAY_FIELDS}, max_depth=max_depth)

    @staticmethod
    def load_metadata(path: str | os.PathLike) -> dict[str, Any]:
        """The metadata dict saved with the tree (the file's format is checked, its arrays
        are not)."""
        return _read(path, tree=False)[2]


def leaf_support(children_left, children_right, feature, threshold, X) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the samples ``X`` lie in the leaves of a scikit-learn style tree, routed as the
    FlatTree built from the same arrays routes them: X cast to float32, thresholds rounded
    down to float32, a sample goes left iff ``x[feature] <= threshold``.

    Args: children_left, children_right: (N,) child indices, -1 at leaves; feature,
    threshold: (N,) splits (ignored at leaves); X: (B, m) samples.

    Returns (lower, upper, count): (N, m) float32 per-node min and max of the samples that
    end in each leaf, (N,) int32 their number. Rows of branch nodes and of leaves that no
    sample reaches are empty: +inf, -inf and 0. The form ``from_arrays`` takes."""
    left = np.asarray(children_left, np.int64)
    right = np.asarray(children_right, np.int64)
    feature = np.asarray(feature, np.int64)
    threshold = _round_down_to_float32(np.asarray(threshold, np.float64))
    X = np.asarray(X, np.float32)
    num_nodes, m = left.shape[0], X.shape[1]
    node = np.zeros(X.shape[0], np.int64)
    rows = np.arange(X.shape[0])
    for _ in range(num_nodes):
        rows = rows[left[node[rows]] != -1]
        if rows.size == 0:
            break
        at = node[rows]
        go_left = X[rows, feature[at]] <= threshold[at]
        node[rows] = np.where(go_left, left[at], right[at])
    else:
        raise ValueError("children_left and children_right hold a cycle: samples never reach a leaf")
    lower = np.full((num_nodes, m), np.inf, np.float32)
    upper = np.full((num_nodes, m), -np.inf, np.float32)
    count = np.bincount(node, minlength=num_nodes).astype(np.int32)
    if X.shape[0]:
        order = np.argsort(node, kind="stable")
        sorted_node, sorted_X = node[order], X[order]
        starts = np.flatnonzero(np.r_[True, sorted_node[1:] != sorted_node[:-1]])
        lower[sorted_node[starts]] = np.minimum.reduceat(sorted_X, starts, axis=0)
        upper[sorted_node[starts]] = np.maximum.reduceat(sorted_X, starts, axis=0)
    return lower, upper, count


class _Walk(NamedTuple):
    leaves: np.ndarray  # (R,) leaf node indices in depth-first, left-first order
    depth: np.ndarray  # (R,) int32
    path: np.ndarray  # (R, D + 1) int32, -1 past the leaf; D the deepest leaf's depth
    lower: np.ndarray  # (R, m) float32 leaf boxes
    upper: np.ndarray
    reached: np.ndarray  # (N,) bool


def _walk(left, right, feature, threshold, m, max_depth=None, source="") -> _Walk:
    """The tree that FlatTree-style node arrays (a leaf points to itself) hold, read level
    by level from the root: its leaves, their depths, root paths and boxes, and the nodes
    reached. ``left``, ``right`` and ``feature`` must be in range. Raises
    FlatTreeFormatError where a node has one child pointing to itself and one not, where a
    node is reached twice (a cycle or a shared child), or where a branch node lies at
    depth ``max_depth`` (None: no bound)."""
    num_nodes = left.shape[0]
    ids = np.arange(num_nodes)
    self_left, self_right = left == ids, right == ids
    mixed = np.flatnonzero(self_left != self_right)
    if mixed.size:
        i = mixed[0]
        raise FlatTreeFormatError(
            f"{source}array {'right' if self_left[i] else 'left'}: node {i} has left = {left[i]}, "
            f"right = {right[i]}; expected both {i} (a leaf or padding node) or neither (a branch)")
    reached = np.zeros(num_nodes, bool)
    frontier = np.zeros(1, np.int64)
    lower = np.full((1, m), -np.inf, np.float32)
    upper = np.full((1, m), np.inf, np.float32)
    path = np.zeros((1, 0), np.int32)
    turns = np.zeros((1, 0), np.int8)  # 0 left, 1 right: sorts leaves depth-first, left-first
    found = []
    depth = 0
    while True:
        path = np.concatenate([path, frontier[:, None].astype(np.int32)], axis=1)
        again = frontier[reached[frontier]]
        if again.size == 0 and np.unique(frontier).size < frontier.size:
            ordered = np.sort(frontier)
            again = ordered[np.flatnonzero(np.diff(ordered) == 0)]
        if again.size:
            raise FlatTreeFormatError(
                f"{source}array left: node {again[0]} is reached twice from the root (left and "
                f"right hold a cycle or a shared child); expected a tree")
        reached[frontier] = True
        leaf = self_left[frontier]
        found.append((frontier[leaf], depth, path[leaf], lower[leaf], upper[leaf], turns[leaf]))
        branch = ~leaf
        if not branch.any():
            break
        if max_depth is not None and depth >= max_depth:
            raise FlatTreeFormatError(
                f"{source}array max_depth: {max_depth} is too small: node "
                f"{frontier[branch][0]} at depth {depth} is a branch node; expected leaves "
                f"at depth <= max_depth")
        nodes, lo, up = frontier[branch], lower[branch], upper[branch]
        f, t, k = feature[nodes], threshold[nodes], np.arange(nodes.size)
        up_left, lo_right = up.copy(), lo.copy()
        up_left[k, f] = np.minimum(up[k, f], t)
        lo_right[k, f] = np.maximum(lo[k, f], t)
        frontier = np.concatenate([left[nodes], right[nodes]]).astype(np.int64)
        lower, upper = np.concatenate([lo, lo_right]), np.concatenate([up_left, up])
        path = np.concatenate([path[branch], path[branch]])
        tu = turns[branch]
        turns = np.concatenate([np.c_[tu, np.zeros(nodes.size, np.int8)],
                                np.c_[tu, np.ones(nodes.size, np.int8)]])
        depth += 1

    def stack(i, fill, width, dtype):
        return np.concatenate([np.pad(part[i], ((0, 0), (0, width - part[i].shape[1])),
                                      constant_values=fill) for part in found]).astype(dtype)

    leaves = np.concatenate([part[0] for part in found])
    depths = np.concatenate([np.full(part[0].size, part[1], np.int32) for part in found])
    paths = stack(2, -1, depth + 1, np.int32)
    turns = stack(5, 0, depth, np.int8)
    order = np.lexsort(turns.T[::-1]) if depth else np.arange(leaves.size)
    return _Walk(leaves[order], depths[order], paths[order],
                 np.concatenate([p[3] for p in found])[order],
                 np.concatenate([p[4] for p in found])[order], reached)


_AXES = {"N": "nodes", "L": "leaves", "P": "max_depth + 1", "m": "features", "n": "outputs"}


def _check_arrays(a: dict[str, np.ndarray], max_depth, source: str = "", *,
                  support: bool = True) -> None:
    """The validation of :meth:`FlatTree.validate` on NumPy arrays ``a`` (every field; the
    support fields only where ``support``). ``source`` prefixes the messages (a path)."""

    def fail(name, what):
        raise FlatTreeFormatError(f"{source}array {name}: {what}")

    layout = {k: v for k, v in _LAYOUT.items() if support or k not in _SUPPORT_FIELDS}
    for name, (dtype, _) in layout.items():
        if a[name].dtype != dtype:
            fail(name, f"dtype {a[name].dtype}, expected {np.dtype(dtype)}")
    if isinstance(max_depth, bool) or not isinstance(max_depth, (int, np.integer)) or max_depth < 0:
        fail("max_depth", f"{max_depth!r}, expected an integer >= 0")
    dims = {"P": int(max_depth) + 1}
    for key, name in (("N", "feature"), ("L", "leaf_mask"), ("m", "data_lower"), ("n", "output_scale")):
        if a[name].ndim != 1 or a[name].shape[0] == 0:
            fail(name, f"shape {a[name].shape}, expected ({_AXES[key]},) with at least one")
        dims[key] = a[name].shape[0]
    for name, (_, axes) in layout.items():
        expected = tuple(dims[k] for k in axes)
        if a[name].shape != expected:
            fail(name, f"shape {a[name].shape}, expected {expected} "
                       f"({', '.join(_AXES[k] for k in axes)})")
    N, L, P, m = dims["N"], dims["L"], dims["P"], dims["m"]

    # Values that need no structure.
    for name in ("threshold", "coef", "intercept", "data_lower", "data_upper"):
        bad = np.argwhere(~np.isfinite(a[name]))
        if bad.size:
            fail(name, f"{len(bad)} NaN or infinite value(s), the first at {tuple(bad[0].tolist())}; "
                       f"expected finite values")
    for name in ("feature_scale", "output_scale"):
        if not np.all(np.isfinite(a[name]) & (a[name] > 0)):
            fail(name, f"{a[name].tolist()}, expected positive finite values")
    bad = np.flatnonzero(a["data_lower"] > a["data_upper"])
    if bad.size:
        fail("data_lower", f"exceeds data_upper at features {bad.tolist()}; expected "
                           f"data_lower <= data_upper")
    for name in ("leaf_lower", "leaf_upper") + (("support_lower", "support_upper") if support else ()):
        if np.isnan(a[name]).any():
            fail(name, "NaN values; expected numbers or +-inf")
    for name, size in (("feature", m), ("left", N), ("right", N)):
        bad = np.flatnonzero((a[name] < 0) | (a[name] >= size))
        if bad.size:
            fail(name, f"{name}[{bad[0]}] = {a[name][bad[0]]}, expected 0..{size - 1}")

    # The tree the node arrays hold, and every leaf array it implies.
    left, ids = a["left"], np.arange(N)
    walk = _walk(left, a["right"], a["feature"], a["threshold"], m, int(max_depth), source)
    R = walk.leaves.size
    if R > L:
        fail("leaf_mask", f"{L} leaves, but the nodes hold {R} leaves reached from the root")
    stray = np.flatnonzero(~walk.reached & (left != ids))
    if stray.size:
        fail("left", f"node {stray[0]} is not reached from the root and is not a padding node; "
                     f"expected left = right = {stray[0]}")
    branch = walk.reached & (left != ids)
    for name in ("feature", "threshold"):
        bad = np.flatnonzero(~branch & (a[name] != 0))
        if bad.size:
            fail(name, f"node {bad[0]} is a leaf or padding node holding {a[name][bad[0]]}; expected 0")
    pad = L - R
    node_leaf = np.full(N, -1, np.int32)
    node_leaf[walk.leaves] = np.arange(R)
    real = np.r_[np.ones(R, bool), np.zeros(pad, bool)]
    implied = {
        "node_leaf": (node_leaf, "the depth-first, left-first leaf index of each leaf node, "
                                 "-1 at branch and padding nodes"),
        "leaf_mask": (real, f"True for the {R} leaves reached from the root, then False"),
        "leaf_node": (np.r_[walk.leaves, np.zeros(pad, np.int64)], "each leaf's node, 0 for padding"),
        "leaf_depth": (np.r_[walk.depth, np.zeros(pad, np.int32)], "each leaf's depth, 0 for padding"),
        "leaf_path": (np.pad(walk.path, ((0, pad), (0, P - walk.path.shape[1])), constant_values=-1),
                      "the nodes from the root to each leaf, then -1"),
        "leaf_lower": (np.r_[walk.lower, np.full((pad, m), np.inf, np.float32)],
                       "the lower bounds the splits imply, +inf for padding"),
        "leaf_upper": (np.r_[walk.upper, np.full((pad, m), -np.inf, np.float32)],
                       "the upper bounds the splits imply, -inf for padding"),
    }
    for name, (expected, meaning) in implied.items():
        wrong = np.flatnonzero(np.any((a[name] != expected).reshape(a[name].shape[0], -1), axis=1))
        if wrong.size:
            i = wrong[0]
            fail(name, f"{name}[{i}] = {a[name][i].tolist()}, expected {expected[i].tolist()} ({meaning})")
    if not support:
        return

    # The data support: empty, or a box inside the leaf box and the data bounds.
    lower, upper, count = a["support_lower"], a["support_upper"], a["support_count"]
    empty = np.all(lower == np.inf, axis=1) & np.all(upper == -np.inf, axis=1)
    checks = (
        ("support_count", count < -1, "a count below -1; expected a number of samples, or -1 (unknown)"),
        ("support_count", ~real & ((count != 0) | ~empty),
         "a padding leaf with samples; expected count 0 and the empty support +inf, -inf"),
        ("support_lower", real & (count == 0) & ~empty,
         "a leaf without samples (count 0) and a non-empty support; expected +inf, -inf"),
        ("support_count", real & (count > 0) & empty, "samples in a leaf with an empty support"),
    )
    for name, bad, what in checks:
        if bad.any():
            i = np.flatnonzero(bad)[0]
            fail(name, f"leaf {i} (count {count[i]}): {what}")
    box = real & ~empty
    inside_lower = np.maximum(a["leaf_lower"], a["data_lower"])
    inside_upper = np.minimum(a["leaf_upper"], a["data_upper"])
    checks = (
        ("support_lower", ~np.isfinite(lower) | (lower < inside_lower),
         "outside the leaf box and data bounds (or infinite) at feature"),
        ("support_upper", ~np.isfinite(upper) | (upper > inside_upper),
         "outside the leaf box and data bounds (or infinite) at feature"),
        ("support_upper", upper < lower, "below support_lower at feature"),
    )
    for name, bad, what in checks:
        bad = np.argwhere(box[:, None] & bad)
        if bad.size:
            i, j = bad[0]
            fail(name, f"leaf {i}: {a[name][i, j]} {what} {j}; expected a finite box with "
                       f"max(leaf_lower, data_lower) <= support_lower <= support_upper <= "
                       f"min(leaf_upper, data_upper)")


def _default_support(leaf_lower, leaf_upper, data_lower, data_upper, leaf_mask):
    """The support where the samples are unknown: each leaf box (L, m) clipped to the data
    bounds (empty where they do not meet), count -1; padding leaves (``leaf_mask`` False)
    empty with count 0."""
    lower = np.maximum(leaf_lower, data_lower).astype(np.float32)
    upper = np.minimum(leaf_upper, data_upper).astype(np.float32)
    empty = np.any(lower > upper, axis=1) | ~leaf_mask
    lower[empty], upper[empty] = np.inf, -np.inf
    return lower, upper, np.where(leaf_mask, -1, 0).astype(np.int32)


def _leaf_rows_of_support(support, leaf_nodes, num_nodes, m):
    """from_arrays' node-indexed (N, m), (N, m), (N,) support -> the leaves' rows."""
    lower, upper, count = (np.asarray(a) for a in support)
    for name, arr, shape in (("support_lower", lower, (num_nodes, m)),
                             ("support_upper", upper, (num_nodes, m)),
                             ("support_count", count, (num_nodes,))):
        if arr.shape != shape:
            raise ValueError(f"expected {name} of shape {shape}, got {arr.shape}")
    if count.dtype.kind not in "iu":
        raise ValueError(f"expected integer support_count, got dtype {count.dtype}")
    return (lower[leaf_nodes].astype(np.float32), upper[leaf_nodes].astype(np.float32),
            count[leaf_nodes].astype(np.int32))


def _scalar(contents: dict[str, np.ndarray], key: str, kinds: str, what: str, source: str):
    """The single value stored under ``key`` (None if absent); FlatTreeFormatError unless it
    is a 0-d array of one of the dtype kinds ``kinds``."""
    a = contents.get(key)
    if a is None:
        return None
    if a.shape != () or a.dtype.kind not in kinds:
        raise FlatTreeFormatError(f"{source}array {key}: {a.dtype} of shape {a.shape}, expected a single {what}")
    return a.item()


def _read(path, *, tree: bool) -> tuple[dict[str, np.ndarray] | None, int | None, dict[str, Any]]:
    """(arrays, max_depth, metadata) of a FlatTree file; arrays validated (and a format-1
    file's support filled in) where ``tree``, else None."""
    contents = read_arrays(path, FlatTreeFormatError, "FlatTree")
    source = f"{path}: "
    if _scalar(contents, "format_name", "U", "string", source) != _FORMAT_NAME:
        raise FlatTreeFormatError(f"{path}: not a FlatTree file (no '{_FORMAT_NAME}' marker)")
    version = _scalar(contents, "format_version", "iu", "integer", source)
    if version not in _READ_VERSIONS:
        raise FlatTreeFormatError(f"{path}: FlatTree format version {version}, this library "
                                  f"reads versions {', '.join(map(str, _READ_VERSIONS))}")
    fields = _ARRAY_FIELDS if version >= 2 else _ARRAY_FIELDS[:-len(_SUPPORT_FIELDS)]
    missing = [k for k in (*fields, "max_depth", "metadata_json") if k not in contents]
    if missing:
        raise FlatTreeFormatError(f"{path}: missing arrays {missing}")
    text = _scalar(contents, "metadata_json", "U", "JSON string", source)
    try:
        metadata = json.loads(text)
    except (ValueError, RecursionError) as err:
        raise FlatTreeFormatError(f"{path}: array metadata_json: not valid JSON ({err})") from err
    if not isinstance(metadata, dict):
        raise FlatTreeFormatError(f"{path}: array metadata_json: a JSON {type(metadata).__name__}, "
                                  f"expected a JSON object (a dict)")
    if not tree:
        return None, None, metadata
    max_depth = _scalar(contents, "max_depth", "iu", "integer", source)
    arrays = {k: contents[k] for k in fields}
    if version == 1:
        _check_arrays(arrays, max_depth, source, support=False)
        arrays.update(zip(_SUPPORT_FIELDS, _default_support(
            arrays["leaf_lower"], arrays["leaf_upper"], arrays["data_lower"], arrays["data_upper"],
            arrays["leaf_mask"])))
        warnings.warn(f"{path}: FlatTree format 1 has no data support; support_lower and "
                      f"support_upper are set to the leaf boxes clipped to the data bounds, "
                      f"support_count to -1 (unknown)", FlatTreeFormatWarning, stacklevel=3)
    _check_arrays(arrays, max_depth, source)
    return arrays, max_depth, metadata


def _round_down_to_float32(t: np.ndarray) -> np.ndarray:
    """Largest float32 <= t: for float32 x, ``x <= t`` then equals ``x <= result``."""
    t32 = t.astype(np.float32)
    return np.where(t32.astype(np.float64) > t, np.nextafter(t32, np.float32(-np.inf)), t32)


def _default_scale(spread: np.ndarray) -> np.ndarray:
    spread = np.asarray(spread, np.float32)
    return np.where(spread > 0, spread, 1.0).astype(np.float32)


def _default_output_scale(coef, intercept, lower, upper) -> np.ndarray:
    # Range of the leaf models over their boxes within the data (interval arithmetic).
    mid, half = (lower + upper) / 2, (upper - lower) / 2
    centre = np.einsum("lnm,lm->ln", coef, mid) + intercept
    radius = np.einsum("lnm,lm->ln", np.abs(coef), half)
    return _default_scale((centre + radius).max(axis=0) - (centre - radius).min(axis=0))


def _check_scale(name: str, scale, size: int) -> np.ndarray:
    scale = np.asarray(scale, np.float32)
    if scale.shape != (size,) or not np.all(np.isfinite(scale) & (scale > 0)):
        raise ValueError(f"expected {name} of {size} positive finite values, got {scale}")
    return scale


def _check_data(X, num_features: int) -> np.ndarray:
    X = np.asarray(X, np.float32)
    if X.ndim != 2 or X.shape[1] != num_features or X.shape[0] == 0:
        raise ValueError(f"expected the fitting data X of shape (samples, {num_features}), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("the fitting data X contains NaN or inf")
    return X
