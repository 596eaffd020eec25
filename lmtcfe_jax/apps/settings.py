"""What the applications share: the :class:`Job` they prepare, the checks of their
settings (:class:`ConfigError` names the bad setting) and the explain options, input
bounds and fidelity report built from them."""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable

import jax
import numpy as np

from lmtcfe_jax.explain import Explanation
from lmtcfe_jax.tree import FlatTree


MODES = ("change", "contrast", "target")
CHANGE_DIRECTIONS = ("either", "up", "down")
# The settings of the search every application has, with their defaults where an
# application leaves them to the library's.
AUTO_TARGET_ROUNDS = 8   # target_rounds "auto" in change and target mode
SEARCH_DEFAULTS = {"min_change": None, "change_direction": "either", "support": "leaf",
                   "support_margin": 0.0, "min_support": 1}


class ConfigError(ValueError):
    """A setting with a wrong type or value (the message names the setting)."""


@dataclasses.dataclass
class Job:
    """What ``lmtcfe explain`` explains: the surrogate, the states, the verifying black box
    and the options of :func:`lmtcfe_jax.explain`, plus names for the report.

    ``summary_extra(result)`` adds application figures to the summary (feasibility ...),
    ``arrays_extra(result)`` arrays to results.npz, ``figure(result, path)`` writes a PNG.
    ``feasibility_check(x_cf (..., m)) -> (residual (...,), feasible (...,) bool)`` tells
    whether counterfactuals are physically possible (``feasibility_label`` says how)."""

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
    feasibility_check: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    feasibility_label: str | None = None


# --------------------------------------------------------------------------- settings
def integer(name, v, minimum=None) -> int:
    """``v`` as an int (bools refused), at least ``minimum``."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ConfigError(f"{name}: expected an integer, got {v!r}")
    if minimum is not None and v < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {v!r}")
    return int(v)


def number(name, v, minimum=None) -> float:
    """``v`` as a finite float (bools refused), at least ``minimum``."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
        raise ConfigError(f"{name}: expected a finite number, got {v!r}")
    if minimum is not None and v < minimum:
        raise ConfigError(f"{name}: expected a number >= {minimum}, got {v!r}")
    return float(v)


def choice(name, v, choices):
    """``v``, one of ``choices``."""
    if v not in choices:
        raise ConfigError(f"{name}: expected one of {list(choices)}, got {v!r}")
    return v


def boolean(name, v) -> bool:
    """``v``, true or false."""
    if not isinstance(v, bool):
        raise ConfigError(f"{name}: expected true or false, got {v!r}")
    return v


def optional_path(name, v) -> str | None:
    """A path, or None for null, "", "none" and "null"."""
    if v is not None and not isinstance(v, (str, os.PathLike)):
        raise ConfigError(f"{name}: expected a path or null, got {v!r}")
    return None if v in (None, "", "none", "null") else str(v)


def optional_file(name, v) -> str | None:
    """The path of a file that exists, or None (see :func:`optional_path`)."""
    path = optional_path(name, v)
    if path is not None and not os.path.isfile(path):
        raise ConfigError(f"{name}: {path!r} is not a file" if os.path.exists(path)
                          else f"{name}: no such file {path!r}")
    return path


def target(v, n: int) -> np.ndarray | None:
    """``target``: null, or n numbers (one per output) as a float32 (n,) array."""
    if v is None:
        return None
    values = v if isinstance(v, (list, tuple)) else [v]
    try:
        arr = np.asarray([number("target", x) for x in values], np.float32)
    except ConfigError:
        raise ConfigError(f"target: expected null or {n} number(s), got {v!r}") from None
    if arr.shape != (n,):
        raise ConfigError(f"target: expected {n} number(s) (one per output), got {len(arr)}")
    return arr


def _candidates(v):
    """``candidates``: "all" or a positive integer (a number of leaves; "12" from the
    command line too)."""
    if v == "all":
        return "all"
    if isinstance(v, str):
        try:
            v = int(v)
        except ValueError:
            pass
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ConfigError(f"candidates: expected 'all' or a positive integer (a number of leaves), got {v!r}")
    return int(v)


def _min_change(v, mode):
    """``min_change``: null, or a number > 0 (for every output) or a list of them (one per
    output), in the outputs' units; change mode needs it."""
    if v is None:
        if mode == "change":
            raise ConfigError("min_change: change mode needs the least change of the output(s), "
                              "in their units (a number or one per output)")
        return None
    values = v if isinstance(v, (list, tuple)) else [v]
    if not values:
        raise ConfigError("min_change: expected a number > 0 or a list of them, got []")
    numbers = [number("min_change", x, 0.0) for x in values]
    if min(numbers) <= 0:
        raise ConfigError(f"min_change: expected numbers > 0, got {v!r}")
    return numbers[0] if len(numbers) == 1 else numbers   # one number: every output


def _change_direction(v):
    """``change_direction``: "either", "up" or "down", or a list of them (one per output)."""
    values = v if isinstance(v, (list, tuple)) else [v]
    for x in values:
        choice("change_direction", x, CHANGE_DIRECTIONS)
    return list(v) if isinstance(v, (list, tuple)) else v


def check_common(config: dict) -> dict:
    """A copy of ``config`` with the settings every application has checked and converted
    (states, mode, min_change, change_direction, support, support_margin, min_support,
    num_explanations, candidates, alpha, beta, sparsity, correction_rounds, target_rounds,
    seed, examples, out); raises :class:`ConfigError` naming a bad one."""
    c = dict(config)
    c["states"] = integer("states", c["states"], 1)
    c["mode"] = choice("mode", c["mode"], MODES)
    c["num_explanations"] = integer("num_explanations", c["num_explanations"], 1)
    c["candidates"] = _candidates(c["candidates"])
    for key in ("alpha", "beta", "sparsity"):
        c[key] = number(key, c[key], 0.0)
    c["correction_rounds"] = integer("correction_rounds", c["correction_rounds"], 0)
    if c["target_rounds"] == "auto":   # rounds where the mode has a requirement to confirm
        c["target_rounds"] = 0 if c["mode"] == "contrast" else AUTO_TARGET_ROUNDS
    c["target_rounds"] = integer("target_rounds", c["target_rounds"], 0)
    if c["target_rounds"] and c["mode"] == "contrast":
        raise ConfigError("target_rounds moves counterfactuals until the policy meets the target or "
                          "shows the asked change: set mode=target or mode=change")
    c["min_change"] = _min_change(c["min_change"], c["mode"])
    c["change_direction"] = _change_direction(c["change_direction"])
    c["support"] = choice("support", c["support"], ("leaf", "data"))
    c["support_margin"] = number("support_margin", c["support_margin"], 0.0)
    c["min_support"] = integer("min_support", c["min_support"], 0)
    c["seed"] = integer("seed", c["seed"], 0)
    c["examples"] = integer("examples", c["examples"], 0)
    c["out"] = optional_path("out", c["out"])
    return c


# ------------------------------------------------------------------------ job pieces
def explain_kwargs(c: dict, black_box) -> dict:
    """The options of :func:`lmtcfe_jax.explain` that checked common settings ``c`` give."""
    kwargs = dict(mode=c["mode"], black_box=black_box, candidates=c["candidates"],
                  num_explanations=c["num_explanations"], alpha=c["alpha"], beta=c["beta"],
                  sparsity=c["sparsity"], correction_rounds=c["correction_rounds"],
                  target_rounds=c["target_rounds"], support=c["support"],
                  support_margin=c["support_margin"], min_support=c["min_support"])
    if c["mode"] == "change":
        kwargs.update(min_change=c["min_change"], change_direction=c["change_direction"])
    return kwargs


def check_explain_options(tree: FlatTree, kwargs: dict) -> None:
    """The options of :func:`lmtcfe_jax.explain` checked as explain() checks them, on one
    state (the tree's data centre) and, in target mode without one, a placeholder target:
    a job fails here, before its rollout, where explain() would refuse its options.
    Raises :class:`ConfigError` with explain()'s message."""
    import inspect

    from lmtcfe_jax.explain import explain
    from lmtcfe_jax.validation import checked_inputs

    arguments = {name: p.default for name, p in inspect.signature(explain).parameters.items()
                 if p.kind is p.KEYWORD_ONLY}
    arguments.update(kwargs)
    del arguments["devices"]
    if arguments["mode"] == "target" and arguments["target"] is None:
        arguments["target"] = np.zeros(tree.num_outputs, np.float32)
    centre = (np.asarray(tree.data_lower) + np.asarray(tree.data_upper)) / 2
    try:
        checked_inputs(tree, centre[None].astype(np.float32), **arguments)
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err)) from None


def view_input_bounds(view, tree):
    """Input bounds of explanations: the view's physical bounds intersected with the data
    the surrogate was fitted on (in the pendulum's xy view, the data bounds, which lie
    inside [−1, 1]²×[−8, 8])."""
    lo = np.maximum(np.asarray(view.lower, np.float32), np.asarray(tree.data_lower, np.float32))
    hi = np.minimum(np.asarray(view.upper, np.float32), np.asarray(tree.data_upper, np.float32))
    return lo, hi


def checked_surrogate(name: str, view_name: str | None, path, num_features: int, num_outputs: int,
                      what: str):
    """(tree, metadata) of the shipped surrogate of policy ``name`` in ``view_name``, or
    of the tree file at ``path``; ConfigError unless it has ``num_features`` features and
    ``num_outputs`` outputs (the message says it does not fit ``what``)."""
    from lmtcfe_jax import policies
    if path is None:
        tree, meta = policies.load_surrogate(name, view_name)
    else:
        tree, meta = FlatTree.load(path), FlatTree.load_metadata(path)
    if tree.num_features != num_features or tree.num_outputs != num_outputs:
        raise ConfigError(f"surrogate: a tree of {tree.num_features} features and "
                          f"{tree.num_outputs} outputs does not fit {what}")
    return tree, meta or {}


def fidelity_report(meta: dict):
    """The FidelityReport saved with a surrogate, or None where it is absent or unreadable."""
    from lmtcfe_jax.fidelity import FidelityReport

    try:
        return FidelityReport.from_dict(meta["fidelity"]) if "fidelity" in meta else None
    except (TypeError, ValueError):
        return None


def say(progress, text):
    """``progress(text)`` where a progress callback is given."""
    if progress is not None:
        progress(text)


__all__ = ["CHANGE_DIRECTIONS", "ConfigError", "Job", "MODES", "SEARCH_DEFAULTS", "boolean", "check_common",
           "check_explain_options", "checked_surrogate", "choice", "explain_kwargs", "fidelity_report", "integer",
           "number", "optional_file", "optional_path", "say",
           "target", "view_input_bounds"]
