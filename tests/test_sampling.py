"""fit_surrogate, hardest_states and FidelityReport; the on-policy rollout sampler."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax.fidelity import FidelityReport
from lmtcfe_jax.fit import LinearModelTreeRegressor
from lmtcfe_jax.rollout import on_policy_sampler, rollout_program
from lmtcfe_jax.sampling import fit_surrogate, hardest_states
from lmtcfe_jax.tree import FlatTree


def black_box(x):
    """(B, 2) -> (B, 2): a smooth map with a sharp ridge along x0 = 0."""
    return jnp.stack([jnp.tanh(8.0 * x[:, 0]) + 0.5 * x[:, 1], jnp.sin(2.0 * x[:, 1]) * x[:, 0]], axis=1)


def box_sampler(key, num):
    return jax.random.uniform(key, (num, 2), minval=-1.0, maxval=1.0)


def test_fit_surrogate_returns_a_faithful_tree_and_its_report(tmp_path):
    tree, report = fit_surrogate(
        black_box, box_sampler, key=jax.random.PRNGKey(0), rounds=2, samples_per_round=3000,
        holdout=2000, estimator=LinearModelTreeRegressor(max_leaves=40, n_thresholds=32),
        output_names=["a", "b"], progress=False)
    assert isinstance(tree, FlatTree) and int(tree.leaf_mask.sum()) == 40
    assert min(report.r2) > 0.99 and report.num_train == 9000 and report.num_holdout == 2000
    assert sum(report.leaf_counts) == 9000 and len(report.leaf_counts) == 40
    # The report matches a direct evaluation on the same held-out states.
    X_hold = np.asarray(box_sampler(jax.random.split(jax.random.PRNGKey(0), 3)[2], 2000))
    error = np.asarray(tree.predict(X_hold)) - np.asarray(black_box(X_hold))
    np.testing.assert_allclose(report.max_error, np.abs(error).max(axis=0), rtol=1e-4)
    text = str(report)
    assert "R²" in text and "a " in text and "40 leaves" in text
    path = tmp_path / "surrogate.npz"
    tree.save(path, metadata={"fidelity": report.to_dict()})
    assert FidelityReport.from_dict(FlatTree.load_metadata(path)["fidelity"]) == report


def test_refinement_rounds_improve_fidelity():
    kwargs = dict(key=jax.random.PRNGKey(1), samples_per_round=1500, holdout=2000, progress=False,
                  estimator=LinearModelTreeRegressor(max_leaves=12, n_thresholds=32))
    _, first = fit_surrogate(black_box, box_sampler, rounds=0, **kwargs)
    _, refined = fit_surrogate(black_box, box_sampler, rounds=2, **kwargs)
    assert max(refined.max_error) < max(first.max_error)


def test_hardest_states_are_where_the_tree_is_worst():
    X = np.asarray(box_sampler(jax.random.PRNGKey(2), 4000))
    Y = np.asarray(black_box(X))
    tree = LinearModelTreeRegressor(max_leaves=2).fit(X, Y).to_flat_tree()
    keep = hardest_states(tree, X, Y, 400)
    error = (((np.asarray(tree.predict(X)) - Y) / np.asarray(tree.output_scale)) ** 2).sum(axis=1)
    assert error[keep].min() >= np.sort(error)[-400]
    assert np.mean(np.abs(X[keep, 0]) < 0.25) > 0.4  # near the ridge: a quarter of the box


def test_bad_sampler_and_black_box_give_clear_errors():
    key = jax.random.PRNGKey(3)
    with pytest.raises(ValueError, match=r"sampler\(key, 100\) must return \(100, m\)"):
        fit_surrogate(black_box, lambda k, n: box_sampler(k, n)[:-1], key=key,
                      samples_per_round=100, holdout=50, progress=False)
    with pytest.raises(ValueError, match="black box returned NaN"):
        fit_surrogate(lambda x: jnp.log(x), box_sampler, key=key, samples_per_round=100,
                      holdout=50, progress=False)
    with pytest.raises(ValueError, match="rounds must be an integer >= 0"):
        fit_surrogate(black_box, box_sampler, key=key, rounds=-1, progress=False)


def test_fidelity_report_round_trip_and_checks():
    model = LinearModelTreeRegressor(max_leaves=3).fit(
        np.linspace(0, 1, 60)[:, None], np.abs(np.linspace(-1, 1, 60)))
    tree = model.to_flat_tree()
    assert model.n_leaves_ == 2  # a V: two exact pieces
    X = np.linspace(0, 1, 11)[:, None]
    Y = np.abs(np.linspace(-1, 1, 11))[:, None]
    report = FidelityReport.compute(tree, X, Y, model.node_samples_[np.asarray(tree.leaf_node)])
    assert report.num_train == 60 and report.leaf_counts == (30, 30)
    assert report.r2[0] > 1 - 1e-9 and report.max_error[0] < 1e-5
    assert FidelityReport.from_dict(report.to_dict()) == report
    with pytest.raises(ValueError, match="one leaf count per tree leaf"):
        FidelityReport.compute(tree, X, Y, [60])
    with pytest.raises(ValueError, match="unknown FidelityReport fields"):
        FidelityReport.from_dict({**report.to_dict(), "typo": 1})


# --------------------------------------------------------------------------- rollout
class CountState(NamedTuple):
    obs: jax.Array    # (step count t, the episode's draw u, the last action)
    done: jax.Array


class CountingEnv:
    """obs (t, u, a): t counts steps from 0, u ~ U(0, 1) is drawn at reset, a is the last
    action; ``done`` once t reaches ``ends_at`` (never with None)."""

    def __init__(self, ends_at=None):
        self.ends_at = ends_at

    def reset(self, key):
        return CountState(jnp.stack([0.0, jax.random.uniform(key), 0.0]), jnp.float32(0.0))

    def step(self, state, action):
        t = state.obs[0] + 1.0
        done = jnp.float32(0.0) if self.ends_at is None else (t >= self.ends_at).astype(jnp.float32)
        return CountState(jnp.stack([t, state.obs[1], action[0]]), done)


def policy_of_u(obs):
    """(B, 3) -> (B, 1): twice each episode's draw u."""
    return 2.0 * obs[:, 1:2]


def test_rollout_rows_are_step_major_and_inactive_after_done():
    env = CountingEnv(ends_at=3)
    obs, active = rollout_program(policy_of_u, env, env.step, 5)(jax.random.PRNGKey(0), 4)
    obs, active = np.asarray(obs).reshape(5, 4, 3), np.asarray(active).reshape(5, 4)
    np.testing.assert_array_equal(obs[:, :, 0], np.repeat(np.arange(5.0)[:, None], 4, 1))
    assert np.all(obs[:, :, 1] == obs[:1, :, 1]) and len(np.unique(obs[0, :, 1])) == 4
    np.testing.assert_allclose(obs[1:, :, 2], 2.0 * obs[1:, :, 1])      # the policy's action
    # the states up to the step that ends the episode (t = 2 -> 3) count, later ones not
    np.testing.assert_array_equal(active, np.repeat((np.arange(5) < 3)[:, None], 4, 1))
    assert rollout_program(policy_of_u, env, env.step, 5) is rollout_program(policy_of_u, env, env.step, 5)


@pytest.mark.parametrize("ends_at", [None, 3])
def test_on_policy_sampler_draws_visited_states(ends_at):
    env = CountingEnv(ends_at)
    sampler = on_policy_sampler(policy_of_u, env, env.step, 5, episodes_end=ends_at is not None)
    states = sampler(jax.random.PRNGKey(1), 37)
    assert states.shape == (37, 3) and states.dtype == np.float32
    np.testing.assert_array_equal(states, sampler(jax.random.PRNGKey(1), 37))
    assert states[:, 0].max() == (4 if ends_at is None else 2)
    if ends_at is None:   # ceil(37 / 5) = 8 whole episodes, 37 of their 40 states
        assert len(np.unique(states[:, 1])) <= 8
    else:                 # batches of at least 16 episodes
        assert len(np.unique(states[:, 1])) > 8
