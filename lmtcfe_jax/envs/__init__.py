"""Pure-JAX Brax-compatible environments of the controllers explained here (brax itself is
optional: :mod:`lmtcfe_jax.envs.base`).

``make("pendulum")`` returns :class:`~lmtcfe_jax.envs.pendulum.PendulumEnv` (gymnasium's
Pendulum-v1, actions normalised to [−1, 1]); where brax is installed, it is also registered
with Brax as ``"lmtcfe_pendulum"`` (``brax.envs.get_environment("lmtcfe_pendulum")``).
``make("docking")`` returns :class:`~lmtcfe_jax.envs.docking.DockingEnv` (the ReVolt-class
vessel docking in a harbour whose geometry is ``configs/docking.yaml``; 8 observations,
5 actions in [−1, 1]), registered as ``"lmtcfe_docking"``. Every env has its episode length
(docking: the ``episode_length`` attribute) in :data:`EPISODE_LENGTHS`.
"""

from __future__ import annotations

from lmtcfe_jax.envs.base import register_with_brax
from lmtcfe_jax.envs.docking import EPISODE_LENGTH as DOCKING_EPISODE_LENGTH
from lmtcfe_jax.envs.docking import DockingEnv, VesselState
from lmtcfe_jax.envs.pendulum import EPISODE_LENGTH, PendulumEnv, PendulumState

_ENVS = {"pendulum": PendulumEnv, "docking": DockingEnv}
EPISODE_LENGTHS = {"pendulum": EPISODE_LENGTH, "docking": DOCKING_EPISODE_LENGTH}
BRAX_NAMES = {"pendulum": "lmtcfe_pendulum", "docking": "lmtcfe_docking"}

# brax is optional (the [train] extra): where it is installed, the envs are registered with it.
register_with_brax({BRAX_NAMES[_name]: _cls for _name, _cls in _ENVS.items()})


def make(name: str, **kwargs):
    """The (unwrapped) environment ``name``; kwargs go to its constructor.

    Wrap it for training with ``brax.envs.training.wrap(env, episode_length=EPISODE_LENGTHS[name])``."""
    if name not in _ENVS:
        raise ValueError(f"unknown environment {name!r}; known: {sorted(_ENVS)}")
    return _ENVS[name](**kwargs)


__all__ = ["BRAX_NAMES", "DOCKING_EPISODE_LENGTH", "DockingEnv", "EPISODE_LENGTH", "EPISODE_LENGTHS",
           "PendulumEnv", "PendulumState", "VesselState", "make"]
