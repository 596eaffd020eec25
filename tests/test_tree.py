"""FlatTree: import from scikit-learn and linear-tree, padding, save/load."""

import json
import zipfile

import jax
import numpy as np
import pytest
from sklearn.linear_model import LinearRegression, Ridge
from sklearn.tree import DecisionTreeRegressor

from lmtcfe_jax import FlatTree, FlatTreeFormatError

lineartree = pytest.importorskip("lineartree")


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
