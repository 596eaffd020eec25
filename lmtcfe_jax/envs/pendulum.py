"""Gymnasium's Pendulum-v1 as a pure-JAX Brax environment.

Dynamics, reward, reset distribution and clipping follow
``gymnasium/envs/classic_control/pendulum.py`` (gymnasium 1.x) exactly:

* state (θ, θ̇); θ is not wrapped (as in gymnasium), θ̇ is clipped to ±``max_speed``;
* ``θ̇' = clip(θ̇ + (3 g / (2 l) sin θ + 3 / (m l²) u) dt, ±max_speed)``, ``θ' = θ + θ̇' dt``;
* reward ``−(angle_normalize(θ)² + 0.1 θ̇² + 0.001 u²)`` on the state *before* the step
  and the clipped torque ``u``;
* observation ``(cos θ, sin θ, θ̇)``;
* reset θ ~ U(−π, π), θ̇ ~ U(−1, 1); the environment never terminates (``done`` is always
  0.0) and episodes end after :data:`EPISODE_LENGTH` = 200 steps, gymnasium's TimeLimit,
  which Brax's ``EpisodeWrapper`` (``brax.envs.training.wrap(env, episode_length=200)``)
  provides.

**Action scaling.** The Brax action is normalised: ``action ∈ [−1, 1]`` (clipped to it)
is the torque ``u = max_torque · action`` N·m, so ``action = ±1`` is gymnasium's ±2 N·m.
This is what PPO's tanh-squashed policy produces. :meth:`PendulumEnv.step_torque` takes the
torque in N·m directly (clipped to ±max_torque like gymnasium).

The physical state lives in ``State.pipeline_state`` (a :class:`PendulumState`) because
Brax's ``AutoResetWrapper`` restores only ``pipeline_state`` and ``obs`` on reset.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from lmtcfe_jax.envs.base import PureJaxEnv, State

EPISODE_LENGTH = 200  # gymnasium's TimeLimit for Pendulum-v1


@struct.dataclass
class PendulumState:
    """The physical state: angle θ (rad, unwrapped, 0 = upright) and angular velocity θ̇ (rad/s)."""

    theta: jax.Array
    theta_dot: jax.Array


def angle_normalize(x):
    """Angle wrapped to [−π, π), as gymnasium's ``angle_normalize``."""
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


def observation(theta, theta_dot):
    """(…,) θ, θ̇ -> (…, 3) observation (cos θ, sin θ, θ̇)."""
    return jnp.stack([jnp.cos(theta), jnp.sin(theta), theta_dot], axis=-1)


class PendulumEnv(PureJaxEnv):
    """Pendulum-v1 (swing up and balance) with normalised actions in [−1, 1]."""

    OBSERVATION_SIZE = 3
    ACTION_SIZE = 1

    def __init__(self, g: float = 10.0, max_speed: float = 8.0, max_torque: float = 2.0,
                 dt: float = 0.05, m: float = 1.0, l: float = 1.0):  # noqa: E741
        self.g = float(g)
        self.max_speed = float(max_speed)
        self.max_torque = float(max_torque)
        self._dt = float(dt)
        self.m = float(m)
        self.l = float(l)

    # ------------------------------------------------------------------ Brax API
    def reset(self, rng: jax.Array) -> State:
        k_theta, k_dot = jax.random.split(rng)
        dtype = jnp.result_type(float)
        theta = jax.random.uniform(k_theta, (), dtype, -jnp.pi, jnp.pi)
        theta_dot = jax.random.uniform(k_dot, (), dtype, -1.0, 1.0)
        return self.state_from(theta, theta_dot)

    def step(self, state: State, action: jax.Array) -> State:
        """One step with the normalised action (shape (1,), in [−1, 1]; torque = max_torque · action)."""
        a = jnp.clip(jnp.asarray(action), -1.0, 1.0)
        return self.step_torque(state, a * self.max_torque)

    def step_torque(self, state: State, torque: jax.Array) -> State:
        """One step with the torque in N·m (shape (1,); clipped to ±max_torque)."""
        ps = state.pipeline_state
        th, thdot = ps.theta, ps.theta_dot
        # The torque keeps its own dtype (float32 from a policy), as gymnasium's float32
        # action does: 3u/(m l²) and 0.001u² are then computed in float32 there and here.
        u = jnp.clip(jnp.asarray(torque), -self.max_torque, self.max_torque)
        u = jnp.reshape(u, (-1,))[0] if u.ndim else u
        costs = angle_normalize(th) ** 2 + 0.1 * thdot ** 2 + 0.001 * u ** 2
        newthdot = thdot + (3 * self.g / (2 * self.l) * jnp.sin(th)
                            + 3.0 / (self.m * self.l ** 2) * u) * self._dt
        newthdot = jnp.clip(newthdot, -self.max_speed, self.max_speed)
        newth = th + newthdot * self._dt
        new = PendulumState(theta=newth, theta_dot=newthdot)
        return state.replace(pipeline_state=new, obs=observation(newth, newthdot),
                             reward=(-costs).astype(state.reward.dtype),
                             done=jnp.zeros_like(state.done))

    def state_from(self, theta, theta_dot) -> State:
        """A Brax ``State`` at the given (scalar) θ and θ̇, e.g. to mirror a gymnasium state."""
        dtype = jnp.result_type(float)
        theta, theta_dot = jnp.asarray(theta, dtype), jnp.asarray(theta_dot, dtype)
        return State(pipeline_state=PendulumState(theta=theta, theta_dot=theta_dot),
                     obs=observation(theta, theta_dot), reward=jnp.zeros((), dtype),
                     done=jnp.zeros((), jnp.float32), metrics={}, info={})
