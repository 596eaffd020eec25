"""FlatTree: import from scikit-learn and linear-tree, padding, save/load, validation, the
leaves' data support. (Hostile files: test_tree_files.py.)"""

import json
import warnings
import zipfile

import jax
import numpy as np
import pytest
from sklearn.linear_model import LinearRegression, Ridge
from sklearn.tree import DecisionTreeRegressor

from lmtcfe_jax import FlatTree, FlatTreeFormatError, policies
from lmtcfe_jax.tree import FlatTreeFormatWarning, leaf_support


def _lineartree():
    """The linear-tree package, or skip (only the linear-tree tests need it)."""
    return pytest.importorskip(
        "lineartree", reason="linear-tree is not installed: it needs scikit-learn < 1.6 ([test] "
        "brings both on Python 3.11, [peers] on any Python)")


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (4000, 3))
    Y = np.c_[np.sin(X[:, 0]) + X[:, 1] ** 2, X[:, 0] * X[:, 2], np.cos(X[:, 1])]
    probe = rng.uniform(-2.5, 2.5, (5000, 3)).astype(np.float32)
    return X, Y, probe


def test_from_sklearn_matches_predict_and_apply(data):
    X, Y, probe = data
    model = DecisionTreeRegressor(max_leaf_nodes=150, random_state=0).fit(X, Y)
    tree = FlatTree.from_sklearn(model, X)
    assert tree.num_leaves == 150 and tree.num_outputs == 3 and tree.num_features == 3
    np.testing.assert_allclose(np.asarray(tree.predict(probe)), model.predict(probe), atol=1e-5)
    leaf = np.asarray(tree.apply(probe))
    np.testing.assert_array_equal(np.asarray(tree.leaf_node)[leaf], model.apply(probe))
    np.testing.assert_allclose(np.asarray(tree.data_lower), X.min(0), rtol=1e-6)


def test_thresholds_keep_the_float32_split_exact():
    X = np.array([[0.0], [1.0]])
    model = DecisionTreeRegressor(max_depth=1).fit(X, [0.0, 1.0])
    tree = FlatTree.from_sklearn(model, X)
    t = np.float32(model.tree_.threshold[0])
    around = np.array([[np.nextafter(t, -1)], [t], [np.nextafter(t, 2)]], np.float32)
    np.testing.assert_array_equal(np.asarray(tree.leaf_node)[np.asarray(tree.apply(around))],
                                  model.apply(around))


@pytest.mark.parametrize("estimator", [LinearRegression(), Ridge(alpha=1e-3)])
@pytest.mark.parametrize("outputs", [1, 3])
def test_from_linear_tree_matches_predict_and_apply(data, estimator, outputs):
    lineartree = _lineartree()
    X, Y, probe = data
    y = Y[:, 0] if outputs == 1 else Y
    model = lineartree.LinearTreeRegressor(estimator, max_depth=5, min_samples_leaf=40).fit(X, y)
    tree = FlatTree.from_linear_tree(model, X)
    assert tree.num_leaves == len(model._leaves)
    expected = model.predict(probe).reshape(len(probe), outputs)
    np.testing.assert_allclose(np.asarray(tree.predict(probe)), expected, atol=1e-5, rtol=1e-5)
    # Same partition: two probes share our leaf iff they share linear-tree's leaf.
    ours, theirs = np.asarray(tree.apply(probe)), model.apply(probe)
    pairs = set(zip(ours.tolist(), theirs.tolist()))
    assert len(pairs) == len(set(ours.tolist())) == len(set(theirs.tolist()))


def test_leaf_boxes_contain_exactly_their_points(data):
    X, Y, probe = data
    tree = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=40).fit(X, Y), X)
    leaf = np.asarray(tree.apply(probe))
    lower, upper = np.asarray(tree.leaf_lower), np.asarray(tree.leaf_upper)
    inside = np.all((probe[:, None, :] > lower[None]) & (probe[:, None, :] <= upper[None]), axis=2)
    assert np.all(inside.sum(1) == 1)
    np.testing.assert_array_equal(inside.argmax(1), leaf)


def test_padding_keeps_predictions_and_shares_a_compiled_program(data):
    X, Y, probe = data
    small = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=10).fit(X, Y), X)
    large = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=30).fit(X, Y), X)
    N, L, D = large.num_nodes, large.num_leaves, max(small.max_depth, large.max_depth)
    a, b = small.pad(N, L, D), large.pad(N, L, D)
    np.testing.assert_allclose(np.asarray(a.predict(probe)), np.asarray(small.predict(probe)))
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    traces = []
    predict = jax.jit(lambda t, x: (traces.append(1), t.predict(x))[1])
    predict(a, probe), predict(b, probe)
    assert len(traces) == 1
    with pytest.raises(ValueError, match="cannot pad"):
        large.pad(N - 1, L)


def test_save_load_round_trip(tmp_path, data):
    X, Y, probe = data
    tree = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=20).fit(X, Y), X)
    path = tmp_path / "tree.npz"
    tree.save(path, metadata={"feature_names": ["a", "b", "c"]})
    loaded = FlatTree.load(path)
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert loaded.max_depth == tree.max_depth
    assert int(loaded.support_count.sum()) == len(X)  # the support is saved too
    assert FlatTree.load_metadata(path) == {"feature_names": ["a", "b", "c"]}


def test_corrupt_truncated_and_foreign_files_give_clear_errors(tmp_path, data):
    X, Y, _ = data
    tree = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=8).fit(X, Y), X)
    good = tmp_path / "good.npz"
    tree.save(good)
    raw = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FlatTreeFormatError, match="not a readable FlatTree"):
        FlatTree.load(truncated)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(FlatTreeFormatError):
        FlatTree.load(garbage)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    with pytest.raises(FlatTreeFormatError, match="not a FlatTree file"):
        FlatTree.load(foreign)
    # Same file with another format version.
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(99)
    future = tmp_path / "future.npz"
    np.savez(future, **arrays)
    with pytest.raises(FlatTreeFormatError, match="version 99"):
        FlatTree.load(future)
    arrays["format_version"] = np.array(1)
    arrays["coef"] = arrays["coef"][:-1]
    wrong_shape = tmp_path / "wrong_shape.npz"
    np.savez(wrong_shape, **arrays)
    with pytest.raises(FlatTreeFormatError, match="coef"):
        FlatTree.load(wrong_shape)


def test_pickled_payload_is_refused(tmp_path):
    path = tmp_path / "pickled.npz"
    with zipfile.ZipFile(path, "w") as zf:  # an object array needs pickle to load
        import io
        buf = io.BytesIO()
        np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
        zf.writestr("coef.npy", buf.getvalue())
        buf = io.BytesIO()
        np.save(buf, np.array("lmtcfe_jax.FlatTree"))
        zf.writestr("format_name.npy", buf.getvalue())
    with pytest.raises(FlatTreeFormatError):
        FlatTree.load(path)


def test_bad_construction_inputs_are_named():
    with pytest.raises(TypeError, match="DecisionTreeRegressor"):
        FlatTree.from_sklearn(object(), np.zeros((2, 2)))
    model = DecisionTreeRegressor(max_depth=1).fit([[0.0], [1.0]], [0.0, 1.0])
    with pytest.raises(ValueError, match=r"shape \(samples, 1\)"):
        FlatTree.from_sklearn(model, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        FlatTree.from_sklearn(model, np.array([[np.nan]]))
    with pytest.raises(ValueError, match="feature_scale"):
        FlatTree.from_sklearn(model, np.array([[0.0], [1.0]]), feature_scale=[0.0])


# ---------------------------------------------------------------- data support
def _support_of(tree, X):
    """Per-leaf min, max and count of X as the tree routes it (the reference)."""
    X = np.asarray(X, np.float32)
    leaf = np.asarray(tree.apply(X))
    L, m = tree.num_leaves, tree.num_features
    lower, upper = np.full((L, m), np.inf, np.float32), np.full((L, m), -np.inf, np.float32)
    for i in np.unique(leaf):
        lower[i], upper[i] = X[leaf == i].min(axis=0), X[leaf == i].max(axis=0)
    return lower, upper, np.bincount(leaf, minlength=L)


def _assert_support(tree, X):
    lower, upper, count = _support_of(tree, X)
    # Exact: the support is a min and max of the same float32 values, and the counts integers.
    np.testing.assert_array_equal(np.asarray(tree.support_lower), lower)
    np.testing.assert_array_equal(np.asarray(tree.support_upper), upper)
    np.testing.assert_array_equal(np.asarray(tree.support_count), count)
    assert tree.support_lower.dtype == np.float32 and tree.support_count.dtype == np.int32


def test_support_from_sklearn_is_the_data_in_each_leaf(data):
    X, Y, _ = data
    model = DecisionTreeRegressor(max_leaf_nodes=60, min_samples_leaf=3, random_state=0).fit(X, Y)
    tree = FlatTree.from_sklearn(model, X)
    _assert_support(tree, X)
    # scikit-learn routes the same float32 samples: its leaf sample counts agree.
    np.testing.assert_array_equal(np.asarray(tree.support_count),
                                  model.tree_.n_node_samples[np.asarray(tree.leaf_node)])
    inside = (np.asarray(tree.leaf_lower) < np.asarray(tree.support_lower)) & (
        np.asarray(tree.support_upper) <= np.asarray(tree.leaf_upper))
    assert inside.all()  # strictly above the exclusive lower bound: a sample on it goes left


def test_support_from_linear_tree_is_the_data_in_each_leaf(data):
    lineartree = _lineartree()
    X, Y, _ = data
    model = lineartree.LinearTreeRegressor(LinearRegression(), max_depth=4, min_samples_leaf=40).fit(X, Y)
    _assert_support(FlatTree.from_linear_tree(model, X), X)


def test_support_of_samples_on_a_threshold_and_of_empty_leaves():
    # Samples exactly on the split go left; a leaf that X does not reach has an empty support.
    children_left, children_right = [1, -1, 3, -1, -1], [2, -1, 4, -1, -1]
    feature, threshold = [0, -2, 0, -2, -2], [0.5, -2, 2.0, -2, -2]
    X = np.array([[0.5, 1.0], [0.25, -1.0], [1.5, 3.0], [0.75, 2.0]])
    lower, upper, count = leaf_support(children_left, children_right, feature, threshold, X)
    np.testing.assert_array_equal(count, [0, 2, 0, 2, 0])
    np.testing.assert_array_equal(lower[1], [0.25, -1.0])
    np.testing.assert_array_equal(upper[1], [0.5, 1.0])
    np.testing.assert_array_equal(lower[3], [0.75, 2.0])
    assert np.all(lower[4] == np.inf) and np.all(upper[4] == -np.inf)
    tree = FlatTree.from_arrays(
        children_left=children_left, children_right=children_right, feature=feature,
        threshold=threshold, leaf_coef=np.zeros((5, 1, 2)), leaf_intercept=np.zeros((5, 1)),
        data_lower=X.min(0), data_upper=X.max(0), support_lower=lower, support_upper=upper,
        support_count=count)
    np.testing.assert_array_equal(np.asarray(tree.support_count), [2, 2, 0])
    _assert_support(tree, X)


def test_support_without_samples_is_the_leaf_box_within_the_data():
    tree = FlatTree.from_arrays(
        children_left=[1, -1, -1], children_right=[2, -1, -1], feature=[1, -2, -2],
        threshold=[0.5, -2, -2], leaf_coef=np.zeros((3, 1, 2)), leaf_intercept=np.zeros((3, 1)),
        data_lower=[0.0, 0.0], data_upper=[1.0, 2.0])
    np.testing.assert_array_equal(np.asarray(tree.support_lower), [[0.0, 0.0], [0.0, 0.5]])
    np.testing.assert_array_equal(np.asarray(tree.support_upper), [[1.0, 0.5], [1.0, 2.0]])
    np.testing.assert_array_equal(np.asarray(tree.support_count), [-1, -1])


def test_support_arguments_are_checked():
    nodes = dict(children_left=[1, -1, -1], children_right=[2, -1, -1], feature=[0, -2, -2],
                 threshold=[0.5, -2, -2], leaf_coef=np.zeros((3, 1, 1)),
                 leaf_intercept=np.zeros((3, 1)), data_lower=[0.0], data_upper=[1.0])
    with pytest.raises(ValueError, match="together"):
        FlatTree.from_arrays(**nodes, support_lower=np.zeros((3, 1)))
    good = leaf_support(*(nodes[k] for k in ("children_left", "children_right", "feature", "threshold")),
                        X=np.array([[0.25], [1.0]]))
    lower, upper, count = (a.copy() for a in good)
    lower[2] = 0.25  # right leaf: x > 0.5
    with pytest.raises(FlatTreeFormatError, match="array support_lower: leaf 1"):
        FlatTree.from_arrays(**nodes, support_lower=lower, support_upper=upper, support_count=count)
    with pytest.raises(FlatTreeFormatError, match=r"array support_lower: leaf 0 \(count 0\)"):
        FlatTree.from_arrays(**nodes, support_lower=good[0], support_upper=good[1],
                             support_count=np.array([0, 0, 1]))  # samples in leaf 0, count 0
    with pytest.raises(FlatTreeFormatError, match=r"array support_count: leaf 1 \(count 3\)"):
        FlatTree.from_arrays(**nodes, support_lower=np.full((3, 1), np.inf),
                             support_upper=np.full((3, 1), -np.inf),
                             support_count=np.array([0, 0, 3]))  # 3 samples, empty support
    with pytest.raises(ValueError, match="support_count of shape"):
        FlatTree.from_arrays(**nodes, support_lower=good[0], support_upper=good[1],
                             support_count=np.zeros(2, int))


def test_padding_leaves_have_an_empty_support(data):
    X, Y, probe = data
    tree = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=12).fit(X, Y), X)
    padded = tree.pad(tree.num_nodes + 7, tree.num_leaves + 4, tree.max_depth + 3).validate()
    L = tree.num_leaves
    assert np.all(np.asarray(padded.support_lower)[L:] == np.inf)
    assert np.all(np.asarray(padded.support_upper)[L:] == -np.inf)
    np.testing.assert_array_equal(np.asarray(padded.support_count)[L:], 0)
    np.testing.assert_array_equal(np.asarray(padded.support_count)[:L], np.asarray(tree.support_count))
    np.testing.assert_array_equal(np.asarray(padded.apply(probe)), np.asarray(tree.apply(probe)))


def test_padded_tree_round_trips(tmp_path, data):
    X, Y, _ = data
    tree = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=9).fit(X, Y), X)
    padded = tree.pad(tree.num_nodes + 3, tree.num_leaves + 2, tree.max_depth + 1)
    padded.save(tmp_path / "padded.npz")
    loaded = FlatTree.load(tmp_path / "padded.npz")
    for a, b in zip(jax.tree_util.tree_leaves(padded), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert loaded.max_depth == padded.max_depth


def _format_1_file(tree, path):
    """What format 1 wrote: the arrays without the support, version 1."""
    fields = ("feature", "threshold", "left", "right", "node_leaf", "leaf_node", "leaf_depth",
              "leaf_path", "leaf_lower", "leaf_upper", "coef", "intercept", "leaf_mask",
              "data_lower", "data_upper", "feature_scale", "output_scale")
    arrays = {k: np.asarray(getattr(tree, k)) for k in fields}
    np.savez_compressed(path, **arrays, format_name=np.array("lmtcfe_jax.FlatTree"),
                        format_version=np.array(1, np.int64), max_depth=np.array(tree.max_depth, np.int64),
                        metadata_json=np.array(json.dumps({"names": ["a", "b", "c"]})))


def test_format_1_file_loads_with_one_warning_and_an_unknown_support(tmp_path, data):
    X, Y, probe = data
    tree = FlatTree.from_sklearn(DecisionTreeRegressor(max_leaf_nodes=15).fit(X, Y), X)
    path = tmp_path / "old.npz"
    _format_1_file(tree, path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = FlatTree.load(path)
        assert FlatTree.load_metadata(path) == {"names": ["a", "b", "c"]}  # no warning
    assert [w.category for w in caught] == [FlatTreeFormatWarning]
    assert "format 1" in str(caught[0].message) and str(path) in str(caught[0].message)
    assert issubclass(FlatTreeFormatWarning, UserWarning)
    np.testing.assert_array_equal(np.asarray(loaded.support_count), -1)
    lower = np.maximum(np.asarray(tree.leaf_lower), np.asarray(tree.data_lower))
    upper = np.minimum(np.asarray(tree.leaf_upper), np.asarray(tree.data_upper))
    np.testing.assert_array_equal(np.asarray(loaded.support_lower), lower)
    np.testing.assert_array_equal(np.asarray(loaded.support_upper), upper)
    # Exact: the same arrays (bit for bit) through the same program.
    np.testing.assert_array_equal(np.asarray(loaded.predict(probe)), np.asarray(tree.predict(probe)))
    # Saved again, it is a current-format file: no warning.
    loaded.save(tmp_path / "new.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        FlatTree.load(tmp_path / "new.npz")


@pytest.mark.parametrize("name, view", [("pendulum", "xy"), ("pendulum", "theta"), ("docking", None),
                                        ("docking", "pose")])
def test_shipped_trees_are_current_format_with_their_data_support(name, view):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tree = FlatTree.load(policies.surrogate_path(name, view))
    tree.validate()
    count = np.asarray(tree.support_count)
    assert np.all(count >= 1)
    lower, upper = np.asarray(tree.support_lower), np.asarray(tree.support_upper)
    assert np.all(lower <= upper)
    # the data support lies in the leaf's box
    assert np.all(lower >= np.asarray(tree.leaf_lower)) and np.all(upper <= np.asarray(tree.leaf_upper))


# ------------------------------------------------------------------ validation
def _nodes(**changes):
    nodes = dict(children_left=[1, -1, 3, -1, -1], children_right=[2, -1, 4, -1, -1],
                 feature=[0, -2, 1, -2, -2], threshold=[0.5, -2, 0.0, -2, -2],
                 leaf_coef=np.ones((5, 1, 2)), leaf_intercept=np.zeros((5, 1)),
                 data_lower=[0.0, -1.0], data_upper=[1.0, 1.0])
    return {**nodes, **changes}


@pytest.mark.parametrize("changes, error, match", [
    ({"threshold": [np.nan, -2, 0.0, -2, -2]}, FlatTreeFormatError, "array threshold: 1 NaN"),
    ({"children_left": [1, -1, 0, -1, -1]}, ValueError, "children_left\[2\] = 0"),
    ({"children_left": [1, -1, 2, -1, -1]}, ValueError, "children_left\[2\] = 2"),
    ({"children_left": [1, -1, 7, -1, -1]}, ValueError, "children_left\[2\] = 7"),
    ({"children_right": [2, 3, 4, -1, -1]}, ValueError, "children_right\[1\] = 3"),
    ({"children_left": [1, -1, 1, -1, -1]}, ValueError, "do not form a tree.*node 1 is reached twice"),
    ({"children_right": [2, -1, 3, -1, -1]}, ValueError, "node 3 is reached twice"),
    ({"children_left": [1, -1, -1, -1, -1], "children_right": [2, -1, -1, -1, -1]}, ValueError,
     r"nodes \[3, 4\] are not reached"),
    ({"feature": [0, -2, 2, -2, -2]}, ValueError, "splits on feature 2, expected one of 0..1"),
    ({"leaf_coef": np.full((5, 1, 2), np.nan)}, ValueError, "finite"),
    ({"feature_scale": [1.0, -1.0]}, ValueError, "feature_scale"),
])
def test_from_arrays_refuses_what_is_not_a_tree(changes, error, match):
    with pytest.raises(error, match=match):
        FlatTree.from_arrays(**_nodes(**changes))


def test_from_arrays_numbers_leaves_depth_first_left_first():
    # The right subtree's nodes come first in the arrays; the numbering follows the tree.
    tree = FlatTree.from_arrays(**_nodes(children_left=[3, -1, -1, -1, 1], children_right=[4, -1, -1, -1, 2],
                                         feature=[0, -2, -2, -2, 1], threshold=[0.5, -2, -2, -2, 0.0]))
    np.testing.assert_array_equal(np.asarray(tree.leaf_node), [3, 1, 2])
    np.testing.assert_array_equal(np.asarray(tree.leaf_path), [[0, 3, -1], [0, 4, 1], [0, 4, 2]])
    np.testing.assert_array_equal(np.asarray(tree.node_leaf), [-1, 1, 2, 0, -1])
    np.testing.assert_array_equal(np.asarray(tree.leaf_depth), [1, 2, 2])
    assert tree.max_depth == 2


@pytest.mark.parametrize("field, value, match", [
    ("node_leaf", lambda t: t.node_leaf.at[1].set(9), "array node_leaf: node_leaf\[1\] = 9"),
    ("feature", lambda t: t.feature.at[0].set(5), "array feature: feature\[0\] = 5"),
    ("leaf_lower", lambda t: t.leaf_lower.at[0, 0].set(-1.0), "array leaf_lower"),
    ("left", lambda t: t.left.at[2].set(0), "array left: node 0 is reached twice"),
    ("leaf_mask", lambda t: t.leaf_mask.at[2].set(False), "array leaf_mask"),
    ("threshold", lambda t: t.threshold.astype(np.float16), "array threshold: dtype float16"),
    ("support_count", lambda t: t.support_count.at[0].set(-3), "array support_count"),
])
def test_validate_names_the_array(field, value, match):
    tree = FlatTree.from_arrays(**_nodes()).validate()
    with pytest.raises(FlatTreeFormatError, match=match):
        tree.replace(**{field: value(tree)}).validate()


def test_max_depth_too_small_is_refused():
    tree = FlatTree.from_arrays(**_nodes())
    shallow = tree.replace(max_depth=1, leaf_path=tree.leaf_path[:, :2])
    with pytest.raises(FlatTreeFormatError, match="array max_depth: 1 is too small"):
        shallow.validate()
