"""What the project's pure-JAX envs share: a Brax-shaped :class:`State` and :class:`PureJaxEnv`
base that stand without brax.

brax is not needed to step, roll out or explain the envs. Its ``State`` and ``Env`` are
mirrored here (the same fields and properties), so brax's wrappers
(``brax.envs.training.wrap``) and PPO (``pip install 'lmtcfe-jax[train]'``) take these envs as
they are. Where brax is installed, :func:`register_with_brax` makes :class:`PureJaxEnv` a
(virtual) subclass of ``brax.envs.Env`` and registers the envs by name
(``brax.envs.get_environment("lmtcfe_pendulum")``); :mod:`lmtcfe_jax.envs` calls it on import.
"""

from __future__ import annotations

import abc
import contextlib
import importlib.util
import io
import warnings
from typing import Any, Dict

import jax
from flax import struct


@struct.dataclass
class State:
    """Env state for training and inference: the fields of ``brax.envs.base.State``.

    ``pipeline_state`` is the env's physical state (e.g. a ``PendulumState``), which Brax's
    ``AutoResetWrapper`` restores on reset together with ``obs``."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: Dict[str, jax.Array] = struct.field(default_factory=dict)
    info: Dict[str, Any] = struct.field(default_factory=dict)


class PureJaxEnv(abc.ABC):
    """An env written in plain JAX with brax's ``Env`` interface and no physics pipeline:
    fixed observation and action sizes (class attributes) and a control step of ``dt``
    seconds (``self._dt``)."""

    OBSERVATION_SIZE: int
    ACTION_SIZE: int
    _dt: float

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """The initial state from the reset distribution."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """One control step with the normalised action."""

    @property
    def observation_size(self) -> int:
        return self.OBSERVATION_SIZE

    @property
    def action_size(self) -> int:
        return self.ACTION_SIZE

    @property
    def backend(self) -> str:
        return "jax"

    @property
    def dt(self) -> float:
        return self._dt

    @property
    def unwrapped(self) -> "PureJaxEnv":
        return self


def quiet_brax_envs():
    """``brax.envs``, imported with stdout silenced (mujoco prints "Failed to import warp"
    lines when the optional warp package is absent), or None where brax is not installed
    or does not import on this stack (with a warning)."""
    if importlib.util.find_spec("brax") is None:
        return None
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from brax import envs as brax_envs
    except (ImportError, AttributeError) as err:  # e.g. a brax older than this jax
        warnings.warn(f"brax is installed but does not import ({err!r}); the lmtcfe envs are "
                      "not registered with brax", RuntimeWarning, stacklevel=2)
        return None
    return brax_envs


def register_with_brax(names: dict[str, type]) -> bool:
    """Where brax is installed: make :class:`PureJaxEnv` a virtual subclass of
    ``brax.envs.Env`` and register each env class under its brax name (``{name: cls}``).
    Returns whether brax was there."""
    brax_envs = quiet_brax_envs()
    if brax_envs is None:
        return False
    brax_envs.Env.register(PureJaxEnv)
    for name, cls in names.items():
        brax_envs.register_environment(name, cls)
    return True
