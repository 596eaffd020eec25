"""explain(): argument checking, use inside a user's jit, black-box verification, CLI."""


import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax import COMPILER_OPTIONS, Status, explain
from lmtcfe_jax.synthetic import fit_tree, make_function

M, N = 3, 2


@pytest.fixture(scope="module")
def setup():
    f = make_function(M, N, seed=3)
    tree = fit_tree(f, M, 24, num_samples=4000, seed=3)
    states = np.random.default_rng(0).uniform(-1, 1, (16, M)).astype(np.float32)
    return f, tree, states


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(mode="sideways"), ValueError, "unknown mode 'sideways'"),
    (dict(ordering="random"), ValueError, "unknown ordering"),
    (dict(mode="target"), ValueError, "target mode needs a target"),
    (dict(mode="target", target=[1.0, 2.0, 3.0]), ValueError, r"target of shape \(2,\) or \(16, 2\)"),
    (dict(target=[1.0, 2.0]), ValueError, "only used in target mode"),
    (dict(candidates=0), ValueError, "candidates"),
    (dict(candidates="some"), ValueError, "candidates"),
    (dict(num_explanations=0), ValueError, "num_explanations"),
    (dict(num_explanations=5, candidates=3), ValueError, "num_explanations"),
    (dict(alpha=-1.0), ValueError, "alpha"),
    (dict(input_bounds=([1, 1, 1], [0, 0, 0])), ValueError, "lower exceeds upper at index"),
    (dict(input_bounds=([0, 0], [1, 1])), ValueError, r"input_bounds lower and upper of shape \(3,\)"),
    (dict(input_bounds=([-np.inf] * 3, [np.inf] * 3)), ValueError, "finite input_bounds"),
    (dict(output_bounds=([0.0, 0.0], [-1.0, 1.0])), ValueError, "output_bounds: lower exceeds upper"),
    (dict(immutable=[5]), ValueError, "immutable feature indices in 0..2"),
    (dict(feature_scale=[1.0, 0.0, 1.0]), ValueError, "feature_scale to be positive"),
    (dict(black_box="policy"), TypeError, "black_box to be a callable"),
    (dict(black_box=lambda x: x[:, :1] * jnp.ones((1, 3))), ValueError, r"black_box to map"),
    (dict(correction_rounds=2), ValueError, "correction_rounds corrects the surrogate with the black box"),
    (dict(correction_rounds=-1, black_box=lambda x: x[:, :2]), ValueError, "correction_rounds to be an int"),
    (dict(target_rounds=2.5), ValueError, "target_rounds to be an int"),
    (dict(state_chunk=0), ValueError, "state_chunk to be 'auto' or an int"),
    (dict(leaf_chunk="many"), ValueError, "leaf_chunk to be 'auto' or an int"),
    (dict(target_rounds=2, black_box=lambda x: x[:, :2]), ValueError, "target_rounds moves counterfactuals"),
    (dict(target_rounds=2, mode="target", target=[0.0, 0.0]), ValueError, "target_rounds moves counterfactuals"),
])
def test_malformed_calls_name_the_problem(setup, kwargs, error, match):
    _, tree, states = setup
    with pytest.raises(error, match=match):
        explain(tree, states, **kwargs)


def test_malformed_states(setup):
    _, tree, states = setup
    with pytest.raises(ValueError, match=r"states of shape \(B, 3\), got \(16, 4\)"):
        explain(tree, np.zeros((16, 4)))
    with pytest.raises(ValueError, match=r"states of shape \(B, 3\), got \(3,\)"):
        explain(tree, states[0])
    with pytest.raises(TypeError, match="numeric array"):
        explain(tree, np.array([["a", "b", "c"]]))
    with pytest.raises(ValueError, match="empty batch"):
        explain(tree, np.zeros((0, 3)))
    with pytest.raises(TypeError, match="FlatTree"):
        explain("tree", states)


@pytest.mark.parametrize("compiler_options", [None, COMPILER_OPTIONS], ids=["plain jit", "the library's options"])
def test_inside_a_users_jit_equals_eager(setup, compiler_options):
    f, tree, states = setup

    @functools.partial(jax.jit, compiler_options=compiler_options)
    def evaluation_step(tree, states, target):
        result = explain(tree, states, mode="target", target=target, black_box=f, num_explanations=2)
        return result.objective, result.x_cf, result.status

    target = jnp.asarray([0.3, -0.2])
    j_jit, x_jit, s_jit = evaluation_step(tree, jnp.asarray(states), target)
    eager = explain(tree, states, mode="target", target=target, black_box=f, num_explanations=2)
    np.testing.assert_array_equal(np.asarray(s_jit), np.asarray(eager.status))
    np.testing.assert_allclose(np.asarray(j_jit), np.asarray(eager.objective), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(x_jit), np.asarray(eager.x_cf), rtol=1e-6)


def test_black_box_verification(setup):
    f, tree, states = setup
    target = np.asarray(f(states[:1]))[0] + 0.1
    result = explain(tree, states, mode="target", target=target, black_box=f, target_tolerance=0.05)
    valid = np.asarray(result.valid[:, 0])
    assert valid.all()
    y_bb = np.asarray(f(np.asarray(result.x_cf[:, 0])))
    np.testing.assert_allclose(np.asarray(result.y_cf_black_box[:, 0]), y_bb, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(result.fidelity_gap[:, 0]),
                               np.abs(np.asarray(result.y_cf_tree[:, 0]) - y_bb), rtol=1e-4, atol=1e-5)
    scale = np.asarray(tree.output_scale)
    expected_met = np.all(np.abs(y_bb - target) <= 0.05 * scale, axis=1)
    np.testing.assert_array_equal(np.asarray(result.target_met[:, 0]), expected_met)
    np.testing.assert_allclose(np.asarray(result.reference_output), np.asarray(f(states)), rtol=1e-4, atol=1e-5)


def test_contrast_reference_is_the_black_box(setup):
    f, tree, states = setup
    result = explain(tree, states, black_box=f)
    np.testing.assert_allclose(np.asarray(result.reference_output), np.asarray(f(states)), rtol=1e-4, atol=1e-5)
    assert result.target_met is None and result.target is None
    ok = np.asarray(result.status) == Status.OK
    assert np.all(np.asarray(result.changed[ok, 0]).any(axis=1))


def _black_box_objective(tree, states, target, x_cf, y, beta=1.0):
    w, v = 1 / np.asarray(tree.feature_scale), 1 / np.asarray(tree.output_scale) ** 2
    return np.sum(w * np.abs(x_cf - states), -1) + beta * np.sum(v * (y - target) ** 2, -1)


def test_black_box_objective_is_the_objective_at_the_black_box(setup):
    f, tree, states = setup
    target = np.asarray(f(states)) + 0.2
    result = explain(tree, states, mode="target", target=target, black_box=f)
    x_cf = np.asarray(result.x_cf[:, 0])
    expected = _black_box_objective(tree, states, target, x_cf, np.asarray(f(x_cf)))
    np.testing.assert_allclose(np.asarray(result.objective_black_box[:, 0]), expected, rtol=1e-4, atol=1e-6)
    assert explain(tree, states, mode="target", target=target).objective_black_box is None


def test_correction_rounds_never_raise_the_black_box_objective(setup):
    f, tree, states = setup
    target = np.asarray(f(states)) + 0.3
    kw = dict(mode="target", target=target, black_box=f, target_tolerance=0.02, num_explanations=2)
    plain = explain(tree, states, **kw)
    corrected = explain(tree, states, correction_rounds=3, **kw)
    before = np.asarray(plain.objective_black_box)
    after = np.asarray(corrected.objective_black_box)
    assert np.all(after[:, 0] <= before[:, 0] + 1e-6)
    assert np.all(np.diff(after, axis=1) >= 0)             # best first by the black box
    x_cf = np.asarray(corrected.x_cf)
    np.testing.assert_allclose(after, _black_box_objective(
        tree, states[:, None], target[:, None], x_cf, np.asarray(f(x_cf.reshape(-1, M))).reshape(x_cf.shape[:2] + (N,))),
        rtol=1e-4, atol=1e-6)
    # Every point stays in its leaf and the tree's J is reported where it now is.
    np.testing.assert_array_equal(np.asarray(tree.apply(x_cf[:, 0])), np.asarray(corrected.leaf[:, 0]))
    assert np.asarray(corrected.target_met[:, 0]).sum() >= np.asarray(plain.target_met[:, 0]).sum()


def test_one_correction_round_removes_a_constant_surrogate_error(setup):
    """A black box equal to the tree plus a constant: after one round every counterfactual is
    the exact optimum of the black box's problem in its leaf, which is the tree's problem
    with the target moved by that constant."""
    _, tree, states = setup
    offset = jnp.asarray([0.15, -0.1])
    black_box = lambda x: tree.predict(x) + offset
    target = np.asarray(tree.predict(states)) + 0.3
    corrected = explain(tree, states, mode="target", target=target, black_box=black_box, correction_rounds=1)
    moved = explain(tree, states, mode="target", target=target - np.asarray(offset))
    same_leaf = np.asarray(corrected.leaf[:, 0]) == np.asarray(moved.leaf[:, 0])
    assert same_leaf.mean() > 0.5
    np.testing.assert_allclose(np.asarray(corrected.objective_black_box[same_leaf, 0]),
                               np.asarray(moved.objective[same_leaf, 0]), rtol=1e-4, atol=1e-5)
    # The moved problem is the black box's problem over all leaves: nothing beats it.
    assert np.all(np.asarray(moved.objective[:, 0]) <= np.asarray(corrected.objective_black_box[:, 0]) + 1e-4)


def test_target_rounds_reach_targets_the_surrogate_misreads(setup):
    """A black box that disagrees with the tree by a smooth, state-dependent amount: the
    tree's optimum and the leaf-box correction miss many targets; the target rounds meet
    nearly all (every target is reachable, but the search is local), keep met targets met,
    and report the leaf each point lies in."""
    _, tree, states = setup
    black_box = lambda x: tree.predict(x) + 0.4 * jnp.sin(3.0 * x[:, :N])
    reachable = np.random.default_rng(1).uniform(-0.8, 0.8, states.shape).astype(np.float32)
    target = np.asarray(black_box(reachable))   # the black box meets it at some input
    kw = dict(mode="target", target=target, black_box=black_box, target_tolerance=0.02, beta=10.0,
              num_explanations=2, correction_rounds=2)
    corrected = explain(tree, states, **kw)
    enforced = explain(tree, states, target_rounds=16, **kw)
    before, after = np.asarray(corrected.target_met), np.asarray(enforced.target_met)
    assert before[:, 0].mean() < 0.8
    assert after[:, 0].mean() >= 0.9
    assert np.all(after[:, 0] >= before[:, 0])
    y = np.asarray(enforced.y_cf_black_box[:, 0])
    np.testing.assert_array_equal(after[:, 0], np.all(np.abs(y - target) <= 0.02 * np.asarray(tree.output_scale), -1))
    x_cf = np.asarray(enforced.x_cf)
    np.testing.assert_array_equal(np.asarray(tree.apply(x_cf.reshape(-1, M))).reshape(x_cf.shape[:2]),
                                  np.asarray(enforced.leaf))
    lower, upper = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    assert np.all((x_cf >= lower - 1e-6) & (x_cf <= upper + 1e-6))
    # Met targets come first; among met ones, the lower black-box J.
    met, j = after, np.asarray(enforced.objective_black_box)
    assert np.all(met[:, 0] >= met[:, 1])
    both = met[:, 0] & met[:, 1]
    assert np.all(j[both, 0] <= j[both, 1] + 1e-6)
    again = explain(tree, states, target_rounds=16, **kw)
    np.testing.assert_array_equal(np.asarray(again.x_cf), x_cf)


def test_target_rounds_hold_immutable_features(setup):
    _, tree, states = setup
    black_box = lambda x: tree.predict(x) + 0.4 * jnp.sin(3.0 * x[:, :N])
    target = np.asarray(black_box(states)) + 0.3
    result = explain(tree, states, mode="target", target=target, black_box=black_box, immutable=[2],
                     target_rounds=8, correction_rounds=1)
    ok = np.asarray(result.valid[:, 0])
    np.testing.assert_array_equal(np.asarray(result.x_cf[ok, 0, 2]), states[ok, 2])
