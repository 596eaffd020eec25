"""What the project's pure-JAX Brax envs share."""

from __future__ import annotations

from brax.envs.base import Env


class PureJaxEnv(Env):
    """A Brax env written in plain JAX, with no physics pipeline: fixed observation and
    action sizes (class attributes) and a control step of ``dt`` seconds (``self._dt``)."""

    OBSERVATION_SIZE: int
    ACTION_SIZE: int
    _dt: float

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
