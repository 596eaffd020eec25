"""Checking explain()'s inputs, before any work: each bad argument a named error. Returns
the arrays of the problem and its static :class:`ExplainOptions`.

What cannot be checked before the work (values traced under ``jax.jit``, each state's own
values) is checked inside it, per state: :func:`valid_problem` and :func:`rows_in_range`
give the rows explain() reports as INVALID_INPUT and OUT_OF_RANGE."""

from __future__ import annotations

import dataclasses


import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.batching import MIN_ROWS
from lmtcfe_jax.minimal_change import MAX_SUBSET_DIM
from lmtcfe_jax.options import (MODES, ORDERINGS, SUPPORTS, UNLOOPED_STATES, ExplainOptions, auto_leaf_chunk,
                                auto_state_chunk)
from lmtcfe_jax.problem import Constraints
from lmtcfe_jax.solve import SolverOptions
from lmtcfe_jax.tree import FlatTree


def checked_inputs(tree, states, *, mode, target, black_box, num_explanations, candidates, ordering,
                   input_bounds, output_bounds, immutable, feature_scale, output_scale, alpha, beta,
                   sparsity, feasibility, target_tolerance, correction_rounds, target_rounds,
                   state_chunk, leaf_chunk, solver: SolverOptions, min_change=None, change_outputs=None,
                   change_direction="either", target_band=False, support="leaf", support_margin=0.0,
                   min_support=1) -> tuple[tuple, ExplainOptions]:
    """explain()'s arguments checked and converted: the traced arguments ``(tree, states
    (B, m), target (B, n) or None, constraints, feature_scale (m,), output_scale (n,),
    quadratic weight, sparsity)`` (float32) and the static options. Raises TypeError or
    ValueError naming the argument."""
    if not isinstance(tree, FlatTree):
        raise TypeError(f"expected tree to be a FlatTree, got {type(tree).__name__}")
    m, n, L = tree.num_features, tree.num_outputs, tree.num_leaves
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}, expected one of {MODES}")
    if ordering not in ORDERINGS:
        raise ValueError(f"unknown ordering {ordering!r}, expected one of {ORDERINGS}")
    states = _as_float_array("states", states, per_state=True)
    if states.ndim != 2 or states.shape[1] != m:
        raise ValueError(f"expected states of shape (B, {m}), got {states.shape}")
    if states.shape[0] == 0:
        raise ValueError("expected at least one state, got an empty batch")
    B = states.shape[0]
    if candidates == "all":
        num_candidates = L
    elif isinstance(candidates, (int, np.integer)) and not isinstance(candidates, bool) and candidates >= 1:
        num_candidates = min(int(candidates), L)
    else:
        raise ValueError(f"expected candidates to be 'all' or a positive int, got {candidates!r}")
    if not (isinstance(num_explanations, (int, np.integer)) and 1 <= num_explanations <= num_candidates):
        raise ValueError(f"expected num_explanations in 1..{num_candidates} (the candidate leaves), got {num_explanations!r}")
    for name, value in (("alpha", alpha), ("beta", beta), ("sparsity", sparsity),
                        ("target_tolerance", target_tolerance), ("support_margin", support_margin)):
        _check_weight(name, value)
    if mode == "change" and min_change is None:
        raise ValueError("change mode needs min_change: the least change of the output(s), in their units")
    if mode != "change" and (min_change is not None or change_outputs is not None or change_direction != "either"):
        raise ValueError("min_change, change_outputs and change_direction are used in change mode; pass mode='change'")
    if not isinstance(target_band, (bool, np.bool_)):
        raise TypeError(f"expected target_band to be a bool, got {target_band!r}")
    if target_band and mode != "target":
        raise ValueError("target_band makes the target tolerance a hard constraint: pass mode='target'")
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}, expected one of {SUPPORTS}")
    if not (isinstance(min_support, (int, np.integer)) and not isinstance(min_support, bool) and min_support >= 0):
        raise ValueError(f"expected min_support to be an int >= 0 (fitting samples), got {min_support!r}")
    if mode == "change" or target_band:
        if feasibility is not None:
            raise ValueError("a feasibility projection works with mode 'contrast' and 'target' (soft); "
                             "use support='data' or a feature view whose points are feasible")
        if output_bounds is not None and n > 1 and mode == "change":
            raise ValueError(f"change mode takes output_bounds with one output only (this tree has {n})")
        if sparsity > 0 and m > MAX_SUBSET_DIM and (mode == "change" or n == 1):
            raise ValueError(f"sparsity > 0 in this mode enumerates supports: at most {MAX_SUBSET_DIM} features, got {m}")
    if mode == "target":
        if target is None:
            raise ValueError(f"target mode needs a target of shape ({n},) or ({B}, {n})")
        target = _as_float_array("target", target, per_state=True)
        if target.shape == (n,):
            target = _array_module(target).broadcast_to(target, (B, n))
        if target.shape != (B, n):
            raise ValueError(f"expected target of shape ({n},) or ({B}, {n}), got {target.shape}")
    elif target is not None:
        raise ValueError("target is only used in target mode; pass mode='target'")
    if feasibility is not None and not all(hasattr(feasibility, a) for a in ("project", "residual", "tighten")):
        raise TypeError(f"expected feasibility to have project(), residual() and tighten(), got {type(feasibility).__name__}")
    if black_box is not None and not callable(black_box):
        raise TypeError(f"expected black_box to be a callable (B, m) -> (B, n), got {type(black_box).__name__}")
    correction_rounds = _count("correction_rounds", correction_rounds)
    if correction_rounds and black_box is None:
        raise ValueError("correction_rounds corrects the surrogate with the black box: pass black_box")
    target_rounds = _count("target_rounds", target_rounds)
    if target_rounds and (mode not in ("target", "change") or black_box is None or target_band):
        raise ValueError("target_rounds moves counterfactuals until the black box meets the target or "
                         "shows the asked change: pass mode='target' (without target_band) or "
                         "mode='change', and black_box")

    in_lower, in_upper = _bounds("input_bounds", input_bounds, m, tree.data_lower, tree.data_upper)
    if mode == "contrast" and is_concrete(in_lower) and not (
            np.all(np.isfinite(in_lower)) and np.all(np.isfinite(in_upper))):
        raise ValueError("contrast mode maximises the output change, so it needs finite input_bounds")
    out_lower, out_upper = _bounds("output_bounds", output_bounds, n,
                                   np.full(n, -np.inf, np.float32), np.full(n, np.inf, np.float32))
    f_scale = _scale("feature_scale", feature_scale, m, tree.feature_scale)
    o_scale = _scale("output_scale", output_scale, n, tree.output_scale)
    change_up, change_down = (_change_asked(min_change, change_outputs, change_direction, n) if mode == "change"
                              else (None, None))
    constraints = Constraints(in_lower, in_upper, out_lower, out_upper, _immutable_mask(immutable, m),
                              change_up=change_up, change_down=change_down,
                              band=(np.float32(target_tolerance) * o_scale) if target_band else None)
    auto_chunk = isinstance(state_chunk, str) and state_chunk == "auto"
    if auto_chunk:
        state_chunk = auto_state_chunk(L, m)
    if leaf_chunk == "auto":
        leaf_chunk = auto_leaf_chunk(mode, n, sparsity, output_bounds is not None)
    for name, value in (("state_chunk", state_chunk), ("leaf_chunk", leaf_chunk)):
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"expected {name} to be 'auto' or an int >= 1, got {value!r}")
    options = ExplainOptions(
        mode=mode, black_box=black_box, output_bounded=output_bounds is not None, sparse=sparsity > 0,
        feasibility=feasibility, num_explanations=int(num_explanations), num_candidates=num_candidates,
        ordering=ordering, target_tolerance=float(target_tolerance), correction_rounds=correction_rounds,
        target_rounds=target_rounds, state_chunk=min(int(state_chunk), max(B, MIN_ROWS)), leaf_chunk=int(leaf_chunk),
        solver=solver, target_band=bool(target_band), support=support, support_margin=float(support_margin),
        min_support=int(min_support))
    if auto_chunk and num_candidates == L and (options.uses_exact_bounds(n, m) or (options.target_band and not options.sparse)):
        options = dataclasses.replace(options, state_chunk=min(max(B, MIN_ROWS), UNLOOPED_STATES))
    quadratic = np.float32(-alpha if mode == "contrast" else 0.0 if (mode == "change" or target_band) else beta)
    _check_term_sizes(tree, constraints, f_scale, o_scale, quadratic, mode)
    return (tree, states, target, constraints, f_scale, o_scale, quadratic, np.float32(sparsity)), options


def is_concrete(a) -> bool:
    """Whether ``a`` is a value, not a tracer (checks on values run only on concrete inputs)."""
    return not isinstance(a, jax.core.Tracer)


FLOAT32_MAX = float(np.finfo(np.float32).max)
# The largest either term of J (distance, output) may reach over the input box; float32's
# largest is 3.4e38, and the solver's sums, squares of steps and products of slopes need
# the margin. Problems beyond it would overflow to inf and read as infeasible.
FLOAT32_SAFE = 1e30


def checked_devices(devices) -> tuple:
    """explain()'s ``devices`` as a non-empty tuple of jax devices (None: the local ones)."""
    if devices is None:
        return tuple(jax.local_devices())
    if isinstance(devices, jax.Device) or not hasattr(devices, "__iter__"):
        raise TypeError(f"expected devices to be a sequence of jax devices, got {devices!r}")
    devices = tuple(devices)
    if not devices:
        raise ValueError("expected devices to be a non-empty sequence of jax devices "
                         "(leave it out for all local devices), got an empty one")
    if not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"expected devices to be jax devices, got {devices!r}")
    return devices


def valid_problem(cons: Constraints, feature_scale, output_scale):
    """Whether scales and bounds hold what :func:`checked_inputs` checks on concrete values
    (positive finite scales, no NaN bound, lower <= upper), for values traced under
    ``jax.jit``: () bool."""
    ok = jnp.all(jnp.isfinite(feature_scale) & (feature_scale > 0)) & jnp.all(
        jnp.isfinite(output_scale) & (output_scale > 0))
    for lower, upper in ((cons.input_lower, cons.input_upper), (cons.output_lower, cons.output_upper)):
        ok = ok & jnp.all(lower <= upper)   # False where either is NaN
    return ok


def rows_in_range(tree, x, r, y_ref, cons: Constraints, feature_scale, output_scale, quadratic):
    """Whether each state's problem stays within float32: both terms of J at most
    FLOAT32_SAFE over the input box, counting the state's distance from the box, its
    reference r (target) and the outputs at it (the tree's, the black box's y_ref).
    x: (B, m), r, y_ref: (B, n) -> (B,) bool (False where a term is inf or NaN)."""
    span, reach, lower, upper = _box_reach(tree, cons, jnp, jnp.float32)
    outside = jnp.abs(x - jnp.clip(x, lower, upper))
    far = jnp.maximum(jnp.maximum(reach, jnp.abs(tree.predict(x))), jnp.abs(y_ref)) + jnp.abs(r)
    distance, output = _term_sizes(span + outside, far, feature_scale, output_scale, quadratic, jnp)
    return (distance <= FLOAT32_SAFE) & (output <= FLOAT32_SAFE)


def _box_reach(tree, cons, xp, dtype):
    """The box J's terms are measured over (the input bounds, the tree's data bounds where
    those are open): its widths (m,), the largest |y'| of any real leaf's model on it (n,),
    and the box (m,), (m,)."""
    f = lambda a: xp.asarray(a, dtype)
    lower = xp.where(xp.isfinite(f(cons.input_lower)), f(cons.input_lower), f(tree.data_lower))
    upper = xp.where(xp.isfinite(f(cons.input_upper)), f(cons.input_upper), f(tree.data_upper))
    corner = xp.maximum(xp.abs(lower), xp.abs(upper))
    reach = xp.abs(f(tree.intercept)) + xp.sum(xp.abs(f(tree.coef)) * corner, axis=-1)   # (L, n)
    reach = xp.max(xp.where(xp.asarray(tree.leaf_mask)[:, None], reach, 0.0), axis=0)
    return xp.abs(upper - lower), reach, xp.minimum(lower, upper), xp.maximum(lower, upper)


def _term_sizes(span, far, feature_scale, output_scale, quadratic, xp):
    """The largest distance term (moves of ``span`` (..., m)) and output term (outputs
    ``far`` (..., n) from the reference) of J: (...), (...). The output term counts a
    weight of at least 1: the modes without one (change, band) still square it."""
    distance = xp.sum(span / feature_scale, axis=-1)
    output = xp.maximum(xp.abs(quadratic), 1.0) * xp.sum((far / output_scale) ** 2, axis=-1)
    return distance, output


def _check_term_sizes(tree, cons, feature_scale, output_scale, quadratic, mode):
    """ValueError naming the arguments where J's terms would exceed FLOAT32_SAFE over the
    input box for any state (the per-state part is :func:`rows_in_range`'s)."""
    if not all(is_concrete(a) for a in (tree.coef, cons.input_lower, cons.input_upper, feature_scale, output_scale)):
        return   # traced: rows_in_range flags the states
    span, reach, _, _ = _box_reach(tree, cons, np, np.float64)
    distance, output = _term_sizes(span, reach, np.asarray(feature_scale, np.float64),
                                   np.asarray(output_scale, np.float64), float(quadratic), np)
    limit = f"beyond the {FLOAT32_SAFE:.0e} float32 leaves the solver (its largest value is {FLOAT32_MAX:.3g})"
    if not distance <= FLOAT32_SAFE:
        raise ValueError(f"feature_scale: the distance term of J, sum |x'_j - x_j| / feature_scale_j, reaches "
                         f"{distance:.3g} over the input box, {limit}; raise feature_scale or narrow input_bounds")
    if not output <= FLOAT32_SAFE:
        weight = {"contrast": "alpha", "target": "beta"}.get(mode) if abs(quadratic) > 1 else None
        term = f"{weight} * " if weight else ""
        advice = f"lower {weight} or raise output_scale" if weight else "raise output_scale"
        raise ValueError(f"output_scale: the output term of J, {term}sum ((y'_i - r_i) / output_scale_i)^2, reaches "
                         f"{output:.3g} over the input box (the tree's outputs there reach {reach.max():.3g}), "
                         f"{limit}; {advice}")


def _check_weight(name, value) -> None:
    """A weight or tolerance: a finite number >= 0 (numpy scalars too), within float32."""
    if (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating))
            or not np.isfinite(value) or value < 0):
        raise ValueError(f"expected {name} to be a finite number >= 0, got {value!r}")
    if value > FLOAT32_MAX:
        raise ValueError(f"{name}={value:g} is beyond float32's largest finite value {FLOAT32_MAX:.3g}")


_DIRECTIONS = ("either", "up", "down")


def _change_asked(min_change, change_outputs, change_direction, n):
    """The least change asked of each output, up and down ((n,) each, +inf where not
    asked), from min_change (scalar or (n,), > 0, in the outputs' units), the outputs it
    is asked of (indices, default all) and the direction(s)."""
    delta = np.asarray(min_change, dtype=object if isinstance(min_change, str) else None)
    if delta.dtype == object or not np.issubdtype(delta.dtype, np.number):
        raise TypeError(f"expected min_change to be a number or ({n},) numbers, got {min_change!r}")
    delta = np.broadcast_to(delta.astype(np.float64), (n,)) if delta.shape in ((), (1,), (n,)) else None
    if delta is None:
        raise ValueError(f"expected min_change of shape () or ({n},), got {np.shape(min_change)}")
    if not np.all(np.isfinite(delta) & (delta > 0)) or np.any(delta > np.finfo(np.float32).max / 2):
        raise ValueError(f"expected min_change to be positive, finite and within float32, got {min_change!r}")
    chosen = np.ones(n, bool)
    if change_outputs is not None:
        idx = np.asarray(change_outputs)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer) or np.any((idx < 0) | (idx >= n)):
            raise ValueError(f"expected change_outputs to be output indices in 0..{n - 1}, got {change_outputs!r}")
        chosen = np.zeros(n, bool)
        chosen[idx] = True
    directions = [change_direction] * n if isinstance(change_direction, str) else list(change_direction)
    if len(directions) != n or any(d not in _DIRECTIONS for d in directions):
        raise ValueError(f"expected change_direction to be one of {_DIRECTIONS} or {n} of them, got {change_direction!r}")
    up = np.array([c and d in ("either", "up") for c, d in zip(chosen, directions)])
    down = np.array([c and d in ("either", "down") for c, d in zip(chosen, directions)])
    if not np.any(up | down):
        raise ValueError("change_outputs and change_direction ask for no change at all")
    return (np.where(up, delta, np.inf).astype(np.float32), np.where(down, delta, np.inf).astype(np.float32))


def _count(name, value) -> int:
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"expected {name} to be an int >= 0, got {value!r}")
    return int(value)


def _as_float_array(name, a, per_state=False):
    """``a`` as float32. A finite value beyond float32's range is an error naming ``name``;
    in the per-state arrays (states, targets) it becomes float32's largest value of its
    sign, and :func:`rows_in_range` reports that state OUT_OF_RANGE (not INVALID_INPUT, as
    an overflow to inf would)."""
    if isinstance(a, jax.core.Tracer):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise TypeError(f"expected {name} to be a float array, got dtype {a.dtype}")
        return a.astype(jnp.float32)
    arr = np.asarray(a)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"expected {name} to be a numeric array, got dtype {arr.dtype}")
    big = np.isfinite(arr) & (np.abs(arr) > FLOAT32_MAX)
    if np.any(big):
        if not per_state:
            raise ValueError(f"{name}: {arr[big].flat[0]:g} is beyond float32's largest finite value {FLOAT32_MAX:.3g}")
        arr = np.where(big, np.sign(arr) * FLOAT32_MAX, arr)
    return arr.astype(np.float32, copy=False)


def _array_module(a):
    """jax.numpy for traced arrays, NumPy for concrete ones: explain() prepares concrete
    inputs on the host, where each small jax.numpy call would cost a dispatch."""
    return jnp if isinstance(a, jax.core.Tracer) else np


def _bounds(name, bounds, size, default_lower, default_upper):
    if bounds is None:
        return default_lower, default_upper  # the tree's, float32
    if not (isinstance(bounds, (tuple, list)) and len(bounds) == 2):
        raise ValueError(f"expected {name} as a pair (lower ({size},), upper ({size},))")
    lower, upper = (_as_float_array(name, b) for b in bounds)
    if lower.shape == ():
        lower = _array_module(lower).full(size, lower)
    if upper.shape == ():
        upper = _array_module(upper).full(size, upper)
    if lower.shape != (size,) or upper.shape != (size,):
        raise ValueError(f"expected {name} lower and upper of shape ({size},), got {lower.shape} and {upper.shape}")
    if is_concrete(lower) and is_concrete(upper):
        lo, hi = np.asarray(lower), np.asarray(upper)
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError(f"{name} contain NaN")
        if np.any(lo > hi):
            raise ValueError(f"{name}: lower exceeds upper at index {np.flatnonzero(lo > hi).tolist()}")
    return lower, upper


def _scale(name, scale, size, default):
    if scale is None:
        return default
    scale = _as_float_array(name, scale)
    if scale.shape != (size,):
        raise ValueError(f"expected {name} of shape ({size},), got {scale.shape}")
    if is_concrete(scale) and not np.all(np.isfinite(scale) & (np.asarray(scale) > 0)):
        raise ValueError(f"expected {name} to be positive and finite, got {np.asarray(scale)}")
    return scale


def _immutable_mask(immutable, m) -> np.ndarray:
    arr = np.asarray([] if immutable is None else immutable)
    if arr.shape == (0,):   # no feature immutable (an empty list is a float array)
        return np.zeros(m, bool)
    if arr.dtype == bool:
        if arr.shape != (m,):
            raise ValueError(f"expected an immutable mask of shape ({m},), got {arr.shape}")
        return arr
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer) or np.any((arr < 0) | (arr >= m)):
        raise ValueError(f"expected immutable feature indices in 0..{m - 1} or a ({m},) bool mask, got {immutable!r}")
    mask = np.zeros(m, bool)
    mask[arr] = True
    return mask
