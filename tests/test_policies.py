"""The shipped pendulum policy: loading, parity with brax's inference, file errors, surrogates."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from brax.training.acme import running_statistics

from lmtcfe_jax import FlatTree, apps, policies, views
from lmtcfe_jax.policies import PolicyFormatError, io, train

from conftest import brax_policy

R2_MIN = {"xy": 0.99, "theta": 0.99}  # the shipped trees' R²: policies/pendulum/surrogate_<view>.txt


def _observations(n=512, seed=0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.cos(th), np.sin(th), rng.uniform(-8, 8, n)], -1).astype(np.float32)


def test_shipped_policy_matches_brax_inference():
    desc, params, normalizer = policies.read_policy(policies.policy_path("pendulum"))
    assert desc["action_scale"] == 2.0 and desc["obs_size"] == 3 and desc["action_size"] == 1
    policy = jax.jit(policies.load("pendulum"))
    obs = _observations()
    torque = np.asarray(policy(obs))
    assert torque.shape == (512, 1) and torque.dtype == np.float32
    assert np.all(np.abs(torque) <= 2.0)
    expected = 2.0 * np.asarray(jax.jit(brax_policy(desc, params, normalizer))(obs))
    np.testing.assert_allclose(torque, expected, atol=1e-5, rtol=1e-5)
    assert np.std(torque) > 0.1  # not a constant


def test_export_round_trip_of_fresh_brax_params(tmp_path):
    """Random brax PPO parameters and normaliser -> export_policy -> load == brax inference."""
    cfg = {"env": "pendulum", "ppo": {"normalize_observations": True},
           "network": {"policy_hidden_layer_sizes": [16, 8], "value_hidden_layer_sizes": [8],
                       "activation": "swish"}}
    nets = train.network_factory(cfg["network"])(3, 1, preprocess_observations_fn=running_statistics.normalize)
    policy_params = nets.policy_network.init(jax.random.PRNGKey(3))
    policy_params = jax.tree.map(lambda p: p * 3.0, policy_params)  # larger weights, tanh not linear
    norm = running_statistics.init_state(jnp.zeros(3)).replace(
        mean=jnp.array([0.1, -0.2, 0.5]), std=jnp.array([0.7, 0.6, 3.0]))
    path = tmp_path / "p.npz"
    train.export_policy(path, (norm, policy_params, None), cfg)
    policy = policies.load(path=path)
    obs = _observations(256, 1)
    desc, params, normalizer = io.read_policy(path)
    expected = 2.0 * np.asarray(brax_policy(desc, policy_params, normalizer)(obs))
    np.testing.assert_allclose(np.asarray(jax.jit(policy)(obs)), expected, atol=1e-5, rtol=1e-5)
    # jit-able inside a larger program and differentiable
    g = jax.jit(jax.grad(lambda o: policy(o).sum()))(obs)
    assert g.shape == obs.shape and np.all(np.isfinite(np.asarray(g)))


def test_shipped_evaluation_record():
    ev = policies.load_evaluation("pendulum")
    assert ev["episodes"] == 100 and len(ev["returns"]) == 100
    assert ev["mean_return"] > -250
    assert ev["gymnasium_crosscheck"]["max_abs_difference"] < 0.01


def test_policy_swings_up_in_the_env():
    returns, init = train.rollout_returns(policies.load("pendulum"), jax.random.PRNGKey(99), 32)
    assert returns.shape == (32,) and init.shape == (32, 2)
    assert returns.mean() > -300


def _write(path, arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _arrays():
    with np.load(policies.policy_path("pendulum"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.mark.parametrize("corruption", ["garbage", "truncated", "no_description", "bad_json",
                                        "wrong_marker", "wrong_version", "bad_shape", "nan",
                                        "missing_array", "zero_std", "pickled_object"])
def test_corrupted_weights_give_a_clear_error(tmp_path, corruption):
    path = tmp_path / "policy.npz"
    raw = policies.policy_path("pendulum").read_bytes()
    a = _arrays()
    desc = json.loads(a["description_json"].item())
    if corruption == "garbage":
        path.write_bytes(b"this is not a policy file" * 10)
    elif corruption == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    else:
        if corruption == "no_description":
            del a["description_json"]
        elif corruption == "bad_json":
            a["description_json"] = np.array("{not json")
        elif corruption == "wrong_marker":
            desc["format"] = "something-else"
        elif corruption == "wrong_version":
            desc["format_version"] = 99
        elif corruption == "bad_shape":
            a["params/hidden_0/kernel"] = a["params/hidden_0/kernel"][:, :5]
        elif corruption == "nan":
            a["params/hidden_1/bias"] = a["params/hidden_1/bias"] * np.nan
        elif corruption == "missing_array":
            del a["normalizer/std"]
        elif corruption == "zero_std":
            a["normalizer/std"] = np.zeros_like(a["normalizer/std"])
        elif corruption == "pickled_object":
            a["params/hidden_0/bias"] = np.array([{"x": 1}], dtype=object)
        if corruption in ("wrong_marker", "wrong_version"):
            a["description_json"] = np.array(json.dumps(desc))
        with open(path, "wb") as fh:
            np.savez(fh, **a)
    with pytest.raises(PolicyFormatError, match=str(path).replace("\\", "\\\\")):
        policies.load(path=path)


def test_missing_file_and_unknown_policy(tmp_path):
    with pytest.raises(FileNotFoundError):
        policies.load(path=tmp_path / "nope.npz")
    with pytest.raises(ValueError, match="no shipped policy"):
        policies.load("cartpole")
    with pytest.raises(ValueError, match="no shipped surrogate"):
        policies.load_surrogate("pendulum", "polar")


@pytest.mark.parametrize("view_name", ["xy", "theta"])
def test_shipped_surrogate(view_name):
    tree, meta = policies.load_surrogate("pendulum", view_name)
    view = views.get("pendulum", view_name)
    assert isinstance(tree, FlatTree)
    assert meta["view"] == view_name and meta["output_names"] == ["torque"]
    assert meta["feature_names"] == list(view.feature_names)
    assert tree.num_features == view.num_features and tree.num_outputs == 1
    assert 200 <= tree.num_leaves <= 220
    fid = meta["fidelity"]
    assert fid["r2"][0] > R2_MIN[view_name] and fid["num_holdout"] >= 5000
    assert len(fid["leaf_counts"]) == tree.num_leaves
    # the tree follows policy ∘ to_observation on fresh on-policy states
    policy = policies.load("pendulum")
    X = apps.pendulum_sampler(policy, view)(jax.random.PRNGKey(2024), 4000)
    y = np.asarray(jax.jit(view.black_box(policy))(X))
    err = np.asarray(tree.predict(X)) - y
    r2 = 1 - (err ** 2).sum() / ((y - y.mean()) ** 2).sum()
    assert r2 > R2_MIN[view_name] - 0.02


def test_config_matches_shipped_training_settings():
    from pathlib import Path
    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "pendulum.yaml").read_text())
    desc = policies.load_description("pendulum")
    assert desc["training"]["ppo"] == cfg["ppo"] and desc["training"]["seed"] == cfg["seed"]
    assert desc["hidden_layer_sizes"] == cfg["network"]["policy_hidden_layer_sizes"]
