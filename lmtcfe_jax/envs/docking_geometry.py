"""Poses behind the docking observations, and whether observations are a real pose's.

The berth pose is known, so the berth-relative observations (x̃, ỹ, ψ̃) (features 0–2 of
:class:`~lmtcfe_jax.envs.docking.DockingEnv`) fix the vessel's pose η = (x, y, ψ)
(:func:`docking_pose`, the inverse of :meth:`DockingEnv.berth_error`). The obstacle
observations (d_obs, ψ̃_obs) (features 3, 4) are then what the harbour gives at that pose
(:func:`docking_obstacle_observations`); a point of the 8-feature space is physically
consistent where they agree (:func:`docking_pose_feasibility`), and :class:`DockingPose`
is the feasibility projection that makes them agree.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.envs.docking import VesselState

DOCKING_POSE_TOLERANCE = (0.05, 0.05)   # m, rad: |d_obs|, |ψ̃_obs| mismatch still feasible


def docking_pose(berth, x_rel, y_rel, psi_rel) -> np.ndarray:
    """Vessel poses η = (x, y, ψ) (..., 3) whose berth-relative observations are
    (x̃, ỹ, ψ̃): ψ = ψ_berth − ψ̃ and position = berth − R(ψ) (x̃, ỹ) (the inverse of
    :meth:`DockingEnv.berth_error`). ``berth``: (x, y, ψ) (3,); float64."""
    b = np.asarray(berth, np.float64)
    x_rel, y_rel, psi_rel = (np.asarray(a, np.float64) for a in (x_rel, y_rel, psi_rel))
    return np.asarray(_pose(b, x_rel, y_rel, psi_rel, np))


def _pose(b, x_rel, y_rel, psi_rel, xp):
    """docking_pose with the array module ``xp`` (numpy, or jax.numpy inside the solver)."""
    psi = xp.arctan2(xp.sin(b[2] - psi_rel), xp.cos(b[2] - psi_rel))
    c, s = xp.cos(psi), xp.sin(psi)
    return xp.stack([b[0] - (c * x_rel - s * y_rel), b[1] - (s * x_rel + c * y_rel), psi], -1)


@dataclasses.dataclass(frozen=True, eq=False)
class DockingPose:
    """Feasibility projection of the docking observations: d_obs and ψ̃_obs (features 3, 4)
    must be what the harbour gives at the pose that x̃, ỹ, ψ̃ (features 0–2) describe. The
    projection keeps x̃, ỹ, ψ̃ (clipped into the box) and sets d_obs, ψ̃_obs from the pose:
    a retraction onto the consistent states, not a nearest point; NaN where the pose's
    obstacle observations fall outside the box or the pose leaves the basin. Hashed by
    identity (it holds the env)."""

    env: Any

    def _obstacle(self, x):
        b = jnp.asarray(self.env.berth, jnp.float32)
        eta = _pose(b, x[..., 0], x[..., 1], x[..., 2], jnp)
        flat = eta.reshape(-1, 3)
        obs = _observe_at_rest(self.env)(flat)[:, 3:5].reshape(eta.shape[:-1] + (2,))
        inside = jnp.all((eta[..., :2] >= jnp.asarray(self.env.basin_lower))
                         & (eta[..., :2] <= jnp.asarray(self.env.basin_upper)), -1)
        return obs, inside

    def residual(self, states):
        """max(|Δd_obs| m, |Δψ̃_obs| rad) to the pose's obstacle observations; inf outside
        the basin: (..., 8) -> (...)."""
        obs, inside = self._obstacle(states)
        d_err = jnp.abs(obs[..., 0] - states[..., 3])
        psi_err = jnp.abs(jnp.arctan2(jnp.sin(obs[..., 1] - states[..., 4]), jnp.cos(obs[..., 1] - states[..., 4])))
        return jnp.where(inside, jnp.maximum(d_err, psi_err), jnp.inf)

    def tighten(self, lower, upper):
        """The box itself: a valid (loose) bounding box of the consistent states in it."""
        return lower, upper

    def project(self, point, lower, upper):
        """(8,) point -> (8,) consistent point in [lower, upper], or NaN where none is."""
        x = jnp.clip(point, lower, upper)
        obs, inside = self._obstacle(x)
        x = x.at[3:5].set(obs)
        ok = inside & jnp.all((x >= lower) & (x <= upper))
        return jnp.where(ok, x, jnp.nan)


def docking_obstacle_observations(env, eta) -> np.ndarray:
    """(d_obs m, ψ̃_obs rad) (..., 2) the env's geometry gives at poses η (..., 3)."""
    eta = np.asarray(eta, np.float32)
    shape = eta.shape[:-1]
    flat = jnp.asarray(eta.reshape(-1, 3))
    obs = _observe_at_rest(env, jitted=True)(flat)
    return np.asarray(obs)[:, 3:5].reshape(shape + (2,))


_OBSERVE_CACHE: dict = {}


def _observe_at_rest(env, jitted: bool = False):
    """Observations at poses (P, 3) -> (P, 8), at rest; jitted once per env for host calls."""
    key = id(env)
    if key not in _OBSERVE_CACHE:
        def f(eta):
            return jax.vmap(lambda e: env.observe(VesselState(eta=e, nu=jnp.zeros(3, jnp.float32))))(eta)
        _OBSERVE_CACHE[key] = (env, f, jax.jit(f))
    return _OBSERVE_CACHE[key][2 if jitted else 1]


def docking_pose_feasibility(env, x, tolerance=DOCKING_POSE_TOLERANCE):
    """Physical consistency of observations x (..., 8): the pose reconstructed from
    (x̃, ỹ, ψ̃) (:func:`docking_pose`) must reproduce (d_obs, ψ̃_obs) within ``tolerance``
    (m, rad) and lie inside the basin. Returns (feasible (...,) bool, pose (..., 3),
    error (..., 2) = |d_obs mismatch| m, |ψ̃_obs mismatch| rad (wrapped)); NaN rows are
    infeasible."""
    x = np.asarray(x, np.float64)
    finite = np.all(np.isfinite(x), axis=-1)
    xs = np.where(finite[..., None], x, 0.0)
    pose = docking_pose(env.berth, xs[..., 0], xs[..., 1], xs[..., 2])
    geo = docking_obstacle_observations(env, pose).astype(np.float64)
    err = np.stack([np.abs(geo[..., 0] - xs[..., 3]),
                    np.abs(np.angle(np.exp(1j * (geo[..., 1] - xs[..., 4]))))], -1)
    inside = np.all((pose[..., :2] >= env.basin_lower) & (pose[..., :2] <= env.basin_upper), -1)
    feasible = finite & inside & (err[..., 0] <= tolerance[0]) & (err[..., 1] <= tolerance[1])
    pose = np.where(finite[..., None], pose, np.nan)
    err = np.where(finite[..., None], err, np.nan)
    return feasible, pose, err


__all__ = ["DOCKING_POSE_TOLERANCE", "DockingPose", "docking_obstacle_observations", "docking_pose",
           "docking_pose_feasibility"]
