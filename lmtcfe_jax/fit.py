"""Best-first growth of multi-output linear model trees from binned sufficient statistics.

Every candidate split of a node is scored at once: the node's samples are binned per split
feature (``n_thresholds`` quantile cut points, fixed for the whole fit), each bin holds the
moments of ``z = [x_linear, 1]`` and ``y`` (``sum z zᵀ``, ``sum z yᵀ``, ``sum y²``), and
cumulative sums over the bins give the moments of the left and right side of every
threshold. Each side's ridge objective follows in closed form from a ``p × p`` symmetric
elimination (``p`` = linear features + 1), so the cost of a node is one pass over its
samples plus ``2 · features · thresholds`` tiny eliminations, whatever the number of
thresholds.

The moments are accumulated in float64 (features and outputs are standardised first), so
the objectives, which are differences of large sums, keep their precision deep in the tree.
Only the smaller child of a split is binned; the larger child's moments are the parent's
minus the smaller's.

One compiled program does the work of a batch of splits (``_expand``): the histograms of up
to ``_BATCH`` smaller children, in a loop over fixed-size chunks of rows whose count is a
run-time value, and the best split of each of their children. Its shapes depend only on the
data size (padded to a few buckets), the feature and output counts and ``n_thresholds``, so
a fit compiles once, and refits on data of similar size compile nothing. Growth stays
exactly best-first: the batch is the best open leaves, computed ahead of when they are
split, and children of leaves that never get split are dropped.
"""

from __future__ import annotations

import heapq
import numbers

import jax
import jax.numpy as jnp
from jax import lax
import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted

from lmtcfe_jax.compilation import jit
from lmtcfe_jax.tree import FlatTree, leaf_support

try:  # scikit-learn >= 1.6
    from sklearn.utils.validation import validate_data as _validate_data
except ImportError:  # scikit-learn 1.5
    def _validate_data(estimator, *args, **kwargs):
        return estimator._validate_data(*args, **kwargs)

_BATCH = 8  # leaves whose children one compiled call computes
_CHUNK = 1024  # rows per histogram step (cache-sized)
_UNROLL_MAX_P = 12  # up to this many linear features + 1, unrolled elimination (compile time)


class LinearModelTreeRegressor(RegressorMixin, BaseEstimator):
    """A multi-output linear model tree grown best-first.

    Each leaf holds one ridge-regularised linear model of all outputs (the intercept is not
    regularised). Growth repeatedly splits the leaf whose best split lowers the total
    weighted squared error most (exactly: the ridge objective, squared error plus the
    leaves' ``ridge`` penalties, which the leaf models minimise), and stops at
    ``max_leaves`` leaves, when no leaf can split within ``max_depth`` and
    ``min_samples_leaf``, or when no split lowers the error.
    Candidate thresholds of each feature are its ``n_thresholds`` quantiles over the whole
    training data; a sample goes left iff ``x[feature] <= threshold``.

    Ordered feature groups (the ordered feature splitting of Gjærum et al. 2021): with
    ``feature_groups=[g0, g1, ...]`` only features in the groups are split on, and a node
    splits on the best split of the *first* group ``g_k`` whose best split lowers the
    node's squared error by at least ``group_gain_fraction`` times that error. If no group
    reaches that fraction, the node takes the best split over all groups (so the order is a
    preference for splits that matter, and small refinements still follow the error). The
    leaf's priority in best-first growth is the gain of the split so chosen.

    Parameters:
      max_leaves: int >= 1, the leaf budget.
      max_depth: int >= 0 or None (unbounded).
      min_samples_leaf: int >= 1, the fewest training samples in a leaf.
      n_thresholds: int >= 1, candidate thresholds per feature (quantiles).
      ridge: float >= 0, L2 penalty on the coefficients of standardised features.
      output_weights: None or (n_outputs,) positive weights of each output's squared error,
        in the outputs' units; None weighs each output by the inverse of its variance
        (standardised outputs).
      split_features: None (all) or feature indices that may be split on.
      linear_features: None (all) or feature indices used by the leaf models.
      feature_groups: None or a sequence of sequences of feature indices (see above);
        overrides ``split_features``.
      group_gain_fraction: float in [0, 1], the fraction of a node's error the first
        group's split must remove to be preferred.

    Fitted attributes: ``children_left_, children_right_, feature_, threshold_`` (nodes,
    scikit-learn conventions), ``coef_`` (nodes, n_outputs, n_features) and
    ``intercept_`` (nodes, n_outputs) of the leaf models in the data's units,
    ``node_samples_`` (nodes,), ``n_leaves_``, ``depth_``, ``data_lower_, data_upper_``
    (n_features,), ``output_scale_`` (n_outputs,), ``n_features_in_``, ``n_outputs_``, and
    the leaves' data support ``support_lower_, support_upper_`` (nodes, n_features) and
    ``support_count_`` (nodes,): the min, max and number of the training samples that the
    exported FlatTree sends to each leaf (float32 routing, ``tree.leaf_support``; rows of
    branch nodes empty: +inf, -inf, 0).
    A feature constant within a leaf's training samples gets the coefficient 0 exactly in
    that leaf (it cannot be told apart from the intercept there).
    """

    def __init__(self, max_leaves=32, max_depth=None, min_samples_leaf=5, n_thresholds=32,
                 ridge=1e-6, output_weights=None, split_features=None, linear_features=None,
                 feature_groups=None, group_gain_fraction=0.01):
        self.max_leaves = max_leaves
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.n_thresholds = n_thresholds
        self.ridge = ridge
        self.output_weights = output_weights
        self.split_features = split_features
        self.linear_features = linear_features
        self.feature_groups = feature_groups
        self.group_gain_fraction = group_gain_fraction

    # Estimator tags: multi-output y, y required. scikit-learn >= 1.6 reads
    # __sklearn_tags__; scikit-learn 1.5 reads _more_tags.
    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        tags.target_tags.required = True
        return tags

    def _more_tags(self):
        return {"multioutput": True, "requires_y": True}

    # -------------------------------------------------------------------- fit
    def fit(self, X, y):
        """Grow the tree. X: (samples, features); y: (samples,) or (samples, outputs)."""
        X, y = _validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        y = np.asarray(y, np.float64)
        self._y_1d = y.ndim == 1
        Y = y.reshape(len(y), -1)
        num, m = X.shape
        self._check_params(num, m, Y.shape[1])
        linear = _feature_list(self.linear_features, m, "linear_features")
        groups = self._groups(m)
        split = sorted({f for g in groups for f in g})

        # Standardise: features by mean/std, outputs by weight; the fit minimises
        # sum_j w_j (y_j - f_j)^2, i.e. the plain squared error of Ys.
        x_mean = X[:, linear].mean(axis=0)
        x_std = _nonzero(X[:, linear].std(axis=0))
        y_mean = Y.mean(axis=0)
        if self.output_weights is None:
            y_scale = _nonzero(Y.std(axis=0))
        else:
            y_scale = 1.0 / np.sqrt(np.asarray(self.output_weights, np.float64))
        Z = np.concatenate([(X[:, linear] - x_mean) / x_std, np.ones((num, 1))], axis=1)
        Ys = (Y - y_mean) / y_scale

        cuts = _quantile_cuts(X[:, split], self.n_thresholds)  # (ms, T)
        bins = np.stack([np.searchsorted(cuts[j], X[:, f], side="left")
                         for j, f in enumerate(split)], axis=1).astype(np.int32)
        group_mask = np.array([[f in g for f in split] for g in groups], bool)  # (G, ms)

        grown = _grow(Z, Ys, bins, cuts, group_mask, max_leaves=self.max_leaves,
                      max_depth=self.max_depth, min_samples_leaf=self.min_samples_leaf,
                      ridge=float(self.ridge), group_gain_fraction=float(self.group_gain_fraction))
        left, right, node_feature, node_bin, totals, counts, depths = grown

        # Leaf models in standardised units, then mapped back to the data's units.
        w = _ridge_numpy(totals, len(linear) + 1, Y.shape[1], float(self.ridge))  # (N, p, n)
        w_lin = w[:, :-1, :] / x_std[None, :, None]  # (N, q, n)
        coef = np.zeros((len(left), Y.shape[1], m))
        coef[:, :, linear] = np.transpose(w_lin, (0, 2, 1)) * y_scale[None, :, None]
        intercept = (w[:, -1, :] - np.einsum("q,Nqn->Nn", x_mean, w_lin)) * y_scale + y_mean
        is_leaf = left == -1
        coef[~is_leaf] = 0.0
        intercept[~is_leaf] = 0.0

        split = np.asarray(split)
        self.children_left_ = left
        self.children_right_ = right
        self.feature_ = np.where(is_leaf, -2, split[np.maximum(node_feature, 0)])
        self.threshold_ = np.where(
            is_leaf, -2.0, cuts[np.maximum(node_feature, 0), np.maximum(node_bin, 0)])
        self.coef_ = coef
        self.intercept_ = intercept
        self.node_samples_ = counts
        self.n_leaves_ = int(is_leaf.sum())
        self.depth_ = int(depths.max())
        self.n_outputs_ = Y.shape[1]
        self.data_lower_ = X.min(axis=0)
        self.data_upper_ = X.max(axis=0)
        self.output_scale_ = y_scale
        self.support_lower_, self.support_upper_, self.support_count_ = leaf_support(
            left, right, self.feature_, self.threshold_, X)
        return self

    def _check_params(self, num, m, n):
        def integer(name, low, allow_none=False):
            value = getattr(self, name)
            if value is None and allow_none:
                return
            if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}"
                                 f"{' or None' if allow_none else ''}, got {value!r}")
        integer("max_leaves", 1)
        integer("max_depth", 0, allow_none=True)
        integer("min_samples_leaf", 1)
        integer("n_thresholds", 1)
        if not (isinstance(self.ridge, numbers.Real) and np.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be a finite number >= 0, got {self.ridge!r}")
        if not (isinstance(self.group_gain_fraction, numbers.Real)
                and 0 <= self.group_gain_fraction <= 1):
            raise ValueError(f"group_gain_fraction must be in [0, 1], got {self.group_gain_fraction!r}")
        if num < self.min_samples_leaf:
            raise ValueError(f"got {num} sample(s), fewer than min_samples_leaf={self.min_samples_leaf}")
        if self.output_weights is not None:
            w = np.asarray(self.output_weights, np.float64)
            if w.shape != (n,) or not np.all(np.isfinite(w) & (w > 0)):
                raise ValueError(f"output_weights must be {n} positive finite weights (one per "
                                 f"output), got {self.output_weights!r}")

    def _groups(self, m) -> list[list[int]]:
        if self.feature_groups is None:
            return [_feature_list(self.split_features, m, "split_features")]
        groups = [_feature_list(g, m, f"feature_groups[{i}]")
                  for i, g in enumerate(self.feature_groups)]
        if not groups:
            raise ValueError("feature_groups must hold at least one group of feature indices")
        return groups

    # ---------------------------------------------------------------- predict
    def apply(self, X) -> np.ndarray:
        """Leaf node index of each sample. X: (B, features) -> (B,) int."""
        check_is_fitted(self)
        X = _validate_data(self, X, reset=False, dtype=np.float64)
        return self._apply(X)

    def _apply(self, X):
        node = np.zeros(len(X), np.int64)
        rows = np.arange(len(X))
        for _ in range(self.depth_):
            leaf = self.children_left_[node] == -1
            go_left = X[rows, np.maximum(self.feature_[node], 0)] <= self.threshold_[node]
            node = np.where(leaf, node, np.where(go_left, self.children_left_[node],
                                                 self.children_right_[node]))
        return node

    def predict(self, X) -> np.ndarray:
        """X: (B, features) -> (B,) if fitted on 1-d y, else (B, outputs)."""
        check_is_fitted(self)
        X = _validate_data(self, X, reset=False, dtype=np.float64)
        node = self._apply(X)
        out = np.einsum("bnm,bm->bn", self.coef_[node], X) + self.intercept_[node]
        return out[:, 0] if self._y_1d else out

    def get_depth(self) -> int:
        check_is_fitted(self)
        return self.depth_

    def get_n_leaves(self) -> int:
        check_is_fitted(self)
        return self.n_leaves_

    def to_flat_tree(self, *, feature_scale=None, output_scale=None) -> FlatTree:
        """The fitted tree as a FlatTree, with the training data's bounds and each leaf's
        data support (``support_lower_``...). feature_scale
        defaults to the data's range per feature, output_scale to ``output_scale_`` (each
        output's standard deviation, or ``1/sqrt(output_weights)``)."""
        check_is_fitted(self)
        return FlatTree.from_arrays(
            children_left=self.children_left_, children_right=self.children_right_,
            feature=np.maximum(self.feature_, 0), threshold=np.where(self.feature_ < 0, 0.0, self.threshold_),
            leaf_coef=self.coef_, leaf_intercept=self.intercept_,
            data_lower=self.data_lower_, data_upper=self.data_upper_,
            feature_scale=feature_scale,
            output_scale=self.output_scale_ if output_scale is None else output_scale,
            support_lower=self.support_lower_, support_upper=self.support_upper_,
            support_count=self.support_count_)


# ------------------------------------------------------------------- helpers
def _feature_list(features, m, name) -> list[int]:
    if features is None:
        return list(range(m))
    out = [int(f) for f in np.atleast_1d(np.asarray(features))]
    if not out or any(f < 0 or f >= m for f in out) or len(set(out)) != len(out):
        raise ValueError(f"{name} must be distinct feature indices in 0..{m - 1}, got {features!r}")
    return out


def _nonzero(scale):
    return np.where(scale > 0, scale, 1.0)


def _quantile_cuts(X, T) -> np.ndarray:
    """(samples, ms) -> (ms, T) sorted distinct cut points per feature, taken from the data
    values (so a threshold separates training samples exactly); unused slots are +inf,
    which no split can use (its right side is empty). The maximum is never a cut."""
    cuts = np.full((X.shape[1], T), np.inf)
    q = np.arange(1, T + 1) / (T + 1)
    for j in range(X.shape[1]):
        values = np.unique(np.quantile(X[:, j], q, method="inverted_cdf"))
        values = values[values < X[:, j].max()]
        cuts[j, :len(values)] = values
    return cuts


def _moment_layout(p, n):
    """Indices into the moment vector: (p, p) -> position of z_i z_j, (p, n) -> z_i y_k,
    (n,) -> y_k². Length K = p(p+1)/2 + p n + n."""
    iu = np.triu_indices(p)
    zz = np.zeros((p, p), np.int32)
    zz[iu] = np.arange(len(iu[0]))
    zz[iu[1], iu[0]] = np.arange(len(iu[0]))
    zy = len(iu[0]) + np.arange(p * n).reshape(p, n)
    yy = len(iu[0]) + p * n + np.arange(n)
    return zz, zy, yy


def _moments(z, y):
    """(S, p), (S, n) -> (S, K) per-sample moments in the _moment_layout order."""
    p = z.shape[1]
    parts = [z[:, i:i + 1] * z[:, i:] for i in range(p)]  # row-major upper triangle
    parts.append((z[:, :, None] * y[:, None, :]).reshape(z.shape[0], -1))
    parts.append(y * y)
    return jnp.concatenate(parts, axis=1)


def _ridge_objective(rows, p, n, ridge):
    """Ridge objectives from moments: rows[k] is moment k (``_moment_layout`` order) of a
    batch, shape (Bt,). Returns J = min_w sum (y - zᵀw)² + wᵀRw summed over outputs, and the
    sample count, each (Bt,).

    J = sum y² - sum_k b_kᵀ (A + R)⁻¹ b_k is the trace of the Schur complement of A + R in
    the moment matrix of [z, y]: symmetric Gaussian elimination of the p columns of z
    (intercept first), unrolled into elementwise arithmetic on the batch (XLA on CPU runs
    that far faster than batched tiny factorisations). R = ``ridge`` on the coefficients
    and a 1e-9 · count jitter on the intercept; a pivot that has lost all but 1e-10 of its
    diagonal (a feature constant or collinear in the node) is skipped, i.e. that direction
    gets no coefficient."""
    zz, zy, yy = _moment_layout(p, n)
    order = [p - 1] + list(range(p - 1))  # intercept first: the rest become centred
    count = rows[zz[p - 1, p - 1]]
    A = [[rows[zz[i, j]] for j in order] for i in order]
    b = [[rows[zy[i, k]] for k in range(n)] for i in order]
    A[0][0] = A[0][0] + 1e-9 * jnp.maximum(count, 1.0)
    for i in range(1, p):
        A[i][i] = A[i][i] + ridge
    J = sum(rows[yy[k]] for k in range(n))
    diag = [A[i][i] for i in range(p)]
    for j in range(p):
        piv = A[j][j]
        ok = piv > 1e-10 * diag[j]
        inv = jnp.where(ok, 1.0 / jnp.where(ok, piv, 1.0), 0.0)
        J = J - inv * sum(b[j][k] * b[j][k] for k in range(n))
        for r in range(j + 1, p):
            f = A[j][r] * inv
            for c in range(r, p):
                A[r][c] = A[r][c] - f * A[j][c]
            for k in range(n):
                b[r][k] = b[r][k] - f * b[j][k]
    return J, count


def _ridge_objective_loop(M, p, n, ridge):
    """``_ridge_objective`` of M: (K, ...) as a loop over pivots on (p, p, ...) arrays: more
    arithmetic (p³ instead of p³/6 per system) but a compile time that does not grow with
    p, for many linear features."""
    zz, zy, yy = _moment_layout(p, n)
    order = np.r_[p - 1, np.arange(p - 1)]
    count = M[zz[p - 1, p - 1]]
    A = M[zz[np.ix_(order, order)]]  # (p, p, ...)
    b = M[zy[order]]  # (p, n, ...)
    J = M[yy].sum(axis=0)
    extra = (1,) * (M.ndim - 1)
    later = jnp.arange(p).reshape((p,) + extra)
    reg = jnp.where(later == 0, 1e-9 * jnp.maximum(count, 1.0), ridge)  # (p, ...)
    A = A + jnp.eye(p).reshape((p, p) + extra) * reg[:, None]
    diag = jnp.diagonal(A, axis1=0, axis2=1)  # (..., p)

    def step(j, carry):
        A, b, J = carry
        ra, rb = A[j], b[j]  # (p, ...), (n, ...)
        piv = ra[j]
        ok = piv > 1e-10 * jnp.moveaxis(diag, -1, 0)[j]
        inv = jnp.where(ok, 1.0 / jnp.where(ok, piv, 1.0), 0.0)
        J = J - inv * jnp.sum(rb * rb, axis=0)
        f = jnp.where(later > j, ra * inv, 0.0)
        return A - f[:, None] * ra[None, :], b - f[:, None] * rb[None], J

    _, _, J = lax.fori_loop(0, p, step, (A, b, J))
    return J, count


def _objectives(M, p, n, ridge):
    """Ridge objectives and counts of M: (B, 2, C, K, ms) -> each (B, 2, C, ms)."""
    if p <= _UNROLL_MAX_P:
        return _ridge_objective([M[:, :, :, k] for k in range(M.shape[3])], p, n, ridge)
    # Cache-sized chunks of systems, each eliminated with its (p, p, chunk) arrays in cache.
    K, shape = M.shape[3], M.shape[:3] + M.shape[4:]
    Mt = jnp.moveaxis(M, 3, 0).reshape(K, -1)
    size = Mt.shape[1]
    chunk = 128
    Mt = jnp.pad(Mt, ((0, 0), (0, -size % chunk))).reshape(K, -1, chunk)
    J, count = lax.map(lambda m: _ridge_objective_loop(m, p, n, ridge), jnp.moveaxis(Mt, 1, 0))
    return J.reshape(-1)[:size].reshape(shape), count.reshape(-1)[:size].reshape(shape)


def _histogram(Z, Ys, bins, idx, seg, num_chunks, *, slots, num_bins, chunk):
    """Moments per bin of each split feature for ``slots`` disjoint row sets at once.

    Z: (N, p) with the intercept column, Ys: (N, n), bins: (N, ms); idx, seg: (R,) row
    numbers and their slot (``slots`` = padding, dropped), read in ``num_chunks`` chunks of
    ``chunk`` rows (a dynamic count: one program for every batch size). Returns
    (num_bins, slots, K, ms) float64."""
    ms = bins.shape[1]
    K = _moments(Z[:1], Ys[:1]).shape[1]

    def body(i, acc):
        r = lax.dynamic_slice(idx, (i * chunk,), (chunk,))
        s = lax.dynamic_slice(seg, (i * chunk,), (chunk,))
        # Materialised once: fused into each feature's scatter it would be recomputed.
        F = lax.optimization_barrier(_moments(Z[r], Ys[r]))
        b = bins[r] + (s * num_bins)[:, None]
        for j in range(ms):
            acc = acc.at[j, b[:, j]].add(F)
        return acc

    acc = jnp.zeros((ms, (slots + 1) * num_bins, K), Z.dtype)
    acc = lax.fori_loop(0, num_chunks, body, acc)
    acc = acc.reshape(ms, slots + 1, num_bins, K)[:, :slots]
    return jnp.transpose(acc, (2, 1, 3, 0))


def _split_objectives(H, p, n, ridge):
    """Objectives of both sides of every threshold. H: (B, C, K, ms) bin moments.

    Returns J, count: (B, 2, C, ms) of the left (0) and right (1) side of the split after
    bin b (at b = B - 1 the left side is the whole node), and the node moments (C, K)."""
    total = H.sum(axis=0)  # (C, K, ms), equal for every feature

    # Bins 0..b go left; at b = B - 1 the left side is the node. A scan over the leading
    # axis is far faster on CPU than a cumulative sum along an inner one.
    _, cum = lax.scan(lambda run, h: (run + h, run + h), jnp.zeros_like(total), H)
    M = jnp.stack([cum, total - cum], axis=1)  # (B, 2, C, K, ms)
    J, count = _objectives(M, p, n, ridge)
    return J, count, total[:, :, 0]


@jit
def _best_splits(J, count, total, group_mask, min_leaf, fraction):
    """Best split of each node from ``_split_objectives``; group_mask: (G, ms).

    Returns a (C, 4 + K) float64 summary per node: gain, split feature position,
    threshold bin, node objective, node moments. A program apart from ``_expand``: XLA
    compiles the two far faster than their composition."""
    B = J.shape[0]
    q_left, q_right, q_node = J[:B - 1, 0], J[:B - 1, 1], J[B - 1, 0, :, 0]  # (T, C, ms), (C,)
    c_left, c_right = count[:B - 1, 0], count[:B - 1, 1]
    sse = jnp.maximum(q_node, 0.0)
    gain = jnp.moveaxis(q_node[:, None] - q_left - q_right, 0, 1)  # (C, T, ms)
    c_left, c_right = jnp.moveaxis(c_left, 0, 1), jnp.moveaxis(c_right, 0, 1)
    valid = (c_left >= min_leaf) & (c_right >= min_leaf)
    gain = jnp.where(valid, gain, -jnp.inf)
    feat_bin = jnp.argmax(gain, axis=1)  # (C, ms)
    feat_gain = jnp.max(gain, axis=1)
    group_gain = jnp.max(jnp.where(group_mask[None], feat_gain[:, None, :], -jnp.inf), axis=2)
    qualifies = group_gain >= jnp.maximum(fraction * sse, 1e-300)[:, None]  # (C, G)
    chosen = jnp.where(qualifies.any(axis=1), jnp.argmax(qualifies, axis=1),
                       jnp.argmax(group_gain, axis=1))
    # Every split feature is in some group, so "no group qualifies" allows them all.
    allowed = jnp.where(group_mask[chosen] | ~qualifies.any(axis=1)[:, None], feat_gain, -jnp.inf)
    feature = jnp.argmax(allowed, axis=1)
    best_bin = jnp.take_along_axis(feat_bin, feature[:, None], axis=1)[:, 0]
    best_gain = jnp.max(allowed, axis=1)
    return jnp.concatenate([jnp.stack([best_gain, feature.astype(J.dtype),
                                       best_bin.astype(J.dtype), sse], axis=1), total], axis=1)


@jit(static_argnames=("p", "n", "slots", "num_bins", "chunk"))
def _expand(Z, Ys, bins, idx, seg, num_chunks, sources, columns, has_parent, small_is_left,
            ridge, *, p, n, slots, num_bins, chunk):
    """Children of ``slots`` splits at once: bin moments of each split's smaller child (rows
    ``idx`` by slot ``seg``), the larger child's as the parent's minus those (zero where
    ``has_parent`` is false: the root is a "left child" of nothing), and the best split of
    every child. The parent of slot i is ``sources[i][:, columns[i]]``: a child in the
    output of an earlier call, read where it lies (no host round trip). One compiled
    program per data size and shape.

    Returns the children's bin moments (B, 2 slots, K, ms), left and right child of slot i
    at 2i and 2i + 1, and their ``_split_objectives``."""
    small = _histogram(Z, Ys, bins, idx, seg, num_chunks, slots=slots, num_bins=num_bins,
                       chunk=chunk)
    parent = jnp.stack([lax.dynamic_index_in_dim(src, columns[i], axis=1, keepdims=False)
                        for i, src in enumerate(sources)], axis=1)  # (B, slots, K, ms)
    large = jnp.where(has_parent[:, None, None], parent - small, 0.0)
    is_left = small_is_left[:, None, None]
    H = jnp.stack([jnp.where(is_left, small, large), jnp.where(is_left, large, small)], axis=2)
    H = H.reshape(H.shape[0], 2 * slots, *H.shape[3:])
    return (H,) + _split_objectives(H, p, n, ridge)


def _bucket(size):
    """The padded data size for ``size`` rows: a power of two, at least 4096. Only the
    rows of each batch are read, so padding costs memory, not time, and data of nearby
    sizes (refits on growing data) share compiled programs."""
    return max(4096, 1 << (int(size) - 1).bit_length())


def _grow(Z, Ys, bins, cuts, group_mask, *, max_leaves, max_depth, min_samples_leaf, ridge,
          group_gain_fraction):
    """Host loop of best-first growth. Z: (N, p), Ys: (N, n), bins: (N, ms), cuts: (ms, T).

    Growth pops the leaf of largest gain, exactly as one split per step would; but when the
    popped leaf's children are not known yet, the children of up to ``_BATCH`` of the best
    open leaves (within the leaf budget) are computed in one call. Children of leaves that
    are never split are dropped.

    Returns per node: children_left, children_right, split feature position and bin (-1 at
    leaves), moments (nodes, K), sample counts, depths."""
    num, p = Z.shape
    n = Ys.shape[1]
    num_bins = cuts.shape[1] + 1
    K = p * (p + 1) // 2 + p * n + n
    ms = bins.shape[1]
    size = _bucket(num)
    slots, chunk = _BATCH, _CHUNK
    left, right, feature, tbin, moments, counts, depths = [], [], [], [], [], [], []
    hist, samples, best, expanded, heap = {}, {}, {}, {}, []
    idx = np.zeros(size, np.int32)
    seg = np.full(size, slots, np.int32)

    with jax.enable_x64(True):
        pad = lambda a: np.concatenate([a, np.zeros((size - num,) + a.shape[1:], a.dtype)])
        data = [jnp.asarray(pad(Z)), jnp.asarray(pad(Ys)), jnp.asarray(pad(bins))]
        ridge = jnp.float64(ridge)
        choose = (jnp.asarray(group_mask), jnp.float64(min_samples_leaf),
                  jnp.float64(group_gain_fraction))
        static = dict(p=p, n=n, slots=slots, num_bins=num_bins, chunk=chunk)
        zero = jnp.zeros((num_bins, 2 * slots, K, ms))  # the parent of nothing

        def run(small_rows, parents, small_is_left):
            """Children of len(small_rows) <= slots splits -> (B, 2 slots, K, ms), summary."""
            at = 0
            for i, rows in enumerate(small_rows):
                idx[at:at + len(rows)], seg[at:at + len(rows)] = rows, i
                at += len(rows)
            end = -(-at // chunk) * chunk
            seg[at:end] = slots
            sources = tuple(parents[i][0] if i < len(parents) else zero for i in range(slots))
            columns = np.array([parents[i][1] if i < len(parents) else 0 for i in range(slots)],
                               np.int32)
            flags = np.arange(slots) < len(parents)
            sil = np.zeros(slots, bool)
            sil[:len(small_is_left)] = small_is_left
            H, J, count, total = _expand(*data, idx, seg, np.int32(end // chunk), sources,
                                         columns, flags, sil, ridge, **static)
            summary = np.asarray(_best_splits(J, count, total, *choose))  # waits for both
            # calls: idx, seg may be aliased
            seg[:end] = slots
            return H, summary

        def expand(nodes):
            small_rows, parents, sils, parts = [], [], [], []
            for node in nodes:
                f, t = best[node]
                rows = samples[node]
                goes_left = bins[rows, f] <= t
                rows_left, rows_right = rows[goes_left], rows[~goes_left]
                small_is_left = len(rows_left) <= len(rows_right)
                small_rows.append(rows_left if small_is_left else rows_right)
                parents.append(hist.pop(node))
                sils.append(small_is_left)
                parts.append((rows_left, rows_right))
            H, summary = run(small_rows, parents, sils)
            for i, node in enumerate(nodes):
                expanded[node] = [((H, 2 * i + side), summary[2 * i + side], parts[i][side])
                                  for side in (0, 1)]

        def add_node(H, summary, rows, depth):
            node = len(left)
            gain, f, t = summary[0], int(summary[1]), int(summary[2])
            left.append(-1), right.append(-1), feature.append(-1), tbin.append(-1)
            moments.append(summary[4:]), counts.append(len(rows)), depths.append(depth)
            if (np.isfinite(gain) and gain > tolerance and len(rows) >= 2 * min_samples_leaf
                    and (max_depth is None or depth < max_depth)):
                hist[node], samples[node], best[node] = H, rows, (f, t)
                heapq.heappush(heap, (-float(gain), node))

        rows = np.arange(num)
        H, summary = run([rows], [], [True])  # the root: the "left child" of nothing
        tolerance = 1e-12 * max(float(summary[0, 3]), 1e-300)
        add_node((H, 0), summary[0], rows, 0)
        leaves = 1
        while heap and leaves < max_leaves:
            node = heap[0][1]
            if node not in expanded:
                # The open leaves that could still be split within the budget, best first.
                ahead = [nd for _, nd in sorted(heap)[:max_leaves - leaves] if nd not in expanded]
                expand(ahead[:slots])
            heapq.heappop(heap)
            (H_left, s_left, rows_left), (H_right, s_right, rows_right) = expanded.pop(node)
            f, t = best.pop(node)
            samples.pop(node)
            left[node], right[node] = len(left), len(left) + 1
            feature[node], tbin[node] = f, t
            add_node(H_left, s_left, rows_left, depths[node] + 1)
            add_node(H_right, s_right, rows_right, depths[node] + 1)
            leaves += 1
    return (np.asarray(left), np.asarray(right), np.asarray(feature), np.asarray(tbin),
            np.stack(moments), np.asarray(counts), np.asarray(depths))


def _ridge_numpy(M, p, n, ridge):
    """Leaf models from moments, float64: M (N, K) -> w (N, p, n), intercept unpenalised.

    A feature constant in a node (its spread about the node's mean at most 1e-10 of its
    second moment, the split objective's pivot tolerance) is left out of the node's model:
    its weight is exactly 0. Otherwise the minimum-norm solution where a node's features
    are collinear (possible with ``ridge=0``): directions below 1e-10 of the largest
    eigenvalue get no weight. Nodes without a constant feature are solved all at once, as
    if no node had one."""
    zz, zy, _ = _moment_layout(p, n)
    A, b = M[:, zz], M[:, zy]
    count = A[:, -1, -1]
    second = np.diagonal(A, axis1=1, axis2=2)[:, :-1]  # (N, p - 1) sums of z_j²
    constant = second - A[:, :-1, -1] ** 2 / np.maximum(count, 1.0)[:, None] <= 1e-10 * second
    reg = np.where(np.arange(p) == p - 1, 1e-9 * np.maximum(A[:, -1:, -1], 1.0), ridge)  # (N, p)
    A = A + reg[:, :, None] * np.eye(p)
    w = np.linalg.pinv(A, rcond=1e-10, hermitian=True) @ b
    nodes = np.flatnonzero(constant.any(axis=1))
    if nodes.size:
        # Constant features' rows and columns replaced by the node's count on the diagonal:
        # the others' system is as without them, and their weight is set to 0 exactly.
        keep = np.c_[~constant[nodes], np.ones(nodes.size, bool)]  # (R, p), intercept kept
        block = keep[:, :, None] & keep[:, None, :]
        diagonal = np.eye(p, dtype=bool) * np.maximum(count[nodes], 1.0)[:, None, None]
        reduced = np.where(block, A[nodes], diagonal)
        w_reduced = np.linalg.pinv(reduced, rcond=1e-10, hermitian=True) @ np.where(
            keep[:, :, None], b[nodes], 0.0)
        w[nodes] = np.where(keep[:, :, None], w_reduced, 0.0)
    return w
