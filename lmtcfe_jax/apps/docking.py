"""The ``docking`` application: the shipped PPO docking policy (8 observations x̃, ỹ, ψ̃,
d_obs, ψ̃_obs, u, v, r -> 5 thruster commands F_bow N, F_port N, α_port rad, F_stbd N,
α_stbd rad) and its 312-leaf tree (``scripts/fit_docking_surrogate.py``); on-policy states
(:func:`docking_sampler`); every counterfactual verified by the policy and checked for a
physically consistent pose (:func:`~lmtcfe_jax.envs.docking_geometry.docking_pose_feasibility`:
the pose reconstructed from x̃, ỹ, ψ̃ must reproduce d_obs, ψ̃_obs); ``immutable_obstacle``
keeps d_obs and ψ̃_obs fixed; ``feasibility: pose`` keeps every counterfactual
pose-consistent (:class:`~lmtcfe_jax.envs.docking_geometry.DockingPose`). Target mode's
default target is each state's own command with action ``target_action`` (0, the bow
thruster F_bow) shifted by ``target_shift`` (+5 N; −5 N where +5 N would exceed its 14 N;
the stern thrusters sit at full forward thrust in most on-policy states), or a fixed
``target`` of 5 numbers. Settings: the ``explain:`` section of ``configs/docking.yaml``
(:data:`DOCKING_DEFAULTS`).
"""

from __future__ import annotations

import jax
import numpy as np

from lmtcfe_jax.apps import settings as s
from lmtcfe_jax.apps.settings import ConfigError, Job

DOCKING_ROLLOUT_STEPS = 200   # on-policy rollouts: steps per episode at most

# Change mode's least change of each command: about a seventh of the bow thruster's
# 14 N, a fifth of the stern thrusters' 25 N, a fifth of their ±π/2 azimuth range.
DOCKING_MIN_CHANGE = [2.0, 5.0, 0.3, 5.0, 0.3]

DOCKING_DEFAULTS = {
    "view": "pose", "states": 10000, "mode": "change", "min_change": DOCKING_MIN_CHANGE,
    "change_direction": "either", "support": "data", "support_margin": 0.0, "min_support": 1,
    "target": None, "target_action": 0,
    "target_shift": 5.0, "target_tolerance": 0.1, "immutable_obstacle": False, "feasibility": "none",
    "output_bounds": None,
    "num_explanations": 1, "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0,
    "correction_rounds": 2, "target_rounds": "auto", "seed": 0, "policy": None, "surrogate": None, "examples": 3, "figure_states": 4,
    "out": "lmtcfe_out/docking_{view}_{mode}",
}
DOCKING_FILE_SECTIONS = ("seed", "env", "episode_length", "harbour", "network",
                         "max_train_minutes", "ppo", "evaluation", "surrogate", "explain")


def docking_sampler(policy, env=None, steps: int = DOCKING_ROLLOUT_STEPS):
    """``sampler(key, num) -> (num, 8)`` observations visited by the deterministic docking
    ``policy`` (obs -> physical command) in episodes from the start distribution of
    ``env`` (default ``envs.make("docking")``), up to and excluding the step that docks or
    collides (an episode stops there), at most ``steps`` steps each; batches of episodes
    until ``num`` states are collected, a random subset of them (deterministic in ``key``;
    :func:`lmtcfe_jax.rollout.on_policy_sampler`)."""
    from lmtcfe_jax import envs
    from lmtcfe_jax.rollout import on_policy_sampler
    env = env or envs.make("docking")
    return on_policy_sampler(policy, env, env.step_command, steps, episodes_end=True)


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


def load_docking(view_name: str = "obs", policy_path=None, surrogate_path=None):
    """(env, view, policy, tree, metadata) of the docking application in feature view
    ``view_name`` ("obs": the 8 observations; "pose": x̃, ỹ, ψ̃, u, v, r)."""
    from lmtcfe_jax import envs, policies, views
    env = envs.make("docking")
    view = views.get("docking", view_name)
    policy = policies.load("docking", path=policy_path)
    tree, meta = s.checked_surrogate("docking", view_name, surrogate_path, view.num_features, 5,
                                     f"view {view_name!r} ({view.num_features} features, 5 commands)")
    return env, view, policy, tree, meta


def prepare_docking(config: dict, progress=None) -> Job:
    """The docking :class:`Job` from its settings (:data:`DOCKING_DEFAULTS`)."""
    from lmtcfe_jax.envs.docking_geometry import DOCKING_POSE_TOLERANCE, docking_pose
    from lmtcfe_jax.envs.vessel import ACTION_NAMES, ACTION_SCALE, ACTION_UNITS

    c = s.check_common(config)
    view_name = s.choice("view", c["view"], ("pose", "obs"))
    target = s.target(c["target"], 5)
    thruster = s.integer("target_action", c["target_action"], 0)
    if thruster > 4:
        raise ConfigError(f"target_action: expected an action index 0..4, got {thruster}")
    shift = s.number("target_shift", c["target_shift"])
    tol = s.number("target_tolerance", c["target_tolerance"], 0.0)
    immutable_obstacle = s.boolean("immutable_obstacle", c["immutable_obstacle"])
    projection = s.choice("feasibility", c["feasibility"], ("none", "pose"))
    if view_name == "pose" and (immutable_obstacle or projection == "pose"):
        raise ConfigError("immutable_obstacle and feasibility: pose act on d_obs and psi_obs of the obs "
                          "view; the pose view computes them from the pose (set view: obs)")
    figure_states = s.integer("figure_states", c["figure_states"], 0)
    env, view, policy, tree, meta = load_docking(view_name, s.optional_file("policy", c["policy"]),
                                                 s.optional_file("surrogate", c["surrogate"]))
    black_box = jax.jit(view.black_box(policy))
    kwargs = s.explain_kwargs(c, black_box)
    kwargs.update(input_bounds=s.view_input_bounds(view, tree), target_tolerance=tol)
    if projection == "pose":
        from lmtcfe_jax.envs.docking_geometry import DockingPose
        kwargs["feasibility"] = DockingPose(env)
    if immutable_obstacle:
        kwargs["immutable"] = [3, 4]
    if c["output_bounds"] is not None:
        if c["output_bounds"] != "actuators":
            raise ConfigError(f"output_bounds: expected null or 'actuators', got {c['output_bounds']!r}")
        lim = np.asarray(ACTION_SCALE, np.float32)
        kwargs["output_bounds"] = (-lim, lim)
    if c["mode"] == "target" and target is not None:
        kwargs["target"] = target
    s.check_explain_options(tree, kwargs)
    s.say(progress, f"rolling out the docking policy for {c['states']} on-policy states")
    observations = docking_sampler(policy, env)(jax.random.PRNGKey(c["seed"]), c["states"])
    states = np.asarray(view.from_observation(observations))
    if c["mode"] == "target" and target is None:
        kwargs["target"] = docking_targets(np.asarray(black_box(states)), thruster, shift)
    output_names = list(meta.get("output_names", ACTION_NAMES))
    output_units = list(meta.get("output_units", ACTION_UNITS))
    checks = _PhysicalChecks(env, view)

    def summary_extra(result):
        physical = checks(result)
        valid = np.asarray(result.valid[:, 0])

        def share(a):
            return round(float(a[:, 0][valid].mean()), 4) if valid.any() else None

        return {"view": view_name, "feasibility": "pose and collision-free",
                "pose_projection": projection == "pose", "immutable_obstacle": immutable_obstacle,
                "pose_consistent_share": share(physical["pose_feasible"]),
                "collision_free_share": share(physical["collision_free"]),
                "feasible_share": share(physical["pose_feasible"] & physical["collision_free"]),
                "feasible_tolerance": list(DOCKING_POSE_TOLERANCE),
                "feasible_label": (f"pose-consistent (|Δd_obs| <= {DOCKING_POSE_TOLERANCE[0]:g} m, "
                                   f"|Δψ_obs| <= {DOCKING_POSE_TOLERANCE[1]:g} rad) and hull clear")}

    def arrays_extra(result):
        physical = checks(result)
        return {**physical, "state_pose": docking_pose(env.berth, *np.moveaxis(np.asarray(result.states)[:, :3], -1, 0)),
                "observations": np.asarray(observations)}

    def feasibility_check(x_cf):
        return checks.of_points(x_cf)

    def figure(result, path):
        from lmtcfe_jax.viz.docking import plot_explanations
        plot_explanations(result, env, num=figure_states, view=view,
                          title=f"Docking, view {view_name}, {c['mode']} mode: vessel at the state (red) and at "
                                f"the counterfactual (black); arrows: the policy's thruster forces", path=path)

    def tables(result, out_dir):
        from lmtcfe_jax.report import write_change_tables
        return write_change_tables(result, out_dir, feature_names=list(view.feature_names),
                                   feature_units=list(view.feature_units),
                                   output_names=output_names, output_units=output_units)

    target_text = ("" if c["mode"] != "target" else
                   f", target {target.tolist()}" if target is not None else
                   f", target: own command with {output_names[thruster]} {shift:+g} "
                   f"{output_units[thruster]}")
    change_text = "" if c["mode"] != "change" else f", least change {c['min_change']}"
    return Job(title=(f"docking, view {view_name} ({', '.join(view.feature_names)}) -> 5 thruster commands, "
                      f"{c['mode']} mode{target_text}{change_text}"
                      f"{', d_obs and psi_obs immutable' if immutable_obstacle else ''}"),
               tree=tree, states=states, black_box=black_box, explain_kwargs=kwargs,
               feature_names=list(view.feature_names), feature_units=list(view.feature_units),
               output_names=output_names, output_units=output_units, fidelity=s.fidelity_report(meta),
               summary_extra=summary_extra, arrays_extra=arrays_extra,
               figure=figure if figure_states > 0 else None, tables=tables,
               feasibility_check=feasibility_check)


class _PhysicalChecks:
    """Whether counterfactuals are real situations: their pose reproduces their d_obs,
    ψ̃_obs (by construction in the pose view) and their hull is clear of walls, quay and
    obstacles; computed once per result (the summary and the arrays both need them)."""

    def __init__(self, env, view):
        self.env, self.view, self.last = env, view, {}

    def of_points(self, x_cf):
        """(residual (...,), feasible (...,) bool) of points (..., k) in the view: the pose
        mismatch in tolerances, +inf where the hull is not clear."""
        from lmtcfe_jax.envs.docking_geometry import DOCKING_POSE_TOLERANCE
        physical = self._checks(np.asarray(x_cf, np.float32))
        residual = np.max(physical["pose_error"] / np.asarray(DOCKING_POSE_TOLERANCE), axis=-1)
        feasible = physical["pose_feasible"] & physical["collision_free"]
        return np.where(physical["collision_free"], residual, np.inf), feasible

    def __call__(self, result):
        if id(result) not in self.last:
            self.last = {id(result): self._checks(np.asarray(result.x_cf))}
        return self.last[id(result)]

    def _checks(self, x_cf):
        from lmtcfe_jax.envs.docking_geometry import docking_pose_clearance, docking_pose_feasibility
        flat = x_cf.reshape(-1, x_cf.shape[-1])
        obs = np.asarray(self.view.to_observation(flat)).reshape(x_cf.shape[:-1] + (8,))
        feasible, pose, err = docking_pose_feasibility(self.env, obs)
        clearance, clear = (np.asarray(a) for a in docking_pose_clearance(self.env, obs[..., :3]))
        return {"pose_feasible": feasible, "cf_pose": pose, "pose_error": err,
                "clearance": clearance, "collision_free": clear}


__all__ = ["DOCKING_DEFAULTS", "DOCKING_MIN_CHANGE", "DOCKING_FILE_SECTIONS", "DOCKING_ROLLOUT_STEPS", "docking_sampler",
           "docking_targets", "load_docking", "prepare_docking"]
