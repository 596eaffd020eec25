"""The shipped docking policy: loading, parity with brax's inference, per-action scales,
the evaluation record and a short re-evaluation."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics

from lmtcfe_jax import envs, policies, views
from lmtcfe_jax.envs import docking as dk
from lmtcfe_jax.policies import PolicyFormatError, io, train

from conftest import brax_policy

SCALE = np.array([14.0, 25.0, np.pi / 2, 25.0, np.pi / 2], np.float32)


def _observations(n=512, seed=0):
    s = jax.jit(jax.vmap(envs.make("docking").reset))(jax.random.split(jax.random.PRNGKey(seed), n))
    obs = np.array(s.obs)
    rng = np.random.default_rng(seed)
    obs[:, 5:] += rng.normal(0, [0.3, 0.1, 0.1], (n, 3))  # some motion
    return obs.astype(np.float32)


def test_shipped_policy_physical_units_and_brax_parity():
    desc, params, normalizer = policies.read_policy(policies.policy_path("docking"))
    assert desc["obs_size"] == 8 and desc["action_size"] == 5 and desc["env"] == "docking"
    np.testing.assert_allclose(desc["action_scale"], SCALE, rtol=1e-6)
    assert desc["action_units"] == ["N", "N", "rad", "N", "rad"]
    assert desc["observation_names"] == list(dk.OBSERVATION_NAMES)
    policy = jax.jit(policies.load("docking"))
    obs = _observations()
    act = np.asarray(policy(obs))
    assert act.shape == (512, 5) and act.dtype == np.float32
    assert np.all(np.abs(act) <= SCALE + 1e-5)
    expected = SCALE * np.asarray(jax.jit(brax_policy(desc, params, normalizer))(obs))
    np.testing.assert_allclose(act, expected, atol=1e-4, rtol=1e-5)
    assert np.all(np.std(act, 0) > 0.01)  # every output varies with the state
    # the docking view is the observation itself
    view = views.get("docking")
    np.testing.assert_array_equal(np.asarray(view.black_box(policy)(obs)), act)


def test_export_round_trip_per_action_scale(tmp_path):
    cfg = {"env": "docking", "ppo": {"normalize_observations": True},
           "harbour": dk.load_harbour(),
           "network": {"policy_hidden_layer_sizes": [16, 8], "value_hidden_layer_sizes": [8],
                       "activation": "swish"}}
    nets = train.network_factory(cfg["network"])(8, 5, preprocess_observations_fn=running_statistics.normalize)
    pp = jax.tree.map(lambda p: p * 3.0, nets.policy_network.init(jax.random.PRNGKey(3)))
    norm = running_statistics.init_state(jnp.zeros(8)).replace(
        mean=jnp.linspace(-1, 1, 8), std=jnp.linspace(0.5, 3, 8))
    path = tmp_path / "p.npz"
    train.export_policy(path, (norm, pp, None), cfg)
    policy = policies.load(path=path)
    desc, params, normalizer = io.read_policy(path)
    obs = _observations(128, 1)
    expected = SCALE * np.asarray(brax_policy(desc, pp, normalizer)(obs))
    np.testing.assert_allclose(np.asarray(jax.jit(policy)(obs)), expected, atol=1e-4, rtol=1e-5)
    g = jax.jit(jax.grad(lambda o: policy(o).sum()))(obs)
    assert g.shape == obs.shape and np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("scale,match", [([1.0, 2.0], "action scales"), ([1, 2, 3, 4, -5], "positive"),
                                         ("big", "number")])
def test_bad_action_scale_is_rejected(tmp_path, scale, match):
    desc, params, normalizer = io.read_policy(policies.policy_path("docking"))
    desc = {k: v for k, v in desc.items() if k not in ("format", "format_version", "num_layers")}
    desc["action_scale"] = scale
    with pytest.raises(PolicyFormatError, match=match):
        io.save_policy(tmp_path / "bad.npz", desc, params, normalizer)


def test_evaluation_record_and_short_reevaluation():
    ev = policies.load_evaluation("docking")
    tr, rnd = ev["trained"], ev["random"]
    assert tr["episodes"] >= 200 and rnd["episodes"] == tr["episodes"]
    assert len(ev["per_episode"]["success"]) == tr["episodes"]
    assert tr["success_rate"] >= 0.8 and tr["collision_rate"] <= 0.1
    assert rnd["success_rate"] < 0.05 and tr["mean_final_distance_m"] < rnd["mean_final_distance_m"]
    # re-run 24 of the recorded episodes (same key: the first starts differ, as the batch
    # size changes the reset keys, so compare rates loosely)
    env = envs.make("docking")
    policy = policies.load("docking")
    r = dk.evaluate(env, lambda o, k: policy(o), jax.random.PRNGKey(7), 24)
    assert r["success"].mean() >= tr["success_rate"] - 0.35
    with open(policies.policy_path("docking").with_name("training.json")) as fh:
        training = json.load(fh)
    assert training["seed"] == 0 and training["train_seconds"] > 0
