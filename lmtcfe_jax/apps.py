"""Applications of ``lmtcfe explain``: per application, its settings and how to build the
explanation job (surrogate, black box, states, options) from them.

* ``pendulum`` (default): the shipped PPO policy of Pendulum-v1 and its 220-leaf linear
  model tree in feature view ``xy`` (cos θ, sin θ, θ̇) or ``theta`` (θ, θ̇); states visited
  by the policy in episodes from the reset distribution; every counterfactual verified by
  the policy; in the xy view the counterfactuals kept on the unit circle by
  :class:`lmtcfe_jax.feasibility.UnitCircle` (``feasibility: circle``). Settings: the
  ``explain:`` section of ``configs/pendulum.yaml`` (:data:`PENDULUM_DEFAULTS`).
* ``synthetic``: a built-in smooth m-input, n-output black box and a tree fitted to it with
  :func:`lmtcfe_jax.fit_surrogate` (``configs/synthetic.yaml``,
  :data:`SYNTHETIC_DEFAULTS`).

``get(name).prepare(config)`` returns a :class:`Job`; :func:`lmtcfe_jax.cli.main` runs it.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable

import jax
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
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    summary_extra: Callable[[Explanation], dict] | None = None
    arrays_extra: Callable[[Explanation], dict] | None = None
    figure: Callable[[Explanation, str], Any] | None = None
    output_phrases: list[str] | None = None  # outputs as named in sentences ("the torque")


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
    c["seed"] = _int("seed", c["seed"], 0)
    c["examples"] = _int("examples", c["examples"], 0)
    c["out"] = _optional_str("out", c["out"])
    return c


# ----------------------------------------------------------------------------- synthetic
SYNTHETIC_DEFAULTS = {
    "features": 4, "outputs": 2, "leaves": 128, "fit_rounds": 2, "fit_samples": 20000,
    "states": 4096, "mode": "contrast", "target": None, "num_explanations": 1,
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "seed": 0,
    "examples": 3, "out": None,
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
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "seed": 0,
    "episode_length": 200, "policy": None, "surrogate": None, "examples": 3,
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


def pendulum_input_bounds(view, tree):
    """The view's bounds intersected with the tree's data bounds (in the xy view, the data
    bounds, which lie inside [−1, 1]²×[−8, 8])."""
    lo = np.maximum(np.asarray(view.lower, np.float32), np.asarray(tree.data_lower, np.float32))
    hi = np.minimum(np.asarray(view.upper, np.float32), np.asarray(tree.data_upper, np.float32))
    return lo, hi


def prepare_pendulum(config: dict, progress=None) -> Job:
    from lmtcfe_jax.fidelity import FidelityReport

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
    kwargs.update(input_bounds=pendulum_input_bounds(view, tree), target_tolerance=tol)
    if projection is not None:
        kwargs["feasibility"] = projection
    if c["output_bounds"] is not None:
        kwargs["output_bounds"] = _output_bounds(c["output_bounds"])
    if c["mode"] == "target":
        kwargs["target"] = (target if target is not None
                            else pendulum_targets(np.asarray(black_box(states)), shift))
    fidelity = None
    if "fidelity" in meta:
        try:
            fidelity = FidelityReport.from_dict(meta["fidelity"])
        except (TypeError, ValueError):
            fidelity = None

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
               info={"view": view_name, "feasibility": feas},
               summary_extra=summary_extra, arrays_extra=arrays_extra,
               figure=figure if figure_states > 0 else None,
               output_phrases=[f"the {name}" for name in meta.get("output_names", ["torque"])])


# ----------------------------------------------------------------------------- registry
@dataclasses.dataclass(frozen=True)
class Application:
    name: str
    defaults: dict
    prepare: Callable[..., Job]
    config_hint: str
    file_sections: tuple[str, ...] | None = None   # a file's sections; settings in "explain"


APPLICATIONS = {
    "pendulum": Application("pendulum", PENDULUM_DEFAULTS, prepare_pendulum,
                            "configs/pendulum.yaml (section explain:)", PENDULUM_FILE_SECTIONS),
    "synthetic": Application("synthetic", SYNTHETIC_DEFAULTS, prepare_synthetic,
                             "configs/synthetic.yaml"),
}
DEFAULT_APPLICATION = "pendulum"


def get(name: str) -> Application:
    if name not in APPLICATIONS:
        raise ValueError(f"unknown application {name!r}; known: {sorted(APPLICATIONS)}")
    return APPLICATIONS[name]


def _explain_kwargs(c: dict, black_box) -> dict:
    return dict(mode=c["mode"], black_box=black_box, candidates=c["candidates"],
                num_explanations=c["num_explanations"], alpha=c["alpha"], beta=c["beta"],
                sparsity=c["sparsity"])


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


__all__ = ["APPLICATIONS", "Application", "ConfigError", "DEFAULT_APPLICATION", "Job",
           "PENDULUM_DEFAULTS", "SYNTHETIC_DEFAULTS", "circle_residual", "feasible_share",
           "get", "load_pendulum", "on_policy_states", "pendulum_input_bounds",
           "pendulum_targets"]
