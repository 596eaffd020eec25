"""LinearModelTreeRegressor: recovery of known trees, export, feature groups, bad input."""

import numpy as np
import pytest
from sklearn.exceptions import NotFittedError
from sklearn.utils.estimator_checks import parametrize_with_checks

from lmtcfe_jax.fit import LinearModelTreeRegressor


def _piecewise(X, t0=0.5, t1=0.3):
    """Three linear pieces, two outputs: split x0 <= t0, then (right) x1 <= t1."""
    x0, x1, x2 = X[:, 0], X[:, 1], X[:, 2]
    a = 8.0 + 2.0 * x0 - x1 + 0.5 * x2  # far from b and c: the greedy root split is x0
    b = -3.0 + 4.0 * x1 + x2
    c = 2.0 - x0 + 3.0 * x2
    y0 = np.where(x0 <= t0, a, np.where(x1 <= t1, b, c))
    y1 = np.where(x0 <= t0, -a, np.where(x1 <= t1, 2 * b, 0.5 * c))
    return np.stack([y0, y1], axis=1)


@pytest.fixture(scope="module")
def piecewise_data():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, size=(4000, 3)).astype(np.float32).astype(np.float64)
    return X, _piecewise(X)


def test_recovers_splits_at_candidate_thresholds(piecewise_data):
    X, _ = piecewise_data
    # True thresholds that are candidates (the 16th and 10th of 32 quantile cuts):
    # the tree is exact, with the true leaf count, and stops there.
    t0 = np.quantile(X[:, 0], 16 / 33, method="inverted_cdf")
    t1 = np.quantile(X[:, 1], 10 / 33, method="inverted_cdf")
    Y = _piecewise(X, t0, t1)
    model = LinearModelTreeRegressor(max_leaves=10, n_thresholds=32).fit(X, Y)
    assert model.n_leaves_ == 3
    root, right = 0, model.children_right_[0]
    # Exact: thresholds are data values, picked by the same np.quantile call as t0 and t1.
    assert model.feature_[root] == 0 and model.threshold_[root] == t0
    assert model.feature_[right] == 1 and model.threshold_[right] == t1
    X_test = np.random.default_rng(1).uniform(0, 1, size=(2000, 3))
    assert model.score(X_test, _piecewise(X_test, t0, t1)) > 1 - 1e-9


def test_recovers_splits_between_candidates_within_a_bin(piecewise_data):
    X, Y = piecewise_data  # thresholds 0.5 and 0.3 fall between candidate cuts
    model = LinearModelTreeRegressor(max_leaves=3, n_thresholds=32).fit(X, Y)
    bin_width = 1.0 / 33 + 0.01  # quantile spacing of uniform data, plus sampling noise
    root, right = 0, model.children_right_[0]
    assert model.feature_[root] == 0 and abs(model.threshold_[root] - 0.5) < bin_width
    assert model.feature_[right] == 1 and abs(model.threshold_[right] - 0.3) < bin_width
    X_test = np.random.default_rng(1).uniform(0, 1, size=(2000, 3))
    assert model.score(X_test, _piecewise(X_test)) > 0.95  # samples between cut and truth miss


def test_single_output_is_one_dimensional(piecewise_data):
    X, Y = piecewise_data
    model = LinearModelTreeRegressor(max_leaves=4).fit(X, Y[:, 0])
    assert model.predict(X).shape == (len(X),)
    assert model.n_outputs_ == 1


def test_predict_equals_exported_flat_tree(piecewise_data):
    X, _ = piecewise_data
    Y = np.stack([np.sin(3 * X[:, 0]) * X[:, 1], np.cos(2 * X[:, 2]) + X[:, 0] ** 2], axis=1)
    model = LinearModelTreeRegressor(max_leaves=25, n_thresholds=16).fit(X, Y)
    tree = model.to_flat_tree()
    assert int(tree.leaf_mask.sum()) == model.n_leaves_ == 25
    X_test = np.random.default_rng(2).uniform(-0.1, 1.1, size=(3000, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(tree.predict(X_test)), model.predict(X_test), atol=2e-5)
    leaf_nodes = np.asarray(tree.leaf_node)[np.asarray(tree.apply(X_test))]
    np.testing.assert_array_equal(leaf_nodes, model.apply(X_test))
    np.testing.assert_allclose(np.asarray(tree.data_lower), X.min(axis=0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(tree.output_scale), Y.std(axis=0), rtol=1e-5)


def test_growth_limits_are_honoured():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, size=(3000, 2))
    y = np.sin(4 * X[:, 0]) + np.cos(3 * X[:, 1])
    model = LinearModelTreeRegressor(max_leaves=50, max_depth=3, min_samples_leaf=40).fit(X, y)
    assert model.n_leaves_ <= 8 and model.depth_ <= 3
    leaves = model.children_left_ == -1
    assert model.node_samples_[leaves].min() >= 40
    assert model.node_samples_[leaves].sum() == len(X)
    assert LinearModelTreeRegressor(max_leaves=7).fit(X, y).n_leaves_ == 7


def test_feature_groups_are_split_in_order():
    # y steps by 10 at x1 = 0.5 and by 3 at x0 = 0.5; x2 (in no group) steps too.
    rng = np.random.default_rng(4)
    X = rng.uniform(0, 1, size=(4000, 3))
    y = 10.0 * (X[:, 1] > 0.5) + 3.0 * (X[:, 0] > 0.5) + 5.0 * (X[:, 2] > 0.5)
    free = LinearModelTreeRegressor(max_leaves=8, linear_features=[0]).fit(X, y)
    assert free.feature_[0] == 1  # without groups, the largest step first
    model = LinearModelTreeRegressor(max_leaves=8, linear_features=[0],
                                     feature_groups=[[0], [1]]).fit(X, y)
    assert model.feature_[0] == 0  # group 0 removes > 1% of the error: it goes first
    for child in (model.children_left_[0], model.children_right_[0]):
        assert model.feature_[child] == 1  # x0 no longer gains: the next group
    assert 2 not in set(model.feature_[model.children_left_ != -1])  # never an ungrouped one


def test_split_and_linear_feature_subsets():
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, size=(2000, 3))
    y = np.abs(X[:, 0]) + 2 * X[:, 2]
    model = LinearModelTreeRegressor(max_leaves=6, split_features=[0], linear_features=[0, 2]).fit(X, y)
    assert set(model.feature_[model.children_left_ != -1]) == {0}
    assert np.all(model.coef_[:, :, 1] == 0)  # exact: no column for a non-linear feature
    assert model.score(X, y) > 0.99


def test_output_weights_change_what_is_split():
    rng = np.random.default_rng(6)
    X = rng.uniform(0, 1, size=(2000, 2))
    Y = np.stack([X[:, 0] > 0.5, X[:, 1] > 0.5], axis=1).astype(float)
    for weights, feature in (([1.0, 0.01], 0), ([0.01, 1.0], 1)):
        model = LinearModelTreeRegressor(max_leaves=2, output_weights=weights).fit(X, Y)
        assert model.feature_[0] == feature


def _reference_tree(X, Y, max_leaves, n_thresholds, min_leaf, ridge):
    """Best-first growth one split at a time with float64 numpy solves: per node, the
    (feature, threshold) of largest decrease of the ridge objective, as the fit defines it."""
    import heapq
    from lmtcfe_jax.fit import _quantile_cuts
    Z = np.c_[(X - X.mean(0)) / X.std(0), np.ones(len(X))]
    Ys = (Y - Y.mean(0)) / Y.std(0)
    cuts = _quantile_cuts(X, n_thresholds)

    def objective(rows):
        z, y = Z[rows], Ys[rows]
        reg = np.r_[np.full(Z.shape[1] - 1, ridge), 1e-9 * max(len(rows), 1)]
        b = z.T @ y
        return (y ** 2).sum() - (b * np.linalg.solve(z.T @ z + np.diag(reg), b)).sum()

    def best(rows):
        out = (-np.inf, None, None)
        for f in range(X.shape[1]):
            for t in cuts[f][np.isfinite(cuts[f])]:
                go = X[rows, f] <= t
                if go.sum() >= min_leaf and (~go).sum() >= min_leaf:
                    gain = objective(rows) - objective(rows[go]) - objective(rows[~go])
                    if gain > out[0]:
                        out = (gain, f, t)
        return out

    nodes, heap = [np.arange(len(X))], []
    feature, threshold = [-2], [-2.0]
    gain, f, t = best(nodes[0])
    heapq.heappush(heap, (-gain, 0, f, t))
    leaves = 1
    while heap and leaves < max_leaves:
        _, node, f, t = heapq.heappop(heap)
        feature[node], threshold[node] = f, t
        rows = nodes[node]
        for child in (rows[X[rows, f] <= t], rows[X[rows, f] > t]):
            nodes.append(child)
            feature.append(-2), threshold.append(-2.0)
            if len(child) >= 2 * min_leaf:
                gain, cf, ct = best(child)
                if np.isfinite(gain) and gain > 0:
                    heapq.heappush(heap, (-gain, len(nodes) - 1, cf, ct))
        leaves += 1
    return np.array(feature), np.array(threshold)


def test_matches_one_split_at_a_time_float64_reference():
    # Several leaves' children are computed per call, speculatively; the tree must be the
    # one that splitting the best leaf one at a time gives.
    rng = np.random.default_rng(8)
    X = rng.uniform(-1, 1, size=(1500, 3))
    Y = np.stack([np.sin(3 * X[:, 0]) + X[:, 1] * X[:, 2], np.abs(X[:, 1]) - X[:, 0] ** 2], axis=1)
    Y += 0.01 * rng.normal(size=Y.shape)
    model = LinearModelTreeRegressor(max_leaves=23, n_thresholds=12, min_samples_leaf=15).fit(X, Y)
    feature, threshold = _reference_tree(X, Y, 23, 12, 15, 1e-6)
    np.testing.assert_array_equal(model.feature_, feature)
    np.testing.assert_array_equal(model.threshold_, threshold)


def test_collinear_and_constant_features_without_ridge():
    rng = np.random.default_rng(9)
    x = rng.uniform(-1, 1, size=(2000, 2))
    X = np.c_[x, 2 * x[:, 0] - x[:, 1], np.full(len(x), 3.0)]  # collinear, constant columns
    t = np.quantile(x[:, 0], 16 / 33, method="inverted_cdf")  # a candidate threshold
    y = np.where(x[:, 0] <= t, 1 + x[:, 1], 4 - 2 * x[:, 0])
    model = LinearModelTreeRegressor(max_leaves=2, ridge=0.0, n_thresholds=32).fit(X, y)
    assert model.feature_[0] == 0 and model.threshold_[0] == t
    # Exactly 0 by construction: a feature constant in a leaf is left out of its solve.
    assert np.isfinite(model.coef_).all() and np.all(model.coef_[:, :, 3] == 0)
    assert np.abs(model.coef_).max() < 10  # the minimum-norm solution, not a blow-up
    assert model.score(X, y) > 1 - 1e-9


@pytest.mark.parametrize("ridge", [0.0, 1e-6, 1e-2])
def test_feature_constant_in_one_leaf_gets_no_coefficient_there(ridge):
    # x2 is constant where x0 <= t (and varies elsewhere): with the intercept it cannot be
    # told apart in that leaf, so its coefficient there is 0 (not a share of the intercept
    # that would tilt the leaf's model away from the data).
    rng = np.random.default_rng(10)
    X = rng.uniform(-1, 1, size=(3000, 3))
    t = np.quantile(X[:, 0], 16 / 33, method="inverted_cdf")
    X[:, 2] = np.where(X[:, 0] <= t, 0.7, X[:, 2])
    y = np.where(X[:, 0] <= t, 5 + X[:, 1], -1 + 2 * X[:, 2] - X[:, 0])
    model = LinearModelTreeRegressor(max_leaves=2, ridge=ridge, n_thresholds=32).fit(X, y)
    assert model.feature_[0] == 0 and model.threshold_[0] == t
    left, right = model.children_left_[0], model.children_right_[0]
    assert model.coef_[left, 0, 2] == 0.0  # exactly, by construction
    np.testing.assert_allclose(model.coef_[left, 0, :2], [0.0, 1.0], atol=1e-3)
    np.testing.assert_allclose(model.intercept_[left], [5.0], atol=1e-3)
    np.testing.assert_allclose(model.coef_[right, 0], [-1.0, 0.0, 2.0], atol=1e-3)


def test_exported_support_is_the_training_data_in_each_leaf(piecewise_data):
    X, Y = piecewise_data  # float32 values: the FlatTree routes them as the fit did
    model = LinearModelTreeRegressor(max_leaves=12, n_thresholds=16).fit(X, Y)
    tree = model.to_flat_tree()
    X32 = X.astype(np.float32)
    leaf = np.asarray(tree.apply(X32))
    count = np.bincount(leaf, minlength=tree.num_leaves)
    np.testing.assert_array_equal(np.asarray(tree.support_count), count)
    np.testing.assert_array_equal(count, model.node_samples_[np.asarray(tree.leaf_node)])
    for i in range(tree.num_leaves):  # exact: a min and max of the same float32 values
        np.testing.assert_array_equal(np.asarray(tree.support_lower)[i], X32[leaf == i].min(axis=0))
        np.testing.assert_array_equal(np.asarray(tree.support_upper)[i], X32[leaf == i].max(axis=0))
    branch = model.children_left_ != -1
    assert np.all(model.support_count_[branch] == 0) and np.all(model.support_lower_[branch] == np.inf)


@pytest.mark.parametrize("bad, match", [
    ("nan_x", "NaN"), ("nan_y", "NaN"), ("lengths", "inconsistent numbers of samples"),
    ("few", "fewer than min_samples_leaf=50"), ("weights", "output_weights must be 2 positive"),
    ("groups", r"feature_groups\[1\] must be distinct feature indices in 0..2"),
    ("leaves", "max_leaves must be an integer >= 1"),
])
def test_bad_input_gives_clear_error(bad, match):
    rng = np.random.default_rng(7)
    X, Y = rng.normal(size=(100, 3)), rng.normal(size=(100, 2))
    params = {}
    if bad == "nan_x":
        X[3, 1] = np.nan
    elif bad == "nan_y":
        Y[5, 0] = np.nan
    elif bad == "lengths":
        Y = Y[:-1]
    elif bad == "few":
        X, Y, params = X[:40], Y[:40], {"min_samples_leaf": 50}
    elif bad == "weights":
        params = {"output_weights": [1.0, -1.0]}
    elif bad == "groups":
        params = {"feature_groups": [[0], [1, 5]]}
    elif bad == "leaves":
        params = {"max_leaves": 0}
    with pytest.raises(ValueError, match=match):
        LinearModelTreeRegressor(**params).fit(X, Y)


def test_unfitted_predict_raises():
    with pytest.raises(NotFittedError):
        LinearModelTreeRegressor().predict(np.zeros((2, 3)))


@parametrize_with_checks([LinearModelTreeRegressor()])
def test_sklearn_estimator_checks(estimator, check):
    # check_regressor_data_not_an_array skips itself where pandas is not installed.
    check(estimator)
