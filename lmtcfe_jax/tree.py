"""FlatTree: a linear model tree as padded, static-shaped arrays.

A node ``i`` sends ``x`` to ``left[i]`` when ``x[feature[i]] <= threshold[i]`` and to
``right[i]`` otherwise (scikit-learn's convention). Leaf ``l`` therefore holds the box
``leaf_lower[l] < x <= leaf_upper[l]`` (lower bound exclusive, upper inclusive) and
predicts ``coef[l] @ x + intercept[l]``. Leaves are numbered in depth-first, left-first
order, which is the order the paper's leaf ordering visits a subtree in.

Shapes: N nodes, L leaves, D = max_depth, m input features, n outputs.
"""

from __future__ import annotations

import json
import os
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.files import read_arrays

FORMAT_VERSION = 1
_FORMAT_NAME = "lmtcfe_jax.FlatTree"
_ARRAY_FIELDS = (
    "feature", "threshold", "left", "right", "node_leaf", "leaf_node", "leaf_depth",
    "leaf_path", "leaf_lower", "leaf_upper", "coef", "intercept", "leaf_mask",
    "data_lower", "data_upper", "feature_scale", "output_scale",
)


class FlatTreeFormatError(ValueError):
    """A saved FlatTree file is corrupt, truncated, of another format or version."""


@flax.struct.dataclass
class FlatTree:
    """A (multi-output) linear model tree flattened into padded arrays.

    Attributes:
      feature: (N,) int32 split feature of each branch node (0 at leaves).
      threshold: (N,) float32; go left iff ``x[feature] <= threshold``.
      left, right: (N,) int32 children; a leaf points to itself.
      node_leaf: (N,) int32 leaf index of a leaf node, -1 for a branch node.
      leaf_node: (L,) int32 node index of each leaf.
      leaf_depth: (L,) int32 depth of each leaf (root has depth 0).
      leaf_path: (L, D + 1) int32 node indices from the root to the leaf, -1 past it.
      leaf_lower, leaf_upper: (L, m) float32 box ``lower < x <= upper`` (+-inf where open).
      coef: (L, n, m) float32 leaf linear models; intercept: (L, n) float32.
      leaf_mask: (L,) bool, False for padding leaves.
      data_lower, data_upper: (m,) float32 per-feature min and max of the fitting data.
      feature_scale: (m,) float32; output_scale: (n,) float32, the units in which
        distances are measured (weights ``1/feature_scale`` and ``1/output_scale**2``).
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
        coef = self.coef[leaf]
        return jnp.sum(coef * x[..., None, :], axis=-1) + self.intercept[leaf]

    def predict(self, x: jax.Array) -> jax.Array:
        """Tree output. x: (B, m) -> (B, n)."""
        return self.predict_leaf(x, self.apply(x))

    # ---------------------------------------------------------------- padding
    def pad(self, num_nodes: int, num_leaves: int, max_depth: int | None = None) -> "FlatTree":
        """The same tree padded to at least ``num_nodes`` nodes, ``num_leaves`` leaves and
        ``max_depth``, so that trees of different sizes share one compiled program.
        Padding leaves have an empty box and ``leaf_mask`` False: no state reaches them and
        the solver never proposes them."""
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
            max_depth=max_depth,
        )

    # ------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, *, children_left, children_right, feature, threshold, leaf_coef,
                    leaf_intercept, data_lower, data_upper, feature_scale=None,
                    output_scale=None) -> "FlatTree":
        """Build a FlatTree from scikit-learn style node arrays.

        Args:
          children_left, children_right: (N,) child node indices, -1 at leaves; node 0 is
            the root.
          feature, threshold: (N,) split of each branch node (go left iff x <= threshold).
            Thresholds are rounded down to float32, which keeps the split exact for float32
            inputs.
          leaf_coef: (N, n, m) linear coefficients at leaf nodes (rows of branch nodes are
            ignored); leaf_intercept: (N, n).
          data_lower, data_upper: (m,) per-feature min and max of the fitting data.
          feature_scale: (m,) default ``data_upper - data_lower``; output_scale: (n,)
            default the spread of the leaf models' outputs over the data box corners.
        """
        children_left = np.asarray(children_left, np.int64)
        children_right = np.asarray(children_right, np.int64)
        feature = np.asarray(feature, np.int64)
        threshold = _round_down_to_float32(np.asarray(threshold, np.float64))
        leaf_coef = np.asarray(leaf_coef, np.float64)
        leaf_intercept = np.asarray(leaf_intercept, np.float64)
        data_lower = np.asarray(data_lower, np.float32)
        data_upper = np.asarray(data_upper, np.float32)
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

        # Depth-first, left-first walk: leaf numbering, boxes and root paths.
        node_leaf = -np.ones(num_nodes, np.int64)
        leaf_nodes, depths, paths, lowers, uppers = [], [], [], [], []
        stack = [(0, 0, (), np.full(m, -np.inf), np.full(m, np.inf))]
        visited = np.zeros(num_nodes, bool)
        while stack:
            node, depth, path, lower, upper = stack.pop()
            if visited[node]:
                raise ValueError(f"node {node} is reached twice: the arrays do not form a tree")
            visited[node] = True
            path = path + (node,)
            left, right = children_left[node], children_right[node]
            if left == -1:
                node_leaf[node] = len(leaf_nodes)
                leaf_nodes.append(node)
                depths.append(depth)
                paths.append(path)
                lowers.append(lower)
                uppers.append(upper)
                continue
            if not (0 < left < num_nodes and 0 < right < num_nodes):
                raise ValueError(f"node {node} has children ({left}, {right}) outside [1, {num_nodes})")
            f, t = feature[node], threshold[node]
            if not 0 <= f < m:
                raise ValueError(f"node {node} splits on feature {f}, expected one of 0..{m - 1}")
            left_upper, right_lower = upper.copy(), lower.copy()
            left_upper[f] = min(upper[f], t)
            right_lower[f] = max(lower[f], t)
            stack.append((right, depth + 1, path, right_lower, upper))
            stack.append((left, depth + 1, path, lower, left_upper))

        leaf_nodes = np.asarray(leaf_nodes)
        num_leaves, max_depth = len(leaf_nodes), max(depths)
        leaf_path = -np.ones((num_leaves, max_depth + 1), np.int64)
        for i, path in enumerate(paths):
            leaf_path[i, :len(path)] = path
        is_leaf = children_left == -1
        node_ids = np.arange(num_nodes)
        coef = leaf_coef[leaf_nodes].astype(np.float32)
        intercept = leaf_intercept[leaf_nodes].astype(np.float32)
        if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(intercept))):
            raise ValueError("leaf coefficients and intercepts must be finite")
        if feature_scale is None:
            feature_scale = _default_scale(data_upper - data_lower)
        if output_scale is None:
            box_lower = np.clip(np.stack(lowers), data_lower, data_upper)
            box_upper = np.clip(np.stack(uppers), data_lower, data_upper)
            output_scale = _default_output_scale(coef, intercept, box_lower, box_upper)
        feature_scale = _check_scale("feature_scale", feature_scale, m)
        output_scale = _check_scale("output_scale", output_scale, n)
        return cls(
            feature=jnp.asarray(np.where(is_leaf, 0, feature), jnp.int32),
            threshold=jnp.asarray(np.where(is_leaf, 0.0, threshold), jnp.float32),
            left=jnp.asarray(np.where(is_leaf, node_ids, children_left), jnp.int32),
            right=jnp.asarray(np.where(is_leaf, node_ids, children_right), jnp.int32),
            node_leaf=jnp.asarray(node_leaf, jnp.int32),
            leaf_node=jnp.asarray(leaf_nodes, jnp.int32),
            leaf_depth=jnp.asarray(depths, jnp.int32),
            leaf_path=jnp.asarray(leaf_path, jnp.int32),
            leaf_lower=jnp.asarray(np.stack(lowers), jnp.float32),
            leaf_upper=jnp.asarray(np.stack(uppers), jnp.float32),
            coef=jnp.asarray(coef),
            intercept=jnp.asarray(intercept),
            leaf_mask=jnp.ones(num_leaves, bool),
            data_lower=jnp.asarray(data_lower),
            data_upper=jnp.asarray(data_upper),
            feature_scale=jnp.asarray(feature_scale),
            output_scale=jnp.asarray(output_scale),
            max_depth=int(max_depth),
        )

    @classmethod
    def from_sklearn(cls, model, X, *, feature_scale=None, output_scale=None) -> "FlatTree":
        """From a fitted ``sklearn.tree.DecisionTreeRegressor`` (constant leaves, any
        number of outputs). ``X`` is the data it was fitted on (or any array spanning the
        same region), from which the data bounds are taken; scikit-learn does not keep them."""
        tree = getattr(model, "tree_", None)
        if tree is None or not hasattr(tree, "children_left"):
            raise TypeError(f"expected a fitted sklearn DecisionTreeRegressor, got {type(model).__name__}")
        X = _check_data(X, model.n_features_in_)
        value = tree.value[:, :, 0]  # (N, n)
        n = value.shape[1]
        return cls.from_arrays(
            children_left=tree.children_left, children_right=tree.children_right,
            feature=tree.feature, threshold=tree.threshold,
            leaf_coef=np.zeros((tree.node_count, n, X.shape[1])), leaf_intercept=value,
            data_lower=X.min(axis=0), data_upper=X.max(axis=0),
            feature_scale=feature_scale, output_scale=output_scale)

    @classmethod
    def from_linear_tree(cls, model, X, *, feature_scale=None, output_scale=None) -> "FlatTree":
        """From a fitted ``lineartree.LinearTreeRegressor`` (linear leaves, any number of
        outputs, any linear base estimator with ``coef_`` and ``intercept_``). ``X`` is the
        data it was fitted on, for the data bounds."""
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
        return cls.from_arrays(
            children_left=children_left, children_right=children_right, feature=feature,
            threshold=threshold, leaf_coef=coef, leaf_intercept=intercept,
            data_lower=X.min(axis=0), data_upper=X.max(axis=0),
            feature_scale=feature_scale, output_scale=output_scale)

    # ------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, *, metadata: dict[str, Any] | None = None) -> None:
        """Write the tree to one ``.npz`` file (plain arrays, no pickle), with a format
        version and optional JSON-serialisable ``metadata`` (names, fidelity report)."""
        arrays = {name: np.asarray(getattr(self, name)) for name in _ARRAY_FIELDS}
        arrays["format_name"] = np.array(_FORMAT_NAME)
        arrays["format_version"] = np.array(FORMAT_VERSION, np.int64)
        arrays["max_depth"] = np.array(self.max_depth, np.int64)
        arrays["metadata_json"] = np.array(json.dumps(metadata or {}))
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FlatTree":
        """Read a tree written by :meth:`save`. Never executes code from the file."""
        return cls(**_read(path)[0])

    @staticmethod
    def load_metadata(path: str | os.PathLike) -> dict[str, Any]:
        """The metadata dict saved with the tree."""
        return _read(path)[1]


def _read(path) -> tuple[dict[str, Any], dict[str, Any]]:
    contents = read_arrays(path, FlatTreeFormatError, "FlatTree")
    if contents.get("format_name", np.array("")).item() != _FORMAT_NAME:
        raise FlatTreeFormatError(f"{path}: not a FlatTree file (no '{_FORMAT_NAME}' marker)")
    version = int(contents["format_version"]) if "format_version" in contents else -1
    if version != FORMAT_VERSION:
        raise FlatTreeFormatError(
            f"{path}: FlatTree format version {version}, this library reads version {FORMAT_VERSION}")
    missing = [k for k in (*_ARRAY_FIELDS, "max_depth", "metadata_json") if k not in contents]
    if missing:
        raise FlatTreeFormatError(f"{path}: missing arrays {missing}")
    fields = {k: jnp.asarray(contents[k]) for k in _ARRAY_FIELDS}
    fields["max_depth"] = int(contents["max_depth"])
    _check_loaded_shapes(path, fields)
    try:
        metadata = json.loads(contents["metadata_json"].item())
    except json.JSONDecodeError as err:
        raise FlatTreeFormatError(f"{path}: metadata is not valid JSON ({err})") from err
    return fields, metadata


def _check_loaded_shapes(path, f) -> None:
    N, L = f["feature"].shape[0], f["leaf_mask"].shape[0]
    n, m = f["intercept"].shape[1], f["data_lower"].shape[0]
    expected = {
        "threshold": (N,), "left": (N,), "right": (N,), "node_leaf": (N,), "leaf_node": (L,),
        "leaf_depth": (L,), "leaf_path": (L, f["max_depth"] + 1), "leaf_lower": (L, m),
        "leaf_upper": (L, m), "coef": (L, n, m), "intercept": (L, n), "data_upper": (m,),
        "feature_scale": (m,), "output_scale": (n,),
    }
    for name, shape in expected.items():
        if f[name].shape != shape:
            raise FlatTreeFormatError(f"{path}: array {name} has shape {f[name].shape}, expected {shape}")
    for name in ("left", "right"):
        if np.any((np.asarray(f[name]) < 0) | (np.asarray(f[name]) >= N)):
            raise FlatTreeFormatError(f"{path}: array {name} points outside the {N} nodes")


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
