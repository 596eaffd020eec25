"""The benchmark's peer methods (benchmarks/peers.py) on a handful of pendulum states."""

from __future__ import annotations

import importlib.util

import jax
import numpy as np
import pytest

from benchmarks import peers
from lmtcfe_jax import apps

PENDULUM = apps.get("pendulum").defaults
TOLERANCE = PENDULUM["target_tolerance"]


@pytest.fixture(scope="module")
def pendulum():
    view, policy, tree, _ = apps.load_pendulum("xy")
    black_box = jax.jit(view.black_box(policy))
    states = apps.on_policy_states(policy, view, 200, seed=0)
    states = states[::25]                                   # 8 states along the episodes
    targets = apps.pendulum_targets(np.asarray(black_box(states)), PENDULUM["target_shift"])
    lower, upper = apps.view_input_bounds(view, tree)
    feature_scale, output_scale = peers.default_scales(tree)
    return dict(view=view, policy=policy, black_box=black_box, states=states, targets=targets, lower=lower,
                upper=upper, feature_scale=feature_scale, output_scale=output_scale)


def test_wachter_reaches_target_in_bounds(pendulum):
    p = pendulum
    x_cf, info = peers.wachter_counterfactuals(
        p["black_box"], p["states"], p["targets"], feature_scale=p["feature_scale"],
        output_scale=p["output_scale"], lower=p["lower"], upper=p["upper"], tolerance=TOLERANCE)
    B, m = p["states"].shape
    assert x_cf.shape == (B, m) and np.all(np.isfinite(x_cf))
    assert np.all((x_cf >= p["lower"]) & (x_cf <= p["upper"]))
    met = peers.target_met(p["black_box"], x_cf, p["targets"], p["output_scale"], TOLERANCE)
    assert met.mean() >= 0.75
    np.testing.assert_array_equal(met, info["met"])
    assert np.all(info["lam"][met] >= 1.0) and np.all(np.isnan(info["lam"][~met]))
    # the reported objective is the library's J at beta = 1, on the black box
    e = (info["y_cf"] - p["targets"]) / p["output_scale"]
    j = np.sum(np.abs(x_cf - p["states"]) / p["feature_scale"], 1) + np.sum(e * e, 1)
    np.testing.assert_allclose(info["objective"], j, rtol=1e-4, atol=1e-6)


def test_wachter_feasibility_keeps_circle(pendulum):
    from lmtcfe_jax.feasibility import UnitCircle

    p = pendulum
    x_cf, info = peers.wachter_counterfactuals(
        p["black_box"], p["states"][:4], p["targets"][:4], feature_scale=p["feature_scale"],
        output_scale=p["output_scale"], lower=p["lower"], upper=p["upper"], tolerance=TOLERANCE,
        feasibility=UnitCircle(), l1="subgradient", steps=60, rounds=4)
    assert np.all(UnitCircle().residual(x_cf) <= 1e-4)
    assert info["met"].mean() >= 0.75


@pytest.mark.skipif(importlib.util.find_spec("dice_ml") is None, reason="dice-ml not installed")
def test_dice_counterfactuals_in_desired_range(pendulum):
    p = pendulum
    half = TOLERANCE * p["output_scale"][0]
    states, targets = p["states"][:2], p["targets"][:2, 0]
    ranges = np.stack([targets - half, targets + half], 1)

    def predict(x):
        return np.asarray(p["black_box"](x))[:, 0]

    train = apps.on_policy_states(p["policy"], p["view"], 200, seed=1)
    x_cf, found = peers.dice_counterfactuals(
        predict, states, ranges, feature_names=p["view"].feature_names, lower=p["lower"],
        upper=p["upper"], method="random", train_states=train, seed=0)
    assert found.all()
    y = predict(x_cf)
    assert np.all((y >= ranges[:, 0]) & (y <= ranges[:, 1]))
    assert np.all((x_cf >= p["lower"] - 1e-4) & (x_cf <= p["upper"] + 1e-4))  # DiCE rounds to 4 decimals

