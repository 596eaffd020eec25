import jax
import numpy as np
import pytest

from lmtcfe_jax import views


def _states(n=500, seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-np.pi, np.pi, n)
    thdot = rng.uniform(-8, 8, n)
    return theta, thdot


def test_xy_is_the_observation():
    v = views.get("pendulum", "xy")
    theta, thdot = _states()
    obs = np.stack([np.cos(theta), np.sin(theta), thdot], -1).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(v.to_observation(obs)), obs)
    np.testing.assert_array_equal(np.asarray(v.from_observation(obs)), obs)
    assert v.feature_names == ("cos_theta", "sin_theta", "theta_dot")
    assert v.num_features == 3 and v.lower.shape == v.upper.shape == (3,)


def test_theta_round_trips():
    v = views.get("pendulum", "theta")
    theta, thdot = _states()
    x = np.stack([theta, thdot], -1).astype(np.float32)
    obs = np.asarray(jax.jit(v.to_observation)(x))
    np.testing.assert_allclose(obs, np.stack([np.cos(theta), np.sin(theta), thdot], -1), atol=1e-6)
    back = np.asarray(jax.jit(v.from_observation)(obs))
    np.testing.assert_allclose(back, x, atol=2e-6)
    # observation -> theta -> observation
    again = np.asarray(v.to_observation(back))
    np.testing.assert_allclose(again, obs, atol=2e-6)
    assert np.all(back[:, 0] >= -np.pi) and np.all(back[:, 0] <= np.pi)
    assert v.feature_units == ("rad", "rad/s")


def test_theta_wraps_unnormalised_angles():
    v = views.get("pendulum", "theta")
    x = np.array([[3 * np.pi / 2, 1.0], [-5.0, 0.0]], np.float32)
    back = np.asarray(v.from_observation(v.to_observation(x)))
    np.testing.assert_allclose(back[:, 0], [-np.pi / 2, -5.0 + 2 * np.pi], atol=1e-5)


def test_views_within_bounds_and_black_box():
    for name in views.names("pendulum"):
        v = views.get("pendulum", name)
        theta, thdot = _states(200, 1)
        obs = np.stack([np.cos(theta), np.sin(theta), thdot], -1).astype(np.float32)
        x = np.asarray(v.from_observation(obs))
        assert np.all(x >= v.lower - 1e-6) and np.all(x <= v.upper + 1e-6)
        bb = v.black_box(lambda o: o[:, 2:3] * 2.0)
        np.testing.assert_allclose(np.asarray(bb(x)), obs[:, 2:3] * 2.0, rtol=1e-6)
    with pytest.raises(ValueError, match="no view"):
        views.get("pendulum", "polar")
    with pytest.raises(dataclasses_error()):
        views.get("pendulum", "xy").name = "other"


def dataclasses_error():
    import dataclasses
    return dataclasses.FrozenInstanceError
