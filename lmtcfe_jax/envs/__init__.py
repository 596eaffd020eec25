"""Pure-JAX Brax environments of the controllers explained here.

``make("pendulum")`` returns :class:`~lmtcfe_jax.envs.pendulum.PendulumEnv` (gymnasium's
Pendulum-v1, actions normalised to [−1, 1]); it is also registered with Brax as
``"lmtcfe_pendulum"`` (``brax.envs.get_environment("lmtcfe_pendulum")``).
"""

from __future__ import annotations

from brax import envs as _brax_envs

from lmtcfe_jax.envs.pendulum import EPISODE_LENGTH, PendulumEnv, PendulumState

_ENVS = {"pendulum": PendulumEnv}
EPISODE_LENGTHS = {"pendulum": EPISODE_LENGTH}
BRAX_NAMES = {"pendulum": "lmtcfe_pendulum"}

for _name, _cls in _ENVS.items():
    _brax_envs.register_environment(BRAX_NAMES[_name], _cls)


def make(name: str, **kwargs) -> PendulumEnv:
    """The (unwrapped) environment ``name``; kwargs go to its constructor.

    Wrap it for training with ``brax.envs.training.wrap(env, episode_length=EPISODE_LENGTHS[name])``."""
    if name not in _ENVS:
        raise ValueError(f"unknown environment {name!r}; known: {sorted(_ENVS)}")
    return _ENVS[name](**kwargs)


__all__ = ["EPISODE_LENGTH", "EPISODE_LENGTHS", "PendulumEnv", "PendulumState", "make"]
