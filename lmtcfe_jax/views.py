"""Feature views: the coordinates a controller is explained in.

A counterfactual says "had the state been Δs different"; which coordinates *s* are is a
choice. A :class:`FeatureView` maps its ``k`` features to the policy's observation and back,
so the black box explained in that view is ``policy ∘ view.to_observation``.

The pendulum (observation (cos θ, sin θ, θ̇)) has two views:

* ``"xy"``: (cos θ, sin θ, θ̇), the observation itself (identity maps);
* ``"theta"``: (θ, θ̇) with θ ∈ [−π, π] (0 = upright); ``from_observation`` takes
  θ = atan2(sin θ, cos θ).

The docking vessel (:mod:`lmtcfe_jax.envs.docking`) has two views:

* ``"obs"`` (its default): its 8 observations (x̃, ỹ, ψ̃, d_obs, ψ̃_obs, u, v, r)
  themselves, in m, rad, m/s and rad/s, with bounds over the 40 m × 30 m basin (x̃, ỹ
  within its diagonal, d_obs up to half its width) and the vessel's speed range (top surge
  speed 1.31 m/s; sway and yaw rate under full lateral thrust and turning moment about
  0.4 m/s and 1.26 rad/s, with margin). Most of its points are no real situation: d_obs and
  ψ̃_obs are set by the pose, not free;
* ``"pose"``: the vessel's independent coordinates (x̃, ỹ, ψ̃, u, v, r), the pose relative
  to the berth and the velocities, with the obs view's bounds; ``to_observation`` computes
  d_obs and ψ̃_obs from the pose with the harbour of ``envs.make("docking")``
  (:func:`lmtcfe_jax.envs.docking_geometry.pose_view_to_observation`), so every point is a
  real pose (whether its hull is clear of the obstacles:
  :func:`~lmtcfe_jax.envs.docking_geometry.docking_pose_clearance`). It is built on first
  use (it makes the env).

``get("pendulum", "theta")`` returns a view; ``get("docking")`` the env's default view
(:data:`DEFAULT_VIEWS`); ``names("docking")`` lists ``["obs", "pose"]``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class FeatureView:
    """Features of one view of an environment's state.

    Attributes:
      name: the view's name.
      feature_names, feature_units: (k,) strings.
      to_observation: jit-able (B, k) features -> (B, obs_size) observations.
      from_observation: jit-able (B, obs_size) observations -> (B, k) features.
      lower, upper: (k,) bounds of the features over the state space (for explanations'
        input bounds), float32 arrays.
    """

    name: str
    feature_names: tuple[str, ...]
    feature_units: tuple[str, ...]
    to_observation: Callable[[jax.Array], jax.Array]
    from_observation: Callable[[jax.Array], jax.Array]
    lower: np.ndarray
    upper: np.ndarray

    @property
    def num_features(self) -> int:
        return len(self.feature_names)

    def black_box(self, policy: Callable[[jax.Array], jax.Array]) -> Callable[[jax.Array], jax.Array]:
        """``policy ∘ to_observation``: (B, k) features -> the policy's (B, n) actions."""
        to_obs = self.to_observation

        def f(x):
            return policy(to_obs(x))

        return f


def _identity(x):
    return jnp.asarray(x)


def _theta_to_obs(x):
    x = jnp.asarray(x)
    return jnp.stack([jnp.cos(x[..., 0]), jnp.sin(x[..., 0]), x[..., 1]], axis=-1)


def _obs_to_theta(obs):
    obs = jnp.asarray(obs)
    return jnp.stack([jnp.arctan2(obs[..., 1], obs[..., 0]), obs[..., 2]], axis=-1)


_MAX_SPEED = 8.0  # Pendulum-v1's velocity clip

_DOCKING_NAMES = ("x_berth", "y_berth", "psi_berth", "d_obs", "psi_obs", "u", "v", "r")
_DOCKING_UNITS = ("m", "m", "rad", "m", "rad", "m/s", "m/s", "rad/s")
_DOCKING_BOUND = np.array([50.0, 50.0, np.pi, 15.0, np.pi, 1.4, 1.0, 1.5], np.float32)

_VIEWS = {
    ("pendulum", "xy"): FeatureView(
        name="xy", feature_names=("cos_theta", "sin_theta", "theta_dot"),
        feature_units=("", "", "rad/s"), to_observation=_identity, from_observation=_identity,
        lower=np.array([-1.0, -1.0, -_MAX_SPEED], np.float32),
        upper=np.array([1.0, 1.0, _MAX_SPEED], np.float32)),
    ("pendulum", "theta"): FeatureView(
        name="theta", feature_names=("theta", "theta_dot"), feature_units=("rad", "rad/s"),
        to_observation=_theta_to_obs, from_observation=_obs_to_theta,
        lower=np.array([-np.pi, -_MAX_SPEED], np.float32),
        upper=np.array([np.pi, _MAX_SPEED], np.float32)),
    ("docking", "obs"): FeatureView(
        name="obs", feature_names=_DOCKING_NAMES, feature_units=_DOCKING_UNITS,
        to_observation=_identity, from_observation=_identity,
        lower=np.where(np.arange(8) == 3, 0.0, -_DOCKING_BOUND).astype(np.float32),
        upper=_DOCKING_BOUND.copy()),
}
DEFAULT_VIEWS = {"pendulum": "xy", "docking": "obs"}


def _docking_pose_view() -> FeatureView:
    # Imported here: the view needs the env (its harbour), which views need not import.
    from lmtcfe_jax import envs
    from lmtcfe_jax.envs import docking_geometry as geometry
    pose_features = np.array([0, 1, 2, 5, 6, 7])   # the obs view's features the pose view keeps
    obs_view = _VIEWS[("docking", "obs")]
    return FeatureView(
        name="pose", feature_names=geometry.POSE_VIEW_NAMES, feature_units=geometry.POSE_VIEW_UNITS,
        to_observation=geometry.pose_view_to_observation(envs.make("docking")),
        from_observation=geometry.pose_view_from_observation,
        lower=obs_view.lower[pose_features].copy(), upper=obs_view.upper[pose_features].copy())


# Views built on first use by get() and kept in _VIEWS (one object, so jit caches hold).
_LAZY_VIEWS: dict[tuple[str, str], Callable[[], FeatureView]] = {("docking", "pose"): _docking_pose_view}


def get(env: str, view: str | None = None) -> FeatureView:
    """The feature view ``view`` of environment ``env`` (``get("pendulum", "xy")``); without
    ``view``, the env's default view (:data:`DEFAULT_VIEWS`)."""
    if view is None and env in DEFAULT_VIEWS:
        view = DEFAULT_VIEWS[env]
    if (env, view) not in _VIEWS and (env, view) in _LAZY_VIEWS:
        _VIEWS[(env, view)] = _LAZY_VIEWS[(env, view)]()
    if (env, view) not in _VIEWS:
        known = names(env)
        raise ValueError(f"no view {view!r} of {env!r}; known: {known or sorted({e for e, _ in _VIEWS})}")
    return _VIEWS[(env, view)]


def names(env: str) -> list[str]:
    """The views of ``env``."""
    return list(dict.fromkeys(v for e, v in [*_VIEWS, *_LAZY_VIEWS] if e == env))


__all__ = ["DEFAULT_VIEWS", "FeatureView", "get", "names"]
