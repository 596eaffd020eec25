"""On-policy states: the observations a deterministic policy visits in a JAX env.

:func:`rollout_program` is the jitted, vmapped rollout (one per policy, env, step and
episode length, cached); :func:`on_policy_sampler` turns it into ``sampler(key, num)``,
the form :func:`lmtcfe_jax.fit_surrogate` and the applications draw states with.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.compilation import jit

# Episodes that end: batches of a power of two episodes (few compiled shapes), sized for
# about STATES_PER_EPISODE kept states each, within [MIN_EPISODES, MAX_EPISODES].
STATES_PER_EPISODE = 40
MIN_EPISODES = 16
MAX_EPISODES = 4096


@functools.lru_cache(maxsize=8)
def rollout_program(policy: Callable, env, step: Callable, steps: int):
    """``visited(key, episodes) -> (obs (steps * episodes, d), active (steps * episodes,)
    bool)``: jitted (``episodes`` static), ``episodes`` episodes of ``steps`` steps from
    ``env.reset``, the action at each step ``policy(obs)`` (B, d) -> (B, a) applied by
    ``step(state, action)`` (the env's step in physical units, e.g. ``env.step_torque``).
    Rows are the observations before each step, step-major (row t · episodes + e: step t
    of episode e), the initial one included and the last one not; ``active`` is False
    from the step after the one whose ``done`` ended the episode (an episode that never
    ends is active throughout). Cached per (policy, env, step, steps), so samplers made
    again for the same policy and env reuse the compiled program."""

    @jit(static_argnums=1)
    def visited(key, episodes):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))

        def body(carry, _):
            state, done = carry
            obs = state.obs
            new = jax.vmap(step)(state, policy(obs))
            return (new, jnp.maximum(done, new.done)), (obs, done)

        _, (obs, done) = jax.lax.scan(body, (state, jnp.zeros(episodes, jnp.float32)), None,
                                      length=steps)
        return obs.reshape(-1, obs.shape[-1]), done.reshape(-1) == 0

    return visited


def on_policy_sampler(policy: Callable, env, step: Callable, steps: int, *,
                      episodes_end: bool, view=None):
    """``sampler(key, num) -> (num, k)`` float32 states visited by the deterministic
    ``policy`` in episodes of at most ``steps`` steps from ``env.reset`` (see
    :func:`rollout_program`), in feature view ``view`` (``view.from_observation``; the
    observations themselves without one), a random subset of ``num`` of them,
    deterministic in ``key``.

    Episodes that never end (``episodes_end=False``: every visited state counts) run
    once, ``ceil(num / steps)`` of them, with the first half of ``split(key)``; the
    subset is drawn with the second. Episodes that end (``episodes_end=True``: states up
    to and excluding the step after ``done``) run in batches, each with the second half
    of ``split(k)`` (k = key, then the first half), until ``num`` states are collected;
    the subset is drawn with the last k."""
    visited = rollout_program(policy, env, step, int(steps))

    def sampler(key, num):
        num = int(num)
        if episodes_end:
            chunks, have, k_pick = [], 0, key
            while have < num:
                k_pick, k_roll = jax.random.split(k_pick)
                wanted = (num - have) // STATES_PER_EPISODE + 1
                episodes = max(MIN_EPISODES, 1 << int(np.ceil(np.log2(wanted))))
                obs, active = visited(k_roll, min(episodes, MAX_EPISODES))
                chunks.append(np.asarray(obs)[np.asarray(active)])
                have += len(chunks[-1])
            obs = np.concatenate(chunks)
        else:
            k_roll, k_pick = jax.random.split(key)
            obs = np.asarray(visited(k_roll, -(-num // int(steps)))[0])
        pick = np.asarray(jax.random.permutation(k_pick, obs.shape[0]))[:num]
        states = obs[pick] if view is None else view.from_observation(obs[pick])
        return np.asarray(states, np.float32)

    return sampler


__all__ = ["MAX_EPISODES", "MIN_EPISODES", "STATES_PER_EPISODE", "on_policy_sampler", "rollout_program"]
