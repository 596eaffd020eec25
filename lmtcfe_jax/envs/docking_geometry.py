"""Poses behind the docking observations, and whether observations are a real pose's.

The berth pose is known, so the berth-relative observations (x̃, ỹ, ψ̃) (features 0–2 of
:class:`~lmtcfe_jax.envs.docking.DockingEnv`) fix the vessel's pose η = (x, y, ψ)
(:func:`docking_pose`, the inverse of :meth:`DockingEnv.berth_error`). The obstacle
observations (d_obs, ψ̃_obs) (features 3, 4) are then what the harbour gives at that pose
(:func:`docking_obstacle_observations`); a point of the 8-feature space is physically
consistent where they agree (:func:`docking_pose_feasibility`), and :class:`DockingPose`
is the feasibility projection that makes them agree.

The pose view (``views.get("docking", "pose")``) explains the vessel in its independent
coordinates instead: (x̃, ỹ, ψ̃, u, v, r), every point a real pose.
:func:`pose_view_to_observation` gives the 8 observations there (d_obs, ψ̃_obs from the
harbour exactly as :meth:`DockingEnv.observe` does), :func:`pose_view_from_observation`
drops d_obs, ψ̃_obs, and :func:`docking_pose_clearance` says whether the hull at a pose is
clear of walls, quay and obstacles.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.compilation import jit
from lmtcfe_jax.envs.docking import hull_in_world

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
        obs = jnp.stack(self.env.obstacle_observations(eta), -1)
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
    key = id(env)
    if key not in _OBSTACLE_CACHE:
        _OBSTACLE_CACHE[key] = (env, jit(lambda e: jnp.stack(env.obstacle_observations(e), -1)))
    return np.asarray(_OBSTACLE_CACHE[key][1](jnp.asarray(eta, jnp.float32)))


_OBSTACLE_CACHE: dict = {}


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


POSE_VIEW_NAMES = ("x_berth", "y_berth", "psi_berth", "u", "v", "r")
POSE_VIEW_UNITS = ("m", "m", "rad", "m/s", "m/s", "rad/s")
_POSE_OBSTACLE = slice(3, 5)   # d_obs, ψ̃_obs: the observations the pose view leaves out


def pose_view_to_observation(env):
    """Jit-able map of pose-view points (..., 6) = (x̃, ỹ, ψ̃, u, v, r) to the env's 8
    observations (..., 8): x̃, ỹ, ψ̃ and u, v, r as given, d_obs and ψ̃_obs those of
    :meth:`DockingEnv.observe` at the pose η that x̃, ỹ, ψ̃ describe (:func:`docking_pose`).

    x̃, ỹ, ψ̃ pass through rather than being recomputed from η, so that
    ``to_observation(from_observation(obs))`` returns a real observation's first three
    features bit for bit (recomputing them would add float32 round-off); ψ̃ = π, which the
    env writes as −π, is the one point where the two differ."""
    berth = jnp.asarray(env.berth, jnp.float32)

    def to_observation(x):
        x = jnp.asarray(x, jnp.float32)
        eta = _pose(berth, x[..., 0], x[..., 1], x[..., 2], jnp)
        d_obs, bearing = env.obstacle_observations(eta)
        return jnp.concatenate([x[..., :3], d_obs[..., None], bearing[..., None], x[..., 3:]], -1)

    return to_observation


def pose_view_from_observation(obs):
    """The env's observations (..., 8) -> pose-view points (..., 6): d_obs, ψ̃_obs dropped."""
    obs = jnp.asarray(obs)
    return jnp.concatenate([obs[..., :_POSE_OBSTACLE.start], obs[..., _POSE_OBSTACLE.stop:]], -1)


_CLEARANCE_CACHE: dict = {}


def docking_pose_clearance(env, x):
    """Whether the hull is clear of walls, quay and obstacles at pose-view points x (..., 6)
    (only x̃, ỹ, ψ̃ are read; velocities do not matter). Jit-able; jitted once per env.

    The rule is :meth:`DockingEnv.status`'s collision rule at the pose η of x̃, ỹ, ψ̃: not
    clear where d_obs <= ``collision_distance``, the vessel's origin is outside the basin or
    the pose is not finite. It adds one case the env's rule misses because d_obs is the
    distance to an obstacle's outline: a hull lying wholly inside an obstacle rectangle (the
    3 m × 0.72 m hull fits inside the 1.7 m × 5 m moored vessel). A rolled-out vessel never
    gets there without touching the outline first (a collision, ending the episode), but a
    counterfactual's pose can.

    Returns (clearance (...,) m, clear (...,) bool): the clearance is d_obs where the hull is
    in open water, 0 where it is inside an obstacle or outside the basin, NaN where the pose
    is not finite."""
    key = id(env)
    if key not in _CLEARANCE_CACHE:
        _CLEARANCE_CACHE[key] = (env, jit(_clearance_program(env)))
    return _CLEARANCE_CACHE[key][1](x)


def _clearance_program(env):
    berth = jnp.asarray(env.berth, jnp.float32)
    corners = jnp.asarray(env.corners)
    rectangles = jnp.asarray(np.asarray(env.harbour["obstacles"], np.float32).reshape(-1, 4))
    basin_lower, basin_upper = jnp.asarray(env.basin_lower), jnp.asarray(env.basin_upper)
    collision_distance = env.collision_distance

    def one(eta):
        d_obs, _ = env.nearest_obstacle(eta)
        hull = hull_in_world(corners, eta)                                  # (4, 2)
        # A hull corner strictly inside a rectangle: with no edge crossing its outline
        # (d_obs > 0) the whole hull is inside it.
        inside = jnp.any((hull[:, None, 0] > rectangles[None, :, 0]) & (hull[:, None, 0] < rectangles[None, :, 2])
                         & (hull[:, None, 1] > rectangles[None, :, 1]) & (hull[:, None, 1] < rectangles[None, :, 3]))
        outside = jnp.any(eta[:2] < basin_lower) | jnp.any(eta[:2] > basin_upper)
        finite = jnp.all(jnp.isfinite(eta))
        clear = ~((d_obs <= collision_distance) | outside | inside) & finite
        clearance = jnp.where(inside | outside, 0.0, d_obs)
        return jnp.where(finite, clearance, jnp.nan), clear

    def program(x):
        x = jnp.asarray(x, jnp.float32)
        eta = _pose(berth, x[..., 0], x[..., 1], x[..., 2], jnp)
        clearance, clear = jax.vmap(one)(eta.reshape(-1, 3))
        shape = eta.shape[:-1]
        return clearance.reshape(shape), clear.reshape(shape)

    return program


__all__ = ["DOCKING_POSE_TOLERANCE", "DockingPose", "POSE_VIEW_NAMES", "POSE_VIEW_UNITS",
           "docking_obstacle_observations", "docking_pose", "docking_pose_clearance",
           "docking_pose_feasibility", "pose_view_from_observation", "pose_view_to_observation"]
