"""The black box in explain(): its calls, and the correction of the surrogate's
counterfactuals with the black box's linearisation (Gauss-Newton rounds in the leaf box,
then trust-region rounds towards the target band)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from lmtcfe_jax.batching import MIN_ROWS, pad_rows, vmap_clear_of_epilogue
from lmtcfe_jax.branch_and_bound import leaf_solver, requirement_problem, tightened, usable_points
from lmtcfe_jax.minimal_change import change_margin
from lmtcfe_jax.options import ExplainOptions
from lmtcfe_jax.problem import leaf_problem, matvec, objective_of_error
from lmtcfe_jax.solve import leaf_curvature, solve_leaf

TARGET_CHUNK = 32   # states per chunk of the target rounds
TRUST_RADIUS = 0.1  # target rounds: the first trust region, feature scales each way
# Correction in the modes with a hard requirement aims past it, a margin for the error of
# the black box's linearisation: 5% more change, or 0.9 of the band.
CHANGE_AIM = 1.05
BAND_AIM = 0.9


def target_miss(y, target, cons, output_bounded, output_scale, target_tolerance):
    """Target mode: how far outputs y (B, k, n) miss, in output scales (0 where met): the
    output bounds (with 1e-5 output scales of slack) when those are given, else
    ``target_tolerance`` output scales around the target (B, n): (B, k)."""
    if output_bounded:
        slack = 1e-5 * output_scale
        outside = jnp.maximum(cons.output_lower - slack - y, y - cons.output_upper - slack)
    else:
        outside = jnp.abs(y - target[:, None, :]) - target_tolerance * output_scale
    return jnp.max(jnp.maximum(outside, 0.0) / output_scale, axis=-1)


def requirement_miss(y, r, cons, options: ExplainOptions, output_scale):
    """How far outputs y (B, k, n) miss the mode's requirement, in output scales (0 where
    met): change: the asked change from the reference r (B, n); target: the band (hard or
    soft target's tolerance) around the target r, or the output bounds (see
    :func:`target_miss`): (B, k)."""
    if options.mode == "change":
        return jnp.maximum(-change_margin(y - r[:, None, :], cons.change_up, cons.change_down, output_scale)[0], 0.0)
    miss = target_miss(y, r, cons, options.output_bounded, output_scale, options.target_tolerance)
    if options.target_band and options.output_bounded:   # the band as well as the bounds
        miss = jnp.maximum(miss, target_miss(y, r, cons, False, output_scale, options.target_tolerance))
    return miss


def correct(tree, x, r, x_cf, leaf, valid, y_bb, *, cons, wts, output_scale, options: ExplainOptions,
            rounds: int, target_rounds: int):
    """Black-box correction of S states' k counterfactuals: ``rounds`` Gauss-Newton rounds
    in the leaf box (``correction_rounds``), then ``target_rounds`` trust-region rounds on
    those that miss the target, from the counterfactuals and from the state (see
    :func:`lmtcfe_jax.explain`'s ``target_rounds``). x: (S, m), r: (S, n), x_cf: (S, k, m),
    leaf, valid: (S, k), y_bb: (S, k, n) the black box at x_cf. Returns x_cf, leaf, valid,
    y_bb, best first by the black-box objective (where the options have target rounds,
    those meeting the target first)."""
    black_box, solver, contrast = options.black_box, options.solver, options.contrast
    output_bounded, sparse, feasibility = options.output_bounded, options.sparse, options.feasibility
    target_tolerance = options.target_tolerance
    S, k, m = x_cf.shape
    n = r.shape[1]
    aim = cons._replace(
        change_up=None if cons.change_up is None else CHANGE_AIM * cons.change_up,
        change_down=None if cons.change_down is None else CHANGE_AIM * cons.change_down,
        band=None if cons.band is None else BAND_AIM * cons.band)
    per_slot = jax.vmap(lambda *a: requirement_problem(leaf_problem(*a), aim, options), (None, 0, None, None, None))
    sub = tightened(jax.vmap(per_slot, (None, 0, 0, 0, None))(tree, jnp.maximum(leaf, 0), x, r, cons),
                     feasibility)
    band = 0.9 * target_tolerance * output_scale   # a margin for the linearisation's error
    lo_in = jnp.where(cons.immutable, x, cons.input_lower)[:, None, :]
    hi_in = jnp.where(cons.immutable, x, cons.input_upper)[:, None, :]

    def black_box_objective(z, y, valid):
        return jnp.where(valid, objective_of_error(z - x[:, None, :], y - r[:, None, :], wts), jnp.inf)

    def miss(y):
        if not options.checks_requirement:
            return jnp.zeros(y.shape[:2])
        return requirement_miss(y, r, cons, options, output_scale)

    def linearised(sub, x_cf, y_bb, valid):  # the slots' problems with the black box's linearisation
        slots = x_cf.shape[1]
        slope = black_box_jacobian(black_box, jnp.where(valid[..., None], x_cf, x[:, None, :]).reshape(S * slots, m), n)
        slope = slope.reshape(S, slots, n, m)
        e0 = y_bb - r[:, None, :] - matvec(slope, x_cf - x[:, None, :])
        curvature = leaf_curvature(slope.reshape(S * slots, n, m), wts.output).reshape(S, slots)
        return sub._replace(coef=slope, e0=e0), curvature

    def step(carry, sub, valid, problem, curvature, bounded, move):
        """Solve, then keep the new point where it misses the target by less or, missing it
        by as much, has a lower black-box J (and where ``move``)."""
        x_cf, y_bb, j_bb = carry
        solve_one = leaf_solver(options, aim) if options.distance_only else functools.partial(
            solve_leaf, opts=solver, contrast=contrast, output_bounded=bounded, sparse=sparse, feasibility=feasibility)
        lanes = lambda a: a.reshape((-1,) + a.shape[2:])
        solve = vmap_clear_of_epilogue(solve_one, (0, None, 0))
        x_new = solve(jax.tree_util.tree_map(lanes, problem), wts, lanes(curvature)).reshape(x_cf.shape)
        # A point short of an unreachable band still counts where it misses by less.
        usable = move & valid & usable_points(problem._replace(e_lower=sub.e_lower, e_upper=sub.e_upper), x_new,
                                              x[:, None, :], wts, options, aim)
        x_new = jnp.where(usable[..., None], x_new, x_cf)
        y_new = black_box_at(black_box, x_new, valid, x, n)
        j_new = jnp.where(usable, black_box_objective(x_new, y_new, valid), jnp.inf)
        miss_new, miss_old = miss(y_new), miss(y_bb)
        better = usable & ((miss_new < miss_old) | ((miss_new == miss_old) & (j_new < j_bb)))
        return (jnp.where(better[..., None], x_new, x_cf), jnp.where(better[..., None], y_new, y_bb),
                jnp.where(better, j_new, j_bb)), better

    def correction_round(carry, _):
        problem, curvature = linearised(sub, *carry[:2], valid)
        return step(carry, sub, valid, problem, curvature, output_bounded, True)[0], None

    carry = (x_cf, y_bb, black_box_objective(x_cf, y_bb, valid))
    carry, _ = jax.lax.scan(correction_round, carry, None, length=rounds)
    if target_rounds:
        # One more track per state, from the state itself: a counterfactual may sit where
        # the black box cannot reach the target nearby, and the state is the other start.
        first = valid[:, :1]
        y_x = black_box_at(black_box, x[:, None, :], first, x, n)
        carry = (jnp.concatenate([carry[0], x[:, None, :]], axis=1), jnp.concatenate([carry[1], y_x], axis=1),
                 jnp.concatenate([carry[2], black_box_objective(x[:, None, :], y_x, first)], axis=1))
        sub_all = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, a[:, :1]], axis=1), sub)
        valid_all = jnp.concatenate([valid, first], axis=1)
        leaf = jnp.concatenate([leaf, leaf[:, :1]], axis=1)

        def target_round(state, _):
            # Target mode: the band as output bounds (unless output bounds are given);
            # change mode: the asked change. A trust region around each point over the
            # whole input box in place of the leaf box.
            # Skipped where every state has a point that meets its target.
            carry, radius = state
            missed = miss(carry[1]) > 0
            missed = missed & jnp.all(missed[:, :k], axis=1, keepdims=True)  # nothing met yet

            def run(_):
                problem, curvature = linearised(sub_all, *carry[:2], valid_all)
                reach = radius[..., None] / wts.feature
                e_lower, e_upper = (problem.e_lower, problem.e_upper) if output_bounded or options.mode == "change" else (
                    jnp.maximum(problem.e_lower, -band), jnp.minimum(problem.e_upper, band))
                problem = tightened(problem._replace(lower=jnp.clip(carry[0] - reach, lo_in, hi_in),
                                                      upper=jnp.clip(carry[0] + reach, lo_in, hi_in),
                                                      e_lower=e_lower, e_upper=e_upper), feasibility)
                new, better = step(carry, sub_all, valid_all, problem, curvature, True, missed)
                return new, jnp.where(missed, jnp.where(better, 2.0 * radius, 0.5 * radius), radius)

            return jax.lax.cond(jnp.any(missed & valid_all), run, lambda _: state, None), None

        (carry, _), _ = jax.lax.scan(target_round, (carry, jnp.full((S, k + 1), TRUST_RADIUS)), None,
                                     length=target_rounds)
        valid = valid_all
        # Points may have left their leaf.
        leaf = jnp.where(valid, tree.apply(carry[0].reshape(-1, m)).reshape(S, k + 1), leaf)
    x_cf, y_bb, j_bb = carry
    order = jnp.lexsort((j_bb, jnp.where(valid, miss(y_bb), jnp.inf)), axis=1)[:, :k]
    pick = lambda a: jnp.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)
    return pick(x_cf), pick(leaf), pick(valid), pick(y_bb)


def black_box_at(black_box, x_cf, use, x, n):
    """The black box at x_cf (B, k, m) where ``use`` (B, k), at the state x (B, m) elsewhere
    (so it never sees a placeholder): (B, k, n)."""
    B, k, m = x_cf.shape
    safe = jnp.where(use[..., None], x_cf, x[:, None, :]).reshape(B * k, m)
    return call_black_box(black_box, safe, n).reshape(B, k, n)


def black_box_jacobian(black_box, x, n):
    """The black box's Jacobian at each row of x (B, m), forward mode over the whole batch
    (the black box maps each row on its own): (B, n, m)."""
    B, m = x.shape
    padded = pad_rows(x, -B % MIN_ROWS)
    directions = jnp.broadcast_to(jnp.eye(m, dtype=x.dtype)[:, None, :], (m,) + padded.shape)
    along = lambda d: jax.jvp(lambda z: call_black_box(black_box, z, n), (padded,), (d,))[1]
    return jax.vmap(along, out_axes=2)(directions)[:B]


def call_black_box(black_box, x, n):
    """The black box's outputs at the states x (B, m), called on a multiple of
    :data:`lmtcfe_jax.batching.MIN_ROWS` rows (a network's bits for one row can depend on
    how many rows it is called with): (B, n) float32."""
    B = x.shape[0]
    x = pad_rows(x, -B % MIN_ROWS)
    y = black_box(x)
    if not hasattr(y, "shape") or isinstance(y, (tuple, list)):   # jnp.asarray would stack a tuple silently
        raise TypeError(f"expected black_box to return one array of shape (..., {n}) (the {n} outputs last), "
                        f"got a {type(y).__name__}")
    y = jnp.asarray(y, jnp.float32)
    if y.ndim == 1 and n == 1:
        y = y[:, None]
    if y.shape != (x.shape[0], n):
        raise ValueError(f"expected black_box to map ({x.shape[0]}, {x.shape[1]}) states to "
                         f"({x.shape[0]}, {n}) outputs, got {y.shape}")
    return y[:B]
