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
import functools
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


def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


def _to_segment(px, py, ax, ay, bx, by):
    """Points p to segments a-b, componentwise (arrays or floats): (distance, nearest point
    (x, y), its fraction t along a-b)."""
    abx, aby = bx - ax, by - ay
    t = jnp.clip(((px - ax) * abx + (py - ay) * aby) / jnp.maximum(abx * abx + aby * aby, 1e-12), 0.0, 1.0)
    qx, qy = ax + t * abx, ay + t * aby
    return jnp.sqrt((px - qx) ** 2 + (py - qy) ** 2), qx, qy, t


def _nearest_obstacle_kinds(corners, segments, eta):
    """The candidates of :func:`nearest_obstacle` for poses η (P, 3), in four kinds: for
    every hull edge i (corner i → i+1) and segment j, corner i to segment j, corner i+1 to
    segment j, segment j's start and its end to edge i. Each kind is (d, hx, hy, ox, oy, t),
    arrays broadcasting to (P, 4, S): the distance (0 where edge i crosses segment j), the
    hull-side and the obstacle-side point, and for the corner kinds the fraction along
    segment j of the obstacle-side point (None for the others). Every use sums or takes the
    least over all candidates, so the second kind is held at corner i (edge i-1's crossing
    masks it): no float array is rolled or broadcast, which halves the cost on CPU.

    Poses first and the kinds kept apart, never stacked: XLA on CPU fuses each kind into
    its reductions over the trailing (edge, segment) axes, about 15x faster than arrays
    (4, S, P) reduced over their leading axes. (One (P,) array per candidate compiles for
    20-45 s and is no faster.)"""
    x, y, psi = eta[:, 0, None], eta[:, 1, None], eta[:, 2, None]
    c, s = jnp.cos(psi), jnp.sin(psi)
    kx, ky = corners[None, :, 0], corners[None, :, 1]
    hx, hy = (x + kx * c - ky * s)[..., None], (y + kx * s + ky * c)[..., None]    # (P, 4, 1)
    gx, gy = jnp.roll(hx, -1, 1), jnp.roll(hy, -1, 1)                              # edge ends
    ax, ay, bx, by = (segments[None, None, :, i, j] for i in (0, 1) for j in (0, 1))  # (1, 1, S)
    crossing = ((_cross(hx, hy, gx, gy, ax, ay) * _cross(hx, hy, gx, gy, bx, by) < 0)
                & (_cross(ax, ay, bx, by, hx, hy) * _cross(ax, ay, bx, by, gx, gy) < 0))
    d1, o1x, o1y, t1 = _to_segment(hx, hy, ax, ay, bx, by)
    d3, q3x, q3y, _ = _to_segment(ax, ay, hx, hy, gx, gy)
    d4, q4x, q4y, _ = _to_segment(bx, by, hx, hy, gx, gy)
    kinds = ((d1, crossing, hx, hy, o1x, o1y, t1), (d1, jnp.roll(crossing, 1, 1), hx, hy, o1x, o1y, t1),
             (d3, crossing, q3x, q3y, ax, ay, None), (d4, crossing, q4x, q4y, bx, by, None))
    return [(jnp.where(cross, 0.0, d), px, py, ox, oy, t) for d, cross, px, py, ox, oy, t in kinds]


def _over_candidates(reduce, arrays):
    """``reduce`` (jnp.min or jnp.sum) over every kind, edge and segment: (P,)."""
    parts = [reduce(a, axis=(1, 2)) for a in arrays]
    return functools.reduce(jnp.minimum if reduce is jnp.min else jnp.add, parts)


def _nearest_of(kinds):
    """(d_obs (P,), tie weights per kind, nearest point (2, P)) of the candidates."""
    dmin = _over_candidates(jnp.min, [k[0] for k in kinds])
    # Where several points are (equally) nearest, e.g. a hull side parallel to a wall, the
    # nearest point is their mean: the middle of the nearest stretch, not an arbitrary end.
    w = [(k[0] <= dmin[:, None, None] + TIE_TOLERANCE).astype(dmin.dtype) for k in kinds]
    total = _over_candidates(jnp.sum, w)
    point = jnp.stack([_over_candidates(jnp.sum, [wk * k[3 + i] for wk, k in zip(w, kinds)]) / total
                       for i in (0, 1)])
    return dmin, w, point


def hull_in_world(corners, eta):
    """Hull corners (4, 2) body frame -> world frame for η (3,)."""
    c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
    rot = jnp.array([[c, -s], [s, c]])
    return eta[:2] + corners @ rot.T


def nearest_obstacle(corners, segments, eta):
    """(d_obs (...), nearest obstacle point (..., 2)) at poses η (..., 3): the exact distance
    between the hull rectangle (``corners`` (4, 2), body frame) and the obstacle
    ``segments`` (S, 2, 2) (0 where an edge crosses a segment); the point is the mean of the
    candidate obstacle points within :data:`TIE_TOLERANCE` of the minimum. ``corners`` and
    ``segments`` are constants (numpy); derivatives are with respect to η only, and come
    from the nearest candidates alone (:func:`_nearest_obstacle_program`)."""
    eta = jnp.asarray(eta, jnp.float32)
    program = _nearest_obstacle_program(np.asarray(corners, np.float32), np.asarray(segments, np.float32))
    d, point = program(eta.reshape(-1, 3))
    return d.reshape(eta.shape[:-1]), point.T.reshape(eta.shape[:-1] + (2,))


def _nearest_obstacle_program(corners, segments):
    """:func:`nearest_obstacle` on poses (P, 3) -> ((P,), (2, P)), with a JVP that costs
    about one evaluation whatever the number of directions: the Jacobian with respect to η
    is formed from the primal alone, then applied to the tangents. d_obs moves with its
    nearest candidates' hull-side points (by the envelope theorem the obstacle-side point's
    own motion does not change a distance to first order); the point moves where a hull
    corner's nearest point slides along a segment."""

    @jax.custom_jvp
    def nearest(eta):
        dmin, _, point = _nearest_of(_nearest_obstacle_kinds(corners, segments, eta))
        return dmin, point

    @nearest.defjvp
    def nearest_jvp(primals, tangents):
        (eta,), (eta_dot,) = primals, tangents
        kinds = _nearest_obstacle_kinds(corners, segments, eta)
        dmin, w, point = _nearest_of(kinds)
        abx, aby = (segments[None, None, :, 1, i] - segments[None, None, :, 0, i] for i in (0, 1))
        grad_d, at_min, grad_point = [], [], []
        for (d, hx, hy, ox, oy, t), wk in zip(kinds, w):
            lever_x, lever_y = hx - eta[:, 0, None, None], hy - eta[:, 1, None, None]   # from the origin
            apart = d > 0
            safe = jnp.where(apart, d, 1.0)
            ux, uy = jnp.where(apart, (hx - ox) / safe, 0.0), jnp.where(apart, (hy - oy) / safe, 0.0)
            # Ties share the derivative equally, as jnp.min's own JVP does.
            m = (d == dmin[:, None, None]).astype(d.dtype)
            at_min.append(m)
            grad_d.append([m * g for g in (ux, uy, uy * lever_x - ux * lever_y)])
            if t is not None:    # a corner's nearest point slides along its segment
                rate = wk * ((t > 0) & (t < 1)) / (abx * abx + aby * aby)
                along = [rate * g for g in (abx, aby, aby * lever_x - abx * lever_y)]
                grad_point.append([[ab * r for r in along] for ab in (abx, aby)])
        count, total = _over_candidates(jnp.sum, at_min), _over_candidates(jnp.sum, w)
        jac_d = [_over_candidates(jnp.sum, [g[k] for g in grad_d]) / count for k in range(3)]
        jac_point = [[_over_candidates(jnp.sum, [g[i][k] for g in grad_point]) / total for k in range(3)]
                     for i in (0, 1)]
        apply = lambda jac: sum(j * eta_dot[:, k] for k, j in enumerate(jac))
        return (dmin, point), (apply(jac_d), jnp.stack([apply(row) for row in jac_point]))

    return nearest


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
        """(d_obs (...), nearest obstacle point (..., 2)) at poses η (..., 3)."""
        return nearest_obstacle(self.corners, self.segments, eta)

    def obstacle_observations(self, eta):
        """(d_obs, ψ̃_obs), each (...), at poses η (..., 3): observations 3 and 4."""
        d_obs, q = self.nearest_obstacle(eta)
        dx, dy = q[..., 0] - eta[..., 0], q[..., 1] - eta[..., 1]
        c, s = jnp.cos(eta[..., 2]), jnp.sin(eta[..., 2])
        return d_obs, wrap_angle(jnp.arctan2(-s * dx + c * dy, c * dx + s * dy))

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
        d_obs, bearing = self.obstacle_observations(eta)
        return jnp.concatenate([rel, psi_err[None], d_obs[None], bearing[None], nu])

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
        d_obs, _ = self.nearest_obstacle(eta)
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
