"""Applications of ``lmtcfe explain``: per application, its settings and how to build the
explanation job (surrogate, black box, states, options) from them.

* ``pendulum`` (default): the shipped PPO policy of Pendulum-v1 and its 220-leaf linear
  model tree in feature view ``xy`` (cos θ, sin θ, θ̇) or ``theta`` (θ, θ̇); states visited
  by the policy in episodes from the reset distribution; every counterfactual verified by
  the policy; in the xy view the counterfactuals kept on the unit circle by
  :class:`lmtcfe_jax.feasibility.UnitCircle` (``feasibility: circle``). Settings: the
  ``explain:`` section of ``configs/pendulum.yaml`` (:data:`PENDULUM_DEFAULTS`).
* ``docking``: the shipped PPO docking policy (8 observations x̃, ỹ, ψ̃, d_obs, ψ̃_obs, u,
  v, r -> 5 thruster commands F_bow N, F_port N, α_port rad, F_stbd N, α_stbd rad) and its
  312-leaf tree (``scripts/fit_docking_surrogate.py``); on-policy states
  (:func:`docking_sampler`); every counterfactual verified by the policy and checked for a
  physically consistent pose (:func:`docking_pose_feasibility`: the pose reconstructed from
  x̃, ỹ, ψ̃ must reproduce d_obs, ψ̃_obs); ``immutable_obstacle`` keeps d_obs and ψ̃_obs
  fixed; target mode's default target is each state's own command with action
  ``target_action`` (0, the bow thruster F_bow) shifted by ``target_shift`` (+5 N; −5 N
  where +5 N would exceed its 14 N; the stern thrusters sit at full forward thrust in
  most on-policy states), or a fixed ``target`` of 5 numbers. Settings: the
  ``explain:`` section of ``configs/docking.yaml`` (:data:`DOCKING_DEFAULTS`).
* ``synthetic``: a built-in smooth m-input, n-output black box and a tree fitted to it with
  :func:`lmtcfe_jax.fit_surrogate` (``configs/synthetic.yaml``,
  :data:`SYNTHETIC_DEFAULTS`).

``get(name).prepare(config)`` returns a :class:`Job`; :func:`lmtcfe_jax.cli.main` runs it.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.explain import Explanation
from lmtcfe_jax.tree import FlatTree

FEASIBLE_TOLERANCE = 1e-3   # |x² + y² − 1| at or below this counts as on the circle


class ConfigError(ValueError):
    """A setting with a wrong type or value (the message names the setting)."""


@dataclasses.dataclass
class Job:
    """What ``lmtcfe explain`` explains: the surrogate, the states, the verifying black box
    and the options of :func:`lmtcfe_jax.explain`, plus names for the report.

    ``summary_extra(result)`` adds application figures to the summary (feasibility ...),
    ``arrays_extra(result)`` arrays to results.npz, ``figure(result, path)`` writes a PNG."""

    title: str
    tree: FlatTree
    states: np.ndarray
    black_box: Callable[[jax.Array], jax.Array]
    explain_kwargs: dict[str, Any]
    feature_names: list[str]
    feature_units: list[str]
    output_names: list[str]
    output_units: list[str]
    fidelity: Any = None                     # FidelityReport of the surrogate
    summary_extra: Callable[[Explanation], dict] | None = None
    arrays_extra: Callable[[Explanation], dict] | None = None
    figure: Callable[[Explanation, str], Any] | None = None
    output_phrases: list[str] | None = None  # outputs as named in sentences ("the torque")
    tables: Callable[[Explanation, str], Any] | None = None   # writes change tables to a dir


# --------------------------------------------------------------------------- validation
def _int(name, v, minimum=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ConfigError(f"{name}: expected an integer, got {v!r}")
    if minimum is not None and v < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {v!r}")
    return int(v)


def _float(name, v, minimum=None):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
        raise ConfigError(f"{name}: expected a finite number, got {v!r}")
    if minimum is not None and v < minimum:
        raise ConfigError(f"{name}: expected a number >= {minimum}, got {v!r}")
    return float(v)


def _choice(name, v, choices):
    if v not in choices:
        raise ConfigError(f"{name}: expected one of {list(choices)}, got {v!r}")
    return v


def _candidates(v):
    if v == "all":
        return "all"
    if isinstance(v, str) and v.isdigit():
        v = int(v)
    return _int("candidates", v, 1)


def _optional_str(name, v):
    if v is not None and not isinstance(v, (str, os.PathLike)):
        raise ConfigError(f"{name}: expected a path or null, got {v!r}")
    return None if v in (None, "", "none", "null") else str(v)


def _target(v, n):
    if v is None:
        return None
    values = v if isinstance(v, (list, tuple)) else [v]
    try:
        arr = np.asarray([_float("target", x) for x in values], np.float32)
    except ConfigError:
        raise ConfigError(f"target: expected null or {n} number(s), got {v!r}") from None
    if arr.shape != (n,):
        raise ConfigError(f"target: expected {n} number(s) (one per output), got {len(arr)}")
    return arr


def _output_bounds(v):
    """[lower, upper] torque bounds (N·m) on the surrogate's output at x_cf."""
    if not (isinstance(v, (list, tuple)) and len(v) == 2):
        raise ConfigError(f"output_bounds: expected null or [lower, upper], got {v!r}")
    lo = -np.inf if v[0] is None else _float("output_bounds", v[0])
    hi = np.inf if v[1] is None else _float("output_bounds", v[1])
    if lo > hi:
        raise ConfigError(f"output_bounds: lower {lo} exceeds upper {hi}")
    return np.array([lo], np.float32), np.array([hi], np.float32)


def _common(config: dict) -> dict:
    c = dict(config)
    c["states"] = _int("states", c["states"], 1)
    c["mode"] = _choice("mode", c["mode"], ("contrast", "target"))
    c["num_explanations"] = _int("num_explanations", c["num_explanations"], 1)
    c["candidates"] = _candidates(c["candidates"])
    for key in ("alpha", "beta", "sparsity"):
        c[key] = _float(key, c[key], 0.0)
    c["correction_rounds"] = _int("correction_rounds", c["correction_rounds"], 0)
    c["target_rounds"] = _int("target_rounds", c["target_rounds"], 0)
    if c["target_rounds"] and c["mode"] != "target":
        raise ConfigError("target_rounds moves counterfactuals to the target: set mode=target")
    c["seed"] = _int("seed", c["seed"], 0)
    c["examples"] = _int("examples", c["examples"], 0)
    c["out"] = _optional_str("out", c["out"])
    return c


# ----------------------------------------------------------------------------- synthetic
SYNTHETIC_DEFAULTS = {
    "features": 4, "outputs": 2, "leaves": 128, "fit_rounds": 2, "fit_samples": 20000,
    "states": 4096, "mode": "contrast", "target": None, "num_explanations": 1,
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "correction_rounds": 0, "target_rounds": 0,
    "seed": 0, "examples": 3, "out": None,
}


def prepare_synthetic(config: dict, progress=None) -> Job:
    from lmtcfe_jax.fit import LinearModelTreeRegressor
    from lmtcfe_jax.sampling import fit_surrogate
    from lmtcfe_jax.synthetic import make_function

    c = _common(config)
    m, n = _int("features", c["features"], 1), _int("outputs", c["outputs"], 1)
    leaves = _int("leaves", c["leaves"], 2)
    target = _target(c["target"], n)
    black_box = jax.jit(make_function(m, n, c["seed"]))

    def sampler(key, num):
        return jax.random.uniform(key, (num, m), minval=-1.0, maxval=1.0)

    fit_key, state_key = jax.random.split(jax.random.PRNGKey(c["seed"]))
    _say(progress, f"fitting a {leaves}-leaf linear model tree to the synthetic {m}-input, "
                   f"{n}-output black box")
    tree, report = fit_surrogate(
        black_box, sampler, key=fit_key, rounds=_int("fit_rounds", c["fit_rounds"], 0),
        samples_per_round=_int("fit_samples", c["fit_samples"], 100),
        estimator=LinearModelTreeRegressor(max_leaves=leaves, min_samples_leaf=20))
    states = np.asarray(sampler(state_key, c["states"]))
    kwargs = _explain_kwargs(c, black_box)
    if c["mode"] == "target":
        kwargs["target"] = (target if target is not None else
                            np.asarray(black_box(states[:1]))[0] + 0.5 * np.asarray(tree.output_scale) / 4)
    return Job(title=f"synthetic {m}-input, {n}-output black box, {leaves}-leaf tree",
               tree=tree, states=states, black_box=black_box, explain_kwargs=kwargs,
               feature_names=[f"x{j}" for j in range(m)], feature_units=[""] * m,
               output_names=[f"y{j}" for j in range(n)], output_units=[""] * n,
               fidelity=report)


# ------------------------------------------------------------------------------ pendulum
PENDULUM_DEFAULTS = {
    "view": "xy", "states": 10000, "mode": "contrast", "target": None, "target_shift": 0.5,
    "target_tolerance": 0.05, "feasibility": "auto", "output_bounds": None, "num_explanations": 1,
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "correction_rounds": 0, "target_rounds": 0,
    "seed": 0, "episode_length": 200, "policy": None, "surrogate": None, "examples": 3,
    "figure_states": 6, "out": "lmtcfe_out/pendulum_{view}_{mode}",
}
# Top-level sections of configs/pendulum.yaml that belong to the training and fitting
# scripts; ``lmtcfe explain pendulum --config`` reads only ``explain:``.
PENDULUM_FILE_SECTIONS = ("seed", "env", "episode_length", "network", "ppo", "evaluation",
                          "surrogate", "explain")
MAX_TORQUE = 2.0


def pendulum_targets(y, shift: float, max_torque: float = MAX_TORQUE) -> np.ndarray:
    """Per-state target torques: the policy's torque ``y`` (B, 1) plus ``shift`` N·m, or
    minus it where plus would leave [−max_torque, max_torque]."""
    y = np.asarray(y, np.float32)
    up = y + shift
    return np.where(np.abs(up) <= max_torque, up, y - shift).astype(np.float32)


def circle_feasibility(view_name: str):
    """The projection for ``feasibility: circle`` in ``view_name`` (xy only)."""
    from lmtcfe_jax.feasibility import UnitCircle
    if view_name != "xy":
        raise ConfigError(f"feasibility: 'circle' needs the xy view (the (theta, theta_dot) view "
                          f"is feasible by construction), got view {view_name!r}")
    return UnitCircle(x=0, y=1, radius=1.0)


def circle_residual(view, x_cf) -> np.ndarray:
    """|cos² + sin² − 1| of counterfactuals (..., k) in ``view``: in the xy view the
    features themselves, in the theta view (cos θ, sin θ) of θ (0 up to rounding). NaN
    where x_cf is NaN."""
    from lmtcfe_jax.feasibility import UnitCircle
    x = np.asarray(x_cf, np.float32)
    obs = np.asarray(view.to_observation(x.reshape(-1, x.shape[-1]))).reshape(x.shape[:-1] + (-1,))
    return np.asarray(UnitCircle(0, 1).residual(obs))


def feasible_share(view, result: Explanation, tolerance: float = FEASIBLE_TOLERANCE) -> float | None:
    """Share of the best explanations (valid ones) whose counterfactual is on the circle."""
    valid = np.asarray(result.valid[:, 0])
    if not valid.any():
        return None
    res = circle_residual(view, np.asarray(result.x_cf[:, 0]))[valid]
    return float(np.mean(res <= tolerance))


def on_policy_states(policy, view, num: int, seed: int, episode_length: int = 200) -> np.ndarray:
    """``num`` states (num, k) in ``view`` visited by ``policy`` in episodes of
    ``episode_length`` steps from the reset distribution (jitted, vmapped rollout in the
    JAX env; deterministic in ``seed``)."""
    from lmtcfe_jax.policies.train import on_policy_sampler
    sampler = on_policy_sampler(policy, view, "pendulum", episode_length)
    return np.asarray(sampler(jax.random.PRNGKey(seed), num), np.float32)


def load_pendulum(view_name: str, policy_path=None, surrogate_path=None):
    """(view, policy, tree, metadata) for the pendulum in ``view_name``."""
    _quiet_brax_import()
    from lmtcfe_jax import policies, views
    try:
        view = views.get("pendulum", view_name)
    except ValueError as err:
        raise ConfigError(f"view: {err}") from None
    policy = policies.load("pendulum", path=policy_path)
    if surrogate_path is None:
        tree, meta = policies.load_surrogate("pendulum", view_name)
    else:
        tree, meta = FlatTree.load(surrogate_path), FlatTree.load_metadata(surrogate_path)
    if tree.num_features != view.num_features or tree.num_outputs != 1:
        raise ConfigError(f"surrogate: a tree of {tree.num_features} features and "
                          f"{tree.num_outputs} outputs does not fit view {view_name!r} "
                          f"({view.num_features} features, 1 output)")
    return view, policy, tree, meta or {}


def view_input_bounds(view, tree):
    """Input bounds of explanations: the view's physical bounds intersected with the data
    the surrogate was fitted on (in the pendulum's xy view, the data bounds, which lie
    inside [−1, 1]²×[−8, 8])."""
    lo = np.maximum(np.asarray(view.lower, np.float32), np.asarray(tree.data_lower, np.float32))
    hi = np.minimum(np.asarray(view.upper, np.float32), np.asarray(tree.data_upper, np.float32))
    return lo, hi


def prepare_pendulum(config: dict, progress=None) -> Job:
    c = _common(config)
    view_name = _choice("view", c["view"], ("xy", "theta"))
    feas = _choice("feasibility", c["feasibility"], ("auto", "none", "circle"))
    if feas == "auto":
        feas = "circle" if view_name == "xy" else "none"
    projection = circle_feasibility(view_name) if feas == "circle" else None
    target = _target(c["target"], 1)
    shift = _float("target_shift", c["target_shift"])
    tol = _float("target_tolerance", c["target_tolerance"], 0.0)
    episode_length = _int("episode_length", c["episode_length"], 1)
    figure_states = _int("figure_states", c["figure_states"], 0)
    view, policy, tree, meta = load_pendulum(view_name, _optional_str("policy", c["policy"]),
                                             _optional_str("surrogate", c["surrogate"]))
    black_box = jax.jit(view.black_box(policy))
    _say(progress, f"rolling out the policy for {c['states']} on-policy states")
    states = on_policy_states(policy, view, c["states"], c["seed"], episode_length)
    kwargs = _explain_kwargs(c, black_box)
    kwargs.update(input_bounds=view_input_bounds(view, tree), target_tolerance=tol)
    if projection is not None:
        kwargs["feasibility"] = projection
    if c["output_bounds"] is not None:
        kwargs["output_bounds"] = _output_bounds(c["output_bounds"])
    if c["mode"] == "target":
        kwargs["target"] = (target if target is not None
                            else pendulum_targets(np.asarray(black_box(states)), shift))
    fidelity = _fidelity_report(meta)

    def summary_extra(result):
        share = feasible_share(view, result)
        return {"view": view_name, "feasibility": feas,
                "feasible_share": None if share is None else round(share, 4),
                "feasible_tolerance": FEASIBLE_TOLERANCE}

    def arrays_extra(result):
        return {"feasibility_residual": circle_residual(view, np.asarray(result.x_cf)),
                "observations": np.asarray(view.to_observation(np.asarray(result.states)))}

    def figure(result, path):
        from lmtcfe_jax.viz.pendulum import plot_explanations
        plot_explanations(result, view, num=figure_states, max_torque=MAX_TORQUE,
                                title=f"Pendulum, view {view_name}, {c['mode']} mode: state (red) "
                                      f"and counterfactual (black); arcs: the policy's torque",
                                path=path)

    target_text = ("" if c["mode"] != "target" else
                   f", target {target.tolist()} N·m" if target is not None else
                   f", target: own torque {shift:+g} N·m")
    return Job(title=(f"pendulum, view {view_name} ({', '.join(view.feature_names)}), "
                      f"{c['mode']} mode{target_text}, feasibility {feas}"),
               tree=tree, states=states, black_box=black_box, explain_kwargs=kwargs,
               feature_names=list(view.feature_names), feature_units=list(view.feature_units),
               output_names=list(meta.get("output_names", ["torque"])),
               output_units=list(meta.get("output_units", ["N·m"])), fidelity=fidelity,
               summary_extra=summary_extra, arrays_extra=arrays_extra,
               figure=figure if figure_states > 0 else None,
               output_phrases=[f"the {name}" for name in meta.get("output_names", ["torque"])])


# ------------------------------------------------------------------------------- docking
DOCKING_POSE_TOLERANCE = (0.05, 0.05)   # m, rad: |d_obs|, |ψ̃_obs| mismatch still feasible
DOCKING_ROLLOUT_STEPS = 200             # on-policy rollouts: steps per episode (docks in ~64)


def docking_sampler(policy, env=None, steps: int = DOCKING_ROLLOUT_STEPS):
    """``sampler(key, num) -> (num, 8)`` observations visited by the deterministic docking
    ``policy`` (obs -> physical command) in episodes from the start distribution, up to and
    excluding the step that docks or collides (an episode stops there), at most ``steps``
    steps each. Runs batches of episodes until ``num`` states are collected and returns a
    random subset of them (deterministic in ``key``)."""
    from lmtcfe_jax import envs
    visited = _docking_rollout(policy, env or envs.make("docking"), steps)

    def sampler(key, num):
        num = int(num)
        chunks, have = [], 0
        k = key
        while have < num:
            k, k_roll = jax.random.split(k)
            episodes = max(16, 1 << int(np.ceil(np.log2(max(1, (num - have) // 40 + 1)))))
            obs, active = visited(k_roll, min(episodes, 4096))
            obs = np.asarray(obs)[np.asarray(active)]
            chunks.append(obs)
            have += len(obs)
        obs = np.concatenate(chunks)
        pick = np.asarray(jax.random.permutation(k, obs.shape[0]))[:num]
        return obs[pick].astype(np.float32)

    return sampler


@functools.lru_cache(maxsize=8)
def _docking_rollout(policy, env, steps: int):
    """The jitted rollout behind docking_sampler, one per (policy, env, steps), so samplers
    made again for the same policy and env reuse its compiled program."""

    @functools.partial(jax.jit, static_argnums=1)
    def visited(key, episodes):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))

        def body(carry, _):
            state, done = carry
            obs = state.obs
            new = jax.vmap(env.step_command)(state, policy(obs))
            return (new, jnp.maximum(done, new.done)), (obs, done)

        _, (obs, done) = jax.lax.scan(body, (state, jnp.zeros(episodes, jnp.float32)), None,
                                      length=steps)
        return obs.reshape(-1, obs.shape[-1]), done.reshape(-1) == 0

    return visited


def docking_pose(berth, x_rel, y_rel, psi_rel) -> np.ndarray:
    """Vessel poses η = (x, y, ψ) (..., 3) whose berth-relative observations are
    (x̃, ỹ, ψ̃): ψ = ψ_berth − ψ̃ and position = berth − R(ψ) (x̃, ỹ) (the inverse of
    :meth:`DockingEnv.berth_error`)."""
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
        obs = _docking_observe(self.env)(flat)[:, 3:5].reshape(eta.shape[:-1] + (2,))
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
        x = jnp.clip(point, lower, upper)
        obs, inside = self._obstacle(x)
        x = x.at[3:5].set(obs)
        ok = inside & jnp.all((x >= lower) & (x <= upper))
        return jnp.where(ok, x, jnp.nan)


def docking_obstacle_observations(env, eta) -> np.ndarray:
    """(d_obs, ψ̃_obs) (..., 2) the env's geometry gives at poses η (..., 3)."""
    eta = np.asarray(eta, np.float32)
    shape = eta.shape[:-1]
    flat = jnp.asarray(eta.reshape(-1, 3))
    obs = _docking_observe(env, jitted=True)(flat)
    return np.asarray(obs)[:, 3:5].reshape(shape + (2,))


_OBSERVE_CACHE: dict = {}


def _docking_observe(env, jitted: bool = False):
    """Observations at poses (P, 3) -> (P, 8), at rest; jitted once per env for host calls."""
    key = id(env)
    if key not in _OBSERVE_CACHE:
        from lmtcfe_jax.envs.docking import VesselState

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


def docking_targets(y, thruster: int, shift: float) -> np.ndarray:
    """Per-state targets: the policy's command ``y`` (B, 5) with action ``thruster``
    shifted by ``shift`` (in that action's unit), or by −shift where +shift would leave the
    thruster's range (±ACTION_SCALE)."""
    from lmtcfe_jax.envs.vessel import ACTION_SCALE
    y = np.asarray(y, np.float32).copy()
    lim = float(ACTION_SCALE[thruster])
    up = y[:, thruster] + shift
    y[:, thruster] = np.where(np.abs(up) <= lim, up, y[:, thruster] - shift)
    return y


DOCKING_DEFAULTS = {
    "states": 10000, "mode": "contrast", "target": None, "target_action": 0,
    "target_shift": 5.0, "target_tolerance": 0.1, "immutable_obstacle": False, "feasibility": "none",
    "output_bounds": None,
    "num_explanations": 1, "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0,
    "correction_rounds": 0, "target_rounds": 0, "seed": 0, "policy": None, "surrogate": None, "examples": 3, "figure_states": 4,
    "out": "lmtcfe_out/docking_{mode}",
}
DOCKING_FILE_SECTIONS = ("seed", "env", "episode_length", "harbour", "network",
                         "max_train_minutes", "ppo", "evaluation", "surrogate", "explain")


def load_docking(policy_path=None, surrogate_path=None):
    """(env, view, policy, tree, metadata) of the docking application."""
    _quiet_brax_import()
    from lmtcfe_jax import envs, policies, views
    env = envs.make("docking")
    view = views.get("docking")
    policy = policies.load("docking", path=policy_path)
    if surrogate_path is None:
        tree, meta = policies.load_surrogate("docking")
    else:
        tree, meta = FlatTree.load(surrogate_path), FlatTree.load_metadata(surrogate_path)
    if tree.num_features != 8 or tree.num_outputs != 5:
        raise ConfigError(f"surrogate: a tree of {tree.num_features} features and "
                          f"{tree.num_outputs} outputs does not fit the docking policy (8, 5)")
    return env, view, policy, tree, meta or {}


def prepare_docking(config: dict, progress=None) -> Job:
    from lmtcfe_jax.envs.vessel import ACTION_NAMES, ACTION_UNITS

    c = _common(config)
    target = _target(c["target"], 5)
    thruster = _int("target_action", c["target_action"], 0)
    if thruster > 4:
        raise ConfigError(f"target_action: expected an action index 0..4, got {thruster}")
    shift = _float("target_shift", c["target_shift"])
    tol = _float("target_tolerance", c["target_tolerance"], 0.0)
    if not isinstance(c["immutable_obstacle"], bool):
        raise ConfigError(f"immutable_obstacle: expected true or false, got {c['immutable_obstacle']!r}")
    figure_states = _int("figure_states", c["figure_states"], 0)
    env, view, policy, tree, meta = load_docking(_optional_str("policy", c["policy"]),
                                                 _optional_str("surrogate", c["surrogate"]))
    black_box = jax.jit(view.black_box(policy))
    _say(progress, f"rolling out the docking policy for {c['states']} on-policy states")
    states = docking_sampler(policy, env)(jax.random.PRNGKey(c["seed"]), c["states"])
    kwargs = _explain_kwargs(c, black_box)
    kwargs.update(input_bounds=view_input_bounds(view, tree), target_tolerance=tol)
    projection = _choice("feasibility", c["feasibility"], ("none", "pose"))
    if projection == "pose":
        kwargs["feasibility"] = DockingPose(env)
    if c["immutable_obstacle"]:
        kwargs["immutable"] = [3, 4]
    if c["output_bounds"] is not None:
        from lmtcfe_jax.envs.vessel import ACTION_SCALE
        if c["output_bounds"] != "actuators":
            raise ConfigError(f"output_bounds: expected null or 'actuators', got {c['output_bounds']!r}")
        lim = np.asarray(ACTION_SCALE, np.float32)
        kwargs["output_bounds"] = (-lim, lim)
    if c["mode"] == "target":
        kwargs["target"] = (target if target is not None
                            else docking_targets(np.asarray(black_box(states)), thruster, shift))
    fidelity = _fidelity_report(meta)
    output_names = list(meta.get("output_names", ACTION_NAMES))
    output_units = list(meta.get("output_units", ACTION_UNITS))

    def feasibility(result):
        return docking_pose_feasibility(env, np.asarray(result.x_cf))

    cache = {}

    def _feas(result):
        if id(result) not in cache:
            cache.clear()
            cache[id(result)] = feasibility(result)
        return cache[id(result)]

    def summary_extra(result):
        feasible, _, err = _feas(result)
        valid = np.asarray(result.valid[:, 0])
        share = float(feasible[:, 0][valid].mean()) if valid.any() else None
        return {"feasibility": "pose", "pose_projection": projection == "pose",
                "immutable_obstacle": c["immutable_obstacle"],
                "feasible_share": None if share is None else round(share, 4),
                "feasible_tolerance": list(DOCKING_POSE_TOLERANCE),
                "feasible_label": (f"pose-consistent (|Δd_obs| <= {DOCKING_POSE_TOLERANCE[0]:g} m, "
                                   f"|Δψ_obs| <= {DOCKING_POSE_TOLERANCE[1]:g} rad)")}

    def arrays_extra(result):
        feasible, pose, err = _feas(result)
        return {"pose_feasible": feasible, "cf_pose": pose, "pose_error": err,
                "state_pose": docking_pose(env.berth, *np.moveaxis(np.asarray(result.states)[:, :3], -1, 0))}

    def figure(result, path):
        from lmtcfe_jax.viz.docking import plot_explanations
        plot_explanations(result, env, num=figure_states,
                          title=f"Docking, {c['mode']} mode: vessel at the state (red) and at the "
                                f"counterfactual (black); arrows: thruster forces", path=path)

    def tables(result, out_dir):
        from lmtcfe_jax.report import write_change_tables
        return write_change_tables(result, out_dir, feature_names=list(view.feature_names),
                                   feature_units=list(view.feature_units),
                                   output_names=output_names, output_units=output_units)

    target_text = ("" if c["mode"] != "target" else
                   f", target {target.tolist()}" if target is not None else
                   f", target: own command with {output_names[thruster]} {shift:+g} "
                   f"{output_units[thruster]}")
    return Job(title=(f"docking, 8 observations -> 5 thruster commands, {c['mode']} mode"
                      f"{target_text}{', d_obs and psi_obs immutable' if c['immutable_obstacle'] else ''}"),
               tree=tree, states=states, black_box=black_box, explain_kwargs=kwargs,
               feature_names=list(view.feature_names), feature_units=list(view.feature_units),
               output_names=output_names, output_units=output_units, fidelity=fidelity,
               summary_extra=summary_extra, arrays_extra=arrays_extra,
               figure=figure if figure_states > 0 else None, tables=tables)


# ----------------------------------------------------------------------------- registry
@dataclasses.dataclass(frozen=True)
class Application:
    name: str
    defaults: dict
    prepare: Callable[..., Job]
    file_sections: tuple[str, ...] | None = None   # a file's sections; settings in "explain"


APPLICATIONS = {
    "pendulum": Application("pendulum", PENDULUM_DEFAULTS, prepare_pendulum, PENDULUM_FILE_SECTIONS),
    "synthetic": Application("synthetic", SYNTHETIC_DEFAULTS, prepare_synthetic),
    "docking": Application("docking", DOCKING_DEFAULTS, prepare_docking, DOCKING_FILE_SECTIONS),
}
DEFAULT_APPLICATION = "pendulum"


def get(name: str) -> Application:
    if name not in APPLICATIONS:
        raise ValueError(f"unknown application {name!r}; known: {sorted(APPLICATIONS)}")
    return APPLICATIONS[name]


def _explain_kwargs(c: dict, black_box) -> dict:
    return dict(mode=c["mode"], black_box=black_box, candidates=c["candidates"],
                num_explanations=c["num_explanations"], alpha=c["alpha"], beta=c["beta"],
                sparsity=c["sparsity"], correction_rounds=c["correction_rounds"],
                target_rounds=c["target_rounds"])


def _quiet_brax_import():
    """Import brax with stdout silenced: mujoco prints "Failed to import warp" lines when
    the optional warp package is absent, which would land in the job's printed summary."""
    import contextlib
    import io
    with contextlib.redirect_stdout(io.StringIO()):
        import brax.envs.base  # noqa: F401


def _say(progress, text):
    if progress is not None:
        progress(text)


__all__ = ["APPLICATIONS", "Application", "ConfigError", "DEFAULT_APPLICATION", "DOCKING_DEFAULTS",
           "DockingPose", "Job", "docking_obstacle_observations", "docking_pose", "docking_pose_feasibility",
           "docking_sampler", "docking_targets", "load_docking",
           "PENDULUM_DEFAULTS", "SYNTHETIC_DEFAULTS", "circle_residual", "feasible_share",
           "get", "load_pendulum", "on_policy_states", "view_input_bounds",
           "pendulum_targets"]


def _fidelity_report(meta: dict):
    """The FidelityReport saved with a surrogate, or None where it is absent or unreadable."""
    from lmtcfe_jax.fidelity import FidelityReport

    try:
        return FidelityReport.from_dict(meta["fidelity"]) if "fidelity" in meta else None
    except (TypeError, ValueError):
        return None

