"""The JAX pendulum against gymnasium's Pendulum-v1, and its Brax API."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from brax.envs import training as brax_training

from lmtcfe_jax import envs
from lmtcfe_jax.envs.pendulum import angle_normalize


def _gym_trajectories(num_steps, seed):
    """Steps of gymnasium's Pendulum-v1 from varied states (reset every 200 steps, some
    fast and wound-up states set directly) with random torques, a third outside ±2."""
    env = gym.make("Pendulum-v1").unwrapped
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    rows = []
    for t in range(num_steps):
        if t % 200 == 0:
            env.reset(seed=seed + t)
            if t % 400 == 200:   # an unwrapped angle and a speed near the clip
                env.state = np.array([rng.uniform(-20, 20), rng.uniform(-8, 8)])
        u = rng.uniform(-3, 3, size=(1,)).astype(np.float32)
        before = np.array(env.state, np.float64)
        obs, reward, terminated, truncated, _ = env.step(u)
        assert not terminated and not truncated
        rows.append((before, u, np.array(env.state, np.float64), obs, float(reward)))
    env.close()
    return [np.array(c) for c in zip(*rows)]


def test_one_step_parity_with_gymnasium_float64():
    before, u, after, obs, reward = _gym_trajectories(1200, seed=3)
    env = envs.make("pendulum")
    with jax.enable_x64(True):
        def one(s, torque):
            state = env.state_from(s[0], s[1])
            return env.step_torque(state, torque)
        out = jax.jit(jax.vmap(one))(jnp.asarray(before), jnp.asarray(u))
        th, thdot = np.asarray(out.pipeline_state.theta), np.asarray(out.pipeline_state.theta_dot)
        # the normalised action a = u / 2 gives the same step
        out_a = jax.jit(jax.vmap(lambda s, a: env.step(env.state_from(s[0], s[1]), a)))(
            jnp.asarray(before), jnp.asarray(u) / 2.0)
        assert out.reward.dtype == jnp.float64
    np.testing.assert_allclose(th, after[:, 0], atol=1e-5, rtol=0)
    np.testing.assert_allclose(thdot, after[:, 1], atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(out.obs), obs, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(out.reward), reward, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(out_a.reward), reward, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(out_a.pipeline_state.theta_dot), after[:, 1], atol=1e-5, rtol=0)
    assert np.abs(after[:, 1]).max() == 8.0  # the velocity clip was exercised (exact: the bound itself)
    assert np.abs(u).max() > 2.0             # and the torque clip


def test_trajectory_parity_with_gymnasium():
    """Whole 200-step episodes from the same initial states with the same torques."""
    rng = np.random.default_rng(7)
    env = envs.make("pendulum")
    genv = gym.make("Pendulum-v1")
    for episode in range(5):
        genv.reset(seed=episode)
        s0 = np.array(genv.unwrapped.state)
        torques = rng.uniform(-2.5, 2.5, size=(200, 1)).astype(np.float32)
        g_states, g_obs, g_rewards = [], [], []
        for t in range(200):
            obs, reward, terminated, truncated, _ = genv.step(torques[t])
            g_states.append(np.array(genv.unwrapped.state))
            g_obs.append(obs)
            g_rewards.append(reward)
        assert truncated and not terminated  # gymnasium's 200-step TimeLimit
        # float64 (float32 torques, as gymnasium's): float32 would drift chaotically
        for x64, tol in ((True, 1e-5),):
            with jax.enable_x64(x64):
                def run(s0, torques):
                    def body(state, u):
                        state = env.step_torque(state, u)
                        ps = state.pipeline_state
                        return state, (jnp.stack([ps.theta, ps.theta_dot]), state.obs, state.reward)
                    return jax.lax.scan(body, env.state_from(s0[0], s0[1]), torques)[1]
                states, obs, rewards = jax.jit(run)(jnp.asarray(s0), jnp.asarray(torques))
            np.testing.assert_allclose(np.asarray(states), np.array(g_states), atol=tol, rtol=0)
            np.testing.assert_allclose(np.asarray(obs), np.array(g_obs), atol=tol, rtol=0)
            np.testing.assert_allclose(np.asarray(rewards), np.array(g_rewards), atol=tol * 10, rtol=0)
    genv.close()


def test_one_step_parity_with_gymnasium_float32():
    """The default float32 env, one step from 1,200 gymnasium states (float32 rounding)."""
    before, u, after, obs, reward = _gym_trajectories(1200, seed=5)
    env = envs.make("pendulum")
    out = jax.jit(jax.vmap(lambda s, a: env.step(env.state_from(s[0], s[1]), a)))(
        jnp.asarray(before, jnp.float32), jnp.asarray(u) / 2.0)
    assert out.reward.dtype == jnp.float32 and out.obs.dtype == jnp.float32
    scale = np.maximum(1.0, np.abs(after))
    got = np.stack([np.asarray(out.pipeline_state.theta), np.asarray(out.pipeline_state.theta_dot)], -1)
    assert np.all(np.abs(got - after) <= 1e-5 * scale)
    np.testing.assert_allclose(np.asarray(out.obs), obs, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(out.reward), reward, atol=1e-5, rtol=1e-5)


def test_reset_distribution():
    env = envs.make("pendulum")
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 20000))
    th, thdot = np.asarray(state.pipeline_state.theta), np.asarray(state.pipeline_state.theta_dot)
    assert th.min() >= -np.pi and th.max() <= np.pi and abs(th.mean()) < 0.05
    assert thdot.min() >= -1 and thdot.max() <= 1 and abs(thdot.mean()) < 0.02
    np.testing.assert_allclose(th.std(), np.pi / np.sqrt(3), rtol=0.02)
    np.testing.assert_allclose(thdot.std(), 1 / np.sqrt(3), rtol=0.02)
    np.testing.assert_allclose(np.asarray(state.obs),
                               np.stack([np.cos(th), np.sin(th), thdot], -1), atol=1e-6)


def test_brax_api_and_auto_reset():
    env = envs.make("pendulum")
    assert isinstance(env, brax_envs.Env)
    assert isinstance(brax_envs.get_environment("lmtcfe_pendulum"), type(env))
    assert env.observation_size == 3 and env.action_size == 1
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    assert state.obs.shape == (3,) and state.reward.shape == () and state.done.dtype == jnp.float32
    nxt = jax.jit(env.step)(state, jnp.ones(1))
    assert nxt.obs.shape == (3,) and nxt.done.dtype == jnp.float32 and float(nxt.done) == 0.0
    # an action outside [-1, 1] is clipped: +5 is the same as +1 (2 N·m)
    np.testing.assert_array_equal(np.asarray(jax.jit(env.step)(state, 5 * jnp.ones(1)).obs),
                                  np.asarray(nxt.obs))

    wrapped = brax_training.wrap(env, episode_length=envs.EPISODE_LENGTH)
    s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(2), 4))
    first = np.asarray(s.obs)
    step = jax.jit(wrapped.step)
    actions = jnp.full((4, 1), 0.3)
    done_at = []
    for t in range(1, 202):
        s = step(s, actions)
        assert s.obs.shape == (4, 3) and s.done.dtype == jnp.float32
        if np.any(np.asarray(s.done)):
            done_at.append(t)
            # auto-reset restored the first state (obs and pipeline_state)
            np.testing.assert_array_equal(np.asarray(s.obs), first)
            np.testing.assert_array_equal(np.asarray(s.pipeline_state.theta),
                                          np.asarray(s.info["first_pipeline_state"].theta))
            np.testing.assert_array_equal(np.asarray(s.info["truncation"]), 1.0)
    assert done_at == [200]


def test_angle_normalize_matches_gymnasium():
    from gymnasium.envs.classic_control.pendulum import angle_normalize as gym_norm
    x = np.linspace(-30, 30, 10001)
    with jax.enable_x64(True):
        np.testing.assert_allclose(np.asarray(angle_normalize(jnp.asarray(x))), gym_norm(x), atol=1e-12)


def test_make_unknown():
    with pytest.raises(ValueError, match="unknown environment"):
        envs.make("cartpole")
