"""The deterministic PPO policy as a Flax module: observation normaliser, MLP, tanh, torque scale.

The layout is brax's PPO policy (``brax.training.networks.MLP`` with layers ``hidden_0``,
``hidden_1``, ... and a final layer of ``2 * action_size`` outputs: the Gaussian's mean and
pre-softplus scale). The deterministic action is ``tanh(mean)`` in [−1, 1]; this module
returns ``action_scale · tanh(mean)`` (N·m for the pendulum).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS = {"swish": nn.swish, "silu": nn.silu, "relu": nn.relu, "tanh": nn.tanh, "elu": nn.elu}


class DeterministicPolicy(nn.Module):
    """(B, obs_size) observations -> (B, action_size) actions, ``action_scale · tanh(mean)``.

    Parameters (``params``): ``hidden_i/{kernel,bias}`` for i = 0..len(hidden_layer_sizes),
    the last being the output layer of ``2 * action_size`` units, as in brax's PPO policy.
    The normaliser (``(obs − mean) / std``, brax's running statistics) is given as
    ``obs_mean`` and ``obs_std`` attributes (constants, not trained parameters).
    """

    hidden_layer_sizes: Sequence[int]
    action_size: int
    activation: str = "swish"
    action_scale: float = 1.0
    obs_mean: Sequence[float] | None = None
    obs_std: Sequence[float] | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = jnp.asarray(obs, jnp.float32)
        if self.obs_mean is not None:
            x = (x - jnp.asarray(self.obs_mean, jnp.float32)) / jnp.asarray(self.obs_std, jnp.float32)
        act = ACTIVATIONS[self.activation]
        sizes = list(self.hidden_layer_sizes) + [2 * self.action_size]
        for i, size in enumerate(sizes):
            x = nn.Dense(size, name=f"hidden_{i}")(x)
            if i < len(sizes) - 1:
                x = act(x)
        mean = x[..., : self.action_size]
        return self.action_scale * jnp.tanh(mean)
