"""Docking the ReVolt-class vessel at a berth in a harbour basin, as a pure-JAX Brax env.

The vessel is :mod:`lmtcfe_jax.envs.vessel` (3-DOF Fossen model, bow tunnel thruster, two
stern azimuths, RK4 substeps). The harbour is data (``configs/docking.yaml``, section
``harbour``): quay walls as line segments, obstacles (a pier, a moored vessel) as
rectangles, the berth pose, the start distribution, the success tolerances and the reward
weights. Frame: x north, y east, heading ψ from north towards east.

**Observations** (8, the paper's docking agent, in this order)::

    x̃, ỹ      berth position relative to the vessel, body frame (m)
    ψ̃         berth heading − vessel heading, wrapped to [−π, π) (rad)
    d_obs     distance from the hull (a 3 m × 0.72 m rectangle) to the nearest obstacle
              point, quay walls included (m): exact polygon-segment distance
    ψ̃_obs     bearing of that point from the vessel's origin relative to its heading,
              wrapped (rad); where a stretch of points is equally near (a side parallel to a
              wall) the point is the middle of it
    u, v, r   body velocities (m/s, m/s, rad/s)

**Actions**: 5 in [−1, 1] (Brax ``step``), scaled to (F_bow N, F_port N, α_port rad,
F_stbd N, α_stbd rad); :meth:`DockingEnv.step_command` takes the physical command.

**Reward** (per control step): potential-based progress ``k (Φ(s') − Φ(s))`` with
``Φ = −(d + w_ψ |ψ̃| n + w_U |(u, v)| n + w_r |r| n)``, ``n = exp(−d / near_scale)``
(d the distance to the berth position: approach, then align and slow down near it), a
per-step bonus ``b exp(−d / d_b) exp(−|ψ̃| / ψ_b)`` for being near the berth pose, a time
cost, an effort cost; a collision (hull touching a
wall or obstacle) costs ``collision`` and ends the episode; docking (within the success
tolerances: position, heading, speed, yaw rate) earns ``success`` and ends the episode.
``done`` is float32; episodes are truncated after :data:`EPISODE_LENGTH` steps by Brax's
``EpisodeWrapper``. The physical state is ``State.pipeline_state`` (a :class:`VesselState`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from flax import struct

from lmtcfe_jax.compilation import jit
from lmtcfe_jax.envs import vessel as vs
from lmtcfe_jax.envs.base import PureJaxEnv, State

CONFIG_PATH = Path(__file__).resolve().parents[2] / "configs" / "docking.yaml"
EPISODE_LENGTH = 400
TIE_TOLERANCE = 1e-3  # m: obstacle points this close to the nearest distance count as nearest
OBSERVATION_NAMES = ("x_berth", "y_berth", "psi_berth", "d_obs", "psi_obs", "u", "v", "r")
OBSERVATION_UNITS = ("m", "m", "rad", "m", "rad", "m/s", "m/s", "rad/s")

# The harbour of configs/docking.yaml, so that the env works from an installed package too.
DEFAULT_HARBOUR: dict[str, Any] = {
    "dt": 0.25, "substeps": 4,
    "walls": [[[0.0, 0.0], [40.0, 0.0]], [[40.0, 0.0], [40.0, 30.0]],
              [[40.0, 30.0], [0.0, 30.0]], [[0.0, 30.0], [0.0, 0.0]]],
    "obstacles": [[33.0, 19.0, 40.0, 20.0], [38.0, 6.0, 39.7, 11.0]],
    "berth": [38.64, 15.0, 1.5707963],
    "start": {"x": [25.0, 33.0], "y": [7.0, 23.0], "heading_noise": 0.7854,
              "surge": [0.0, 0.3], "min_clearance": 1.5},
    "success": {"distance": 0.5, "heading": 0.17453293, "speed": 0.1, "yaw_rate": 0.05},
    "reward": {"progress": 1.0, "heading": 1.0, "speed": 2.0, "yaw_rate": 2.0,
               "near_scale": 2.0, "dock_bonus": 0.1, "bonus_distance": 0.5, "bonus_heading": 0.2,
               "time": 0.005, "effort": 0.002, "collision": 20.0, "success": 50.0},
}


def load_harbour(path: str | Path | None = None) -> dict[str, Any]:
    """The ``harbour`` section of a docking config (default ``configs/docking.yaml`` when it
    exists, else :data:`DEFAULT_HARBOUR`)."""
    p = Path(path) if path is not None else CONFIG_PATH
    if path is None and not p.exists():
        return DEFAULT_HARBOUR
    with open(p) as fh:
        return yaml.safe_load(fh)["harbour"]


@struct.dataclass
class VesselState:
    """η = (x north, y east, ψ) (3,) and ν = (u, v, r) (3,)."""

    eta: jax.Array
    nu: jax.Array


def wrap_angle(a):
    """Angle wrapped to [−π, π)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def obstacle_segments(harbour: dict[str, Any]) -> np.ndarray:
    """(S, 2, 2) line segments of the walls and of every obstacle rectangle's 4 sides."""
    segs = [np.asarray(w, np.float64) for w in harbour["walls"]]
    for x0, y0, x1, y1 in harbour["obstacles"]:
        c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        segs += [np.array([c[i], c[(i + 1) % 4]]) for i in range(4)]
    return np.stack(segs).astype(np.float32)


def _point_segment(p, a, b):
    """Distance from points p (..., 2) to segments a-b (..., 2) and the nearest points."""
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    q = a + t[..., None] * ab
    return jnp.linalg.norm(p - q, axis=-1), q


def _cross(o, a, b):
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def hull_in_world(corners, eta):
    """Hull corners (4, 2) body frame -> world frame for η (3,)."""
    c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
    rot = jnp.array([[c, -s], [s, c]])
    return eta[:2] + corners @ rot.T


def nearest_obstacle(corners, segments, eta):
    """(d_obs, nearest obstacle point (2,)): exact distance between the hull rectangle and the
    obstacle segments (0 where an edge crosses a segment); the point is the mean of the
    candidate obstacle points within :data:`TIE_TOLERANCE` of the minimum."""
    hull = hull_in_world(corners, eta)
    p0, p1 = hull, jnp.roll(hull, -1, axis=0)              # (4, 2) hull edges
    q0, q1 = segments[:, 0], segments[:, 1]                 # (S, 2)
    P0, P1 = p0[:, None], p1[:, None]                       # (4, 1, 2)
    Q0, Q1 = q0[None], q1[None]                             # (1, S, 2)
    d1, n1 = _point_segment(P0, Q0, Q1)                     # hull corner to segment
    d2, n2 = _point_segment(P1, Q0, Q1)
    d3, _ = _point_segment(Q0, P0, P1)                      # segment end to hull edge
    d4, _ = _point_segment(Q1, P0, P1)
    shape = d1.shape
    n3, n4 = jnp.broadcast_to(Q0, shape + (2,)), jnp.broadcast_to(Q1, shape + (2,))
    # proper crossing of a hull edge and a segment
    c1, c2 = _cross(P0, P1, Q0), _cross(P0, P1, Q1)
    c3, c4 = _cross(Q0, Q1, P0), _cross(Q0, Q1, P1)
    crossing = (c1 * c2 < 0) & (c3 * c4 < 0)
    d = jnp.stack([d1, d2, d3, d4], -1)                     # (4, S, 4)
    pts = jnp.stack([n1, n2, n3, n4], -2)                   # (4, S, 4, 2)
    d = jnp.where(crossing[..., None], 0.0, d)
    dmin = jnp.min(d)
    # Where several points are (equally) nearest, e.g. a hull side parallel to a wall, the
    # nearest point is their mean: the middle of the nearest stretch, not an arbitrary end.
    w = (d <= dmin + TIE_TOLERANCE).astype(d.dtype)
    point = jnp.einsum("...,...k->k", w, pts) / jnp.sum(w)
    return dmin, point


class DockingEnv(PureJaxEnv):
    """Dock at the berth of the harbour (``harbour`` dict or config path; see module doc)."""

    OBSERVATION_SIZE = 8
    ACTION_SIZE = 5

    def __init__(self, harbour: dict[str, Any] | str | Path | None = None,
                 params: vs.VesselParams | None = None):
        h = harbour if isinstance(harbour, dict) else load_harbour(harbour)
        self.harbour = h
        self.params = params or vs.VesselParams()
        self._dt = float(h["dt"])
        self.substeps = int(h["substeps"])
        self.segments = obstacle_segments(h)
        self.corners = vs.hull_corners(self.params)
        self.berth = np.asarray(h["berth"], np.float32)
        walls = np.asarray(h["walls"], np.float32).reshape(-1, 2)
        self.basin_lower, self.basin_upper = walls.min(0), walls.max(0)
        self.start = h["start"]
        self.success_tol = {k: float(v) for k, v in h["success"].items()}
        self.reward_cfg = {k: float(v) for k, v in h["reward"].items()}
        self.collision_distance = float(h.get("collision_distance", 0.0))
        self.action_scale = tuple(float(s) for s in vs.ACTION_SCALE)
        self.action_names, self.action_units = vs.ACTION_NAMES, vs.ACTION_UNITS
        self.observation_names, self.observation_units = OBSERVATION_NAMES, OBSERVATION_UNITS
        self.episode_length = EPISODE_LENGTH

    # ---------------------------------------------------------------- geometry
    def nearest_obstacle(self, eta):
        return nearest_obstacle(jnp.asarray(self.corners), jnp.asarray(self.segments), eta)

    def berth_error(self, eta):
        """(distance, ψ̃, (x̃, ỹ) body frame) of the berth relative to the vessel."""
        b = jnp.asarray(self.berth)
        delta = b[:2] - eta[:2]
        c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
        rel = jnp.stack([c * delta[0] + s * delta[1], -s * delta[0] + c * delta[1]])
        return jnp.linalg.norm(delta), wrap_angle(b[2] - eta[2]), rel

    def observe(self, ps: VesselState):
        """The 8 observations of a (single) vessel state."""
        eta, nu = ps.eta, ps.nu
        _, psi_err, rel = self.berth_error(eta)
        d_obs, q = self.nearest_obstacle(eta)
        delta = q - eta[:2]
        c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
        bearing = jnp.arctan2(-s * delta[0] + c * delta[1], c * delta[0] + s * delta[1])
        return jnp.concatenate([rel, psi_err[None], d_obs[None], wrap_angle(bearing)[None], nu])

    def potential(self, ps: VesselState):
        w = self.reward_cfg
        d, psi_err, _ = self.berth_error(ps.eta)
        near = jnp.exp(-d / w["near_scale"])
        speed = jnp.sqrt(ps.nu[0] ** 2 + ps.nu[1] ** 2 + 1e-12)
        return -(d + near * (w["heading"] * jnp.abs(psi_err) + w["speed"] * speed
                             + w["yaw_rate"] * jnp.abs(ps.nu[2])))

    def status(self, ps: VesselState):
        """(docked, collided) as float32 for a vessel state."""
        tol = self.success_tol
        d, psi_err, _ = self.berth_error(ps.eta)
        speed = jnp.sqrt(ps.nu[0] ** 2 + ps.nu[1] ** 2)
        docked = ((d <= tol["distance"]) & (jnp.abs(psi_err) <= tol["heading"])
                  & (speed <= tol["speed"]) & (jnp.abs(ps.nu[2]) <= tol["yaw_rate"]))
        d_obs, _ = self.nearest_obstacle(ps.eta)
        outside = jnp.any(ps.eta[:2] < jnp.asarray(self.basin_lower)) | jnp.any(
            ps.eta[:2] > jnp.asarray(self.basin_upper))
        collided = (d_obs <= self.collision_distance) | outside | ~jnp.all(jnp.isfinite(ps.eta))
        docked = docked & ~collided
        return docked.astype(jnp.float32), collided.astype(jnp.float32)

    # ---------------------------------------------------------------- Brax API
    def sample_start(self, rng):
        """A vessel state from the start distribution (8 candidates, the first one clear of
        obstacles by ``min_clearance``)."""
        st = self.start
        n = 8
        kx, ky, kpsi, ku = jax.random.split(rng, 4)
        x = jax.random.uniform(kx, (n,), jnp.float32, *st["x"])
        y = jax.random.uniform(ky, (n,), jnp.float32, *st["y"])
        bearing = jnp.arctan2(self.berth[1] - y, self.berth[0] - x)
        noise = float(st["heading_noise"])
        psi = wrap_angle(bearing + jax.random.uniform(kpsi, (n,), jnp.float32, -noise, noise))
        u = jax.random.uniform(ku, (n,), jnp.float32, *st["surge"])
        eta = jnp.stack([x, y, psi], -1)
        d_obs = jax.vmap(lambda e: self.nearest_obstacle(e)[0])(eta)
        ok = d_obs >= float(st["min_clearance"])
        i = jnp.argmax(ok)  # first clear candidate (0 if none)
        nu = jnp.stack([u[i], 0.0, 0.0]).astype(jnp.float32)
        return VesselState(eta=eta[i], nu=nu)

    def reset(self, rng: jax.Array) -> State:
        return self.state_from(self.sample_start(rng))

    def state_from(self, ps: VesselState) -> State:
        """A Brax ``State`` at the (single) vessel state ``ps``."""
        ps = VesselState(eta=jnp.asarray(ps.eta, jnp.float32), nu=jnp.asarray(ps.nu, jnp.float32))
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=ps, obs=self.observe(ps), reward=zero, done=zero,
                     metrics={"success": zero, "collision": zero}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        """One control step with the normalised action (5,) in [−1, 1]."""
        return self.step_command(state, vs.scale_action(action))

    def step_command(self, state: State, command: jax.Array) -> State:
        """One control step with the physical command (F_bow, F_port, α_port, F_stbd, α_stbd)
        (N, N, rad, N, rad), clipped to the thrusters' limits."""
        command = vs.clip_command(jnp.asarray(command, jnp.float32))
        ps = state.pipeline_state
        tau = vs.thrust(self.params, command)
        eta, nu = vs.rk4_step(self.params, ps.eta, ps.nu, tau, self._dt, self.substeps)
        eta = eta.at[2].set(wrap_angle(eta[2]))
        new = VesselState(eta=eta, nu=nu)
        docked, collided = self.status(new)
        w = self.reward_cfg
        d, psi_err, _ = self.berth_error(eta)
        a = command / jnp.asarray(self.action_scale, jnp.float32)
        at_pose = jnp.exp(-d / w["bonus_distance"]) * jnp.exp(-jnp.abs(psi_err) / w["bonus_heading"])
        reward = (w["progress"] * (self.potential(new) - self.potential(ps))
                  + w["dock_bonus"] * at_pose - w["time"] - w["effort"] * jnp.mean(a ** 2)
                  - w["collision"] * collided + w["success"] * docked)
        done = jnp.maximum(docked, collided)
        obs = self.observe(new)
        obs = jnp.where(jnp.isfinite(obs), obs, 0.0)
        metrics = {**state.metrics, "success": docked, "collision": collided}
        return state.replace(pipeline_state=new, obs=obs, reward=reward.astype(jnp.float32),
                             done=done.astype(jnp.float32), metrics=metrics)


def evaluate(env: DockingEnv, command_fn, key, episodes: int, episode_length: int | None = None):
    """Run ``episodes`` episodes from the start distribution; ``command_fn(obs (B, 8), key) ->
    (B, 5)`` physical commands. An episode stops at docking, collision or the time limit.

    Returns a dict of numpy arrays (episodes,): success, collision, steps, final_distance,
    final_heading_error (rad), final_speed, initial eta (episodes, 3)."""
    T = env.episode_length if episode_length is None else int(episode_length)

    @jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))
        init = state.pipeline_state.eta
        zeros = jnp.zeros(episodes, jnp.float32)

        def body(carry, k):
            state, done, success, collision, steps = carry
            new = jax.vmap(env.step_command)(state, command_fn(state.obs, k))
            keep = done[:, None] > 0
            ps = jax.tree.map(lambda a, b: jnp.where(keep if a.ndim > 1 else done > 0, a, b),
                              state.pipeline_state, new.pipeline_state)
            state = new.replace(pipeline_state=ps)
            active = 1.0 - done
            success = success + active * new.metrics["success"]
            collision = collision + active * new.metrics["collision"]
            steps = steps + active
            done = jnp.maximum(done, new.done * active)
            return (state, done, success, collision, steps), None

        keys = jax.random.split(k_act, T)
        (state, _, success, collision, steps), _ = jax.lax.scan(
            body, (state, zeros, zeros, zeros, zeros), keys)
        d, psi, _ = jax.vmap(env.berth_error)(state.pipeline_state.eta)
        speed = jnp.linalg.norm(state.pipeline_state.nu[:, :2], axis=-1)
        return dict(success=success, collision=collision, steps=steps, final_distance=d,
                    final_heading_error=jnp.abs(psi), final_speed=speed, initial_eta=init)

    return {k: np.asarray(v, np.float64) for k, v in run(key).items()}


def random_command(env: DockingEnv):
    """A random policy: actions uniform in [−1, 1]⁵ each step, scaled to physical units."""
    scale = jnp.asarray(env.action_scale, jnp.float32)

    def f(obs, key):
        return jax.random.uniform(key, (obs.shape[0], 5), jnp.float32, -1.0, 1.0) * scale

    return f


__all__ = ["CONFIG_PATH", "DEFAULT_HARBOUR", "DockingEnv", "EPISODE_LENGTH", "OBSERVATION_NAMES",
           "OBSERVATION_UNITS", "VesselState", "evaluate", "load_harbour", "nearest_obstacle",
           "obstacle_segments", "random_command", "wrap_angle"]
