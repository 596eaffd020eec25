"""The ``pendulum`` application (the default): the shipped PPO policy of Pendulum-v1 and
its 220-leaf linear model tree in feature view ``theta`` (θ, θ̇; the default, every point a
real state) or ``xy`` (cos θ, sin θ, θ̇; counterfactuals kept on the unit circle by
:class:`lmtcfe_jax.feasibility.UnitCircle` with ``feasibility: circle``); states visited by
the policy in episodes from the reset distribution; every counterfactual verified by the
policy.

The defaults are the explanation a user should trust: change mode (the smallest change of
state after which the policy's torque moves by ``min_change`` = 0.5 N·m), within the
surrogate's data support, the tree's torque at x_cf within the actuator's ±2 N·m, and
correction and trust-region rounds on the policy until it shows the change. The paper's
objective is ``mode: contrast`` (with ``support: leaf``, ``output_bounds: null``, no rounds).
Target mode's default target is each state's own torque shifted by ``target_shift`` N·m.
Settings: the ``explain:`` section of ``configs/pendulum.yaml`` (:data:`PENDULUM_DEFAULTS`).
"""

from __future__ import annotations

import jax
import numpy as np

from lmtcfe_jax.apps import settings as s
from lmtcfe_jax.apps.settings import ConfigError, Job
from lmtcfe_jax.explain import Explanation
from lmtcfe_jax.feasibility import FEASIBLE_TOLERANCE

MAX_TORQUE = 2.0

PENDULUM_DEFAULTS = {
    "view": "theta", "states": 10000, "mode": "change", "min_change": 0.5, "change_direction": "either",
    "support": "data", "support_margin": 0.0, "min_support": 1, "target": None, "target_shift": 0.5,
    "target_tolerance": 0.05, "feasibility": "auto", "output_bounds": [-2.0, 2.0], "num_explanations": 1,
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "correction_rounds": 4, "target_rounds": "auto",
    "seed": 0, "episode_length": 200, "policy": None, "surrogate": None, "examples": 3,
    "figure_states": 6, "out": "lmtcfe_out/pendulum_{view}_{mode}",
}
# Top-level sections of configs/pendulum.yaml that belong to the training and fitting
# scripts; ``lmtcfe explain pendulum --config`` reads only ``explain:``.
PENDULUM_FILE_SECTIONS = ("seed", "env", "episode_length", "network", "ppo", "evaluation",
                          "surrogate", "explain")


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


def pendulum_sampler(policy, view, episode_length: int | None = None):
    """``sampler(key, num) -> (num, k)`` states in ``view`` visited by ``policy`` (obs ->
    torque N·m) in whole episodes of ``episode_length`` steps (default 200, gymnasium's
    limit) from the reset distribution (:func:`lmtcfe_jax.rollout.on_policy_sampler`)."""
    from lmtcfe_jax import envs
    from lmtcfe_jax.rollout import on_policy_sampler
    env = envs.make("pendulum")
    steps = envs.EPISODE_LENGTHS["pendulum"] if episode_length is None else episode_length
    return on_policy_sampler(policy, env, env.step_torque, steps, episodes_end=False, view=view)


def on_policy_states(policy, view, num: int, seed: int, episode_length: int = 200) -> np.ndarray:
    """``num`` states (num, k) in ``view`` visited by ``policy`` in episodes of
    ``episode_length`` steps from the reset distribution (:func:`pendulum_sampler`;
    deterministic in ``seed``)."""
    return pendulum_sampler(policy, view, episode_length)(jax.random.PRNGKey(seed), num)


def load_pendulum(view_name: str, policy_path=None, surrogate_path=None):
    """(view, policy, tree, metadata) for the pendulum in ``view_name``."""
    from lmtcfe_jax import policies, views
    try:
        view = views.get("pendulum", view_name)
    except ValueError as err:
        raise ConfigError(f"view: {err}") from None
    policy = policies.load("pendulum", path=policy_path)
    tree, meta = s.checked_surrogate("pendulum", view_name, surrogate_path, view.num_features, 1,
                                  f"view {view_name!r} ({view.num_features} features, 1 output)")
    return view, policy, tree, meta


def prepare_pendulum(config: dict, progress=None) -> Job:
    """The pendulum's :class:`Job` from its settings (:data:`PENDULUM_DEFAULTS`)."""
    c = s.check_common(config)
    view_name = s.choice("view", c["view"], ("xy", "theta"))
    feas = s.choice("feasibility", c["feasibility"], ("auto", "none", "circle"))
    if feas == "auto":
        feas = "circle" if view_name == "xy" else "none"
    projection = circle_feasibility(view_name) if feas == "circle" else None
    target = s.target(c["target"], 1)
    shift = s.number("target_shift", c["target_shift"])
    tol = s.number("target_tolerance", c["target_tolerance"], 0.0)
    episode_length = s.integer("episode_length", c["episode_length"], 1)
    figure_states = s.integer("figure_states", c["figure_states"], 0)
    view, policy, tree, meta = load_pendulum(view_name, s.optional_file("policy", c["policy"]),
                                             s.optional_file("surrogate", c["surrogate"]))
    black_box = jax.jit(view.black_box(policy))
    kwargs = s.explain_kwargs(c, black_box)
    kwargs.update(input_bounds=s.view_input_bounds(view, tree), target_tolerance=tol)
    if projection is not None:
        kwargs["feasibility"] = projection
    if c["output_bounds"] is not None:
        kwargs["output_bounds"] = _torque_bounds(c["output_bounds"])
    if c["mode"] == "target" and target is not None:
        kwargs["target"] = target
    s.check_explain_options(tree, kwargs)
    s.say(progress, f"rolling out the policy for {c['states']} on-policy states")
    states = on_policy_states(policy, view, c["states"], c["seed"], episode_length)
    if c["mode"] == "target" and target is None:
        kwargs["target"] = pendulum_targets(np.asarray(black_box(states)), shift)

    def summary_extra(result):
        share = feasible_share(view, result)
        return {"view": view_name, "feasibility": feas,
                "feasible_share": None if share is None else round(share, 4),
                "feasible_tolerance": FEASIBLE_TOLERANCE}

    def arrays_extra(result):
        return {"feasibility_residual": circle_residual(view, np.asarray(result.x_cf)),
                "observations": np.asarray(view.to_observation(np.asarray(result.states)))}

    def feasibility_check(x_cf):
        residual = circle_residual(view, x_cf)
        return residual, residual <= FEASIBLE_TOLERANCE

    def figure(result, path):
        from lmtcfe_jax.viz.pendulum import plot_explanations
        plot_explanations(result, view, num=figure_states, max_torque=MAX_TORQUE,
                          title=f"Pendulum, view {view_name}, {c['mode']} mode: state (red) "
                                f"and counterfactual (black); arcs: the policy's torque",
                          path=path)

    target_text = ("" if c["mode"] != "target" else
                   f", target {target.tolist()} N·m" if target is not None else
                   f", target: own torque {shift:+g} N·m")
    output_names = list(meta.get("output_names", ["torque"]))
    return Job(title=(f"pendulum, view {view_name} ({', '.join(view.feature_names)}), "
                      f"{c['mode']} mode{target_text}, feasibility {feas}"),
               tree=tree, states=states, black_box=black_box, explain_kwargs=kwargs,
               feature_names=list(view.feature_names), feature_units=list(view.feature_units),
               output_names=output_names, output_units=list(meta.get("output_units", ["N·m"])),
               fidelity=s.fidelity_report(meta), summary_extra=summary_extra,
               arrays_extra=arrays_extra, figure=figure if figure_states > 0 else None,
               output_phrases=[f"the {name}" for name in output_names],
               feasibility_check=feasibility_check)


def _torque_bounds(v):
    """``output_bounds``: [lower, upper] torque bounds (N·m, null: unbounded) on the
    surrogate's output at x_cf -> ((1,), (1,)) float32 arrays."""
    if not (isinstance(v, (list, tuple)) and len(v) == 2):
        raise ConfigError(f"output_bounds: expected null or [lower, upper], got {v!r}")
    lo = -np.inf if v[0] is None else s.number("output_bounds", v[0])
    hi = np.inf if v[1] is None else s.number("output_bounds", v[1])
    if lo > hi:
        raise ConfigError(f"output_bounds: lower {lo} exceeds upper {hi}")
    return np.array([lo], np.float32), np.array([hi], np.float32)


__all__ = ["FEASIBLE_TOLERANCE", "MAX_TORQUE", "PENDULUM_DEFAULTS", "PENDULUM_FILE_SECTIONS",
           "circle_feasibility", "circle_residual", "feasible_share", "load_pendulum",
           "on_policy_states", "pendulum_sampler", "pendulum_targets", "prepare_pendulum"]
