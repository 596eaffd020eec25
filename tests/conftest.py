"""Shared fixtures: small random linear model trees and states, and brax's inference of
a policy file.

``random_tree(seed, m, n, num_leaves)`` takes the split structure of a
DecisionTreeRegressor fitted on random data and draws random linear models per leaf
(FlatTree.from_arrays), so boxes are irregular and leaves disagree strongly.
``brax_policy(desc, params, normalizer)`` is brax's own deterministic PPO inference on a
policy file's parameters, the reference the shipped policies are checked against.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lmtcfe_jax import FlatTree  # noqa: E402


def random_tree(seed: int, m: int = 3, n: int = 2, num_leaves: int = 16, *,
                num_data: int = 400, coef_scale: float = 1.0, constant_fraction: float = 0.0):
    """A FlatTree with ``num_leaves`` leaves over m features and n outputs, and its data X.

    Features live on different scales/offsets so feature_scale matters. A fraction
    ``constant_fraction`` of leaves gets zero coefficients (constant leaves)."""
    from sklearn.tree import DecisionTreeRegressor

    rng = np.random.default_rng(seed)
    spread = rng.uniform(0.5, 4.0, m)
    offset = rng.uniform(-2.0, 2.0, m)
    X = (rng.uniform(-1.0, 1.0, (num_data, m)) * spread + offset).astype(np.float32)
    target = rng.normal(size=num_data) + np.sin(3 * X[:, 0] / spread[0])
    dt = DecisionTreeRegressor(max_leaf_nodes=num_leaves, random_state=seed).fit(X, target)
    t = dt.tree_
    N = t.node_count
    coef = rng.normal(size=(N, n, m)) * coef_scale / spread  # O(1) change over the data
    intercept = rng.normal(size=(N, n)) * 2.0
    if constant_fraction > 0:
        coef[rng.uniform(size=N) < constant_fraction] = 0.0
    tree = FlatTree.from_arrays(
        children_left=t.children_left, children_right=t.children_right, feature=t.feature,
        threshold=t.threshold, leaf_coef=coef, leaf_intercept=intercept,
        data_lower=X.min(axis=0), data_upper=X.max(axis=0))
    return tree, X


def random_states(tree, count: int, seed: int, *, margin: float = 0.0):
    """``count`` float32 states uniform in the data box (widened by ``margin`` spreads)."""
    rng = np.random.default_rng(seed)
    lo = np.asarray(tree.data_lower, np.float64)
    hi = np.asarray(tree.data_upper, np.float64)
    span = hi - lo
    return rng.uniform(lo - margin * span, hi + margin * span, (count, lo.shape[0])).astype(np.float32)


def tree_prediction(tree, X):
    """Tree output at X in float64 from the float32 leaf index (reference y)."""
    leaf = np.asarray(tree.apply(X))
    coef = np.asarray(tree.coef, np.float64)[leaf]
    return np.einsum("bnm,bm->bn", coef, np.asarray(X, np.float64)) + np.asarray(
        tree.intercept, np.float64)[leaf], leaf


def brax_policy(desc, params, normalizer):
    """brax's deterministic inference function (obs (B, obs_size) -> tanh(mean) (B,
    action_size), in [−1, 1]) on the policy parameters ``params`` and observation
    ``normalizer`` (mean, std) of a policy file described by ``desc``."""
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    from lmtcfe_jax.policies import train

    net_cfg = {"policy_hidden_layer_sizes": desc["hidden_layer_sizes"],
               "value_hidden_layer_sizes": [8], "activation": desc["activation"]}
    nets = train.network_factory(net_cfg)(desc["obs_size"], desc["action_size"],
                                          preprocess_observations_fn=running_statistics.normalize)
    state = running_statistics.init_state(jnp.zeros(desc["obs_size"]))
    state = state.replace(mean=jnp.asarray(normalizer[0]), std=jnp.asarray(normalizer[1]))
    inference = ppo_networks.make_inference_fn(nets)((state, params), deterministic=True)
    return lambda obs: inference(obs, jax.random.PRNGKey(0))[0]


def explain_or_skip():
    """lmtcfe_jax.explain, or skip the test while the solver has not landed."""
    try:
        from lmtcfe_jax import explain  # noqa: F401
        import lmtcfe_jax
    except ImportError as err:  # pragma: no cover - until explain lands
        pytest.skip(f"lmtcfe_jax.explain not available yet ({err})")
    return lmtcfe_jax


@pytest.fixture(scope="session")
def small_tree():
    return random_tree(0, m=3, n=2, num_leaves=12)


@pytest.fixture(scope="session")
def medium_tree():
    return random_tree(1, m=4, n=3, num_leaves=32)
