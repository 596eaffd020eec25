"""The black box in explain(): its calls, and the correction of the surrogate's
counterfactuals with the black box's linearisation (Gauss-Newton rounds in the leaf box,
then trust-region rounds towards the target band)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from lmtcfe_jax.batching import MIN_ROWS, clear_of_epilogue, map_selected_chunks, pad_rows
from lmtcfe_jax.branch_and_bound import lanes_leaf_solver, requirement_problem, tightened, usable_points
from lmtcfe_jax.minimal_change import change_margin
from lmtcfe_jax.options import ExplainOptions
from lmtcfe_jax.problem import leaf_problem, matvec, objective_of_error
from lmtcfe_jax.solve import leaf_curvature, solve_leaf

CORRECTION_CHUNK = 256   # states per chunk of the correction rounds
TARGET_CHUNK = 64   # tracks per chunk of the target rounds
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


def _aim(cons):
    """The constraints correction aims at: past the requirement by CHANGE_AIM / BAND_AIM."""
    return cons._replace(
        change_up=None if cons.change_up is None else CHANGE_AIM * cons.change_up,
        change_down=None if cons.change_down is None else CHANGE_AIM * cons.change_down,
        band=None if cons.band is None else BAND_AIM * cons.band)


class _Rounds:
    """What the correction rounds of S states share: their leaf problems (aimed past the
    requirement), the black box's linearisation, one solve-and-keep step, the ranking."""

    def __init__(self, x, r, *, cons, wts, output_scale, options: ExplainOptions):
        self.x, self.r, self.cons, self.wts, self.output_scale, self.options = x, r, cons, wts, output_scale, options
        self.aim = _aim(cons)

    def of_rows(self, x, r):
        """The same rounds for other states x (B, m), r (B, n) (a chunk of them)."""
        return _Rounds(x, r, cons=self.cons, wts=self.wts, output_scale=self.output_scale, options=self.options)

    def leaf_problems(self, tree, leaf):
        """The problems of the slots in their leaves (S, k), aimed past the requirement."""
        per_slot = jax.vmap(lambda *a: requirement_problem(leaf_problem(*a), self.aim, self.options),
                            (None, 0, None, None, None))
        sub = jax.vmap(per_slot, (None, 0, 0, 0, None))(tree, jnp.maximum(leaf, 0), self.x, self.r, self.cons)
        return tightened(sub, self.options.feasibility)

    def objective(self, z, y, valid):
        """The black-box J of points z (S, k, m) with outputs y; +inf where not valid."""
        return jnp.where(valid, objective_of_error(z - self.x[:, None, :], y - self.r[:, None, :], self.wts), jnp.inf)

    def miss(self, y):
        """How far outputs y (S, k, n) miss the requirement (0 where met, and in the modes
        without one)."""
        if not self.options.checks_requirement:
            return jnp.zeros(y.shape[:2])
        return requirement_miss(y, self.r, self.cons, self.options, self.output_scale)

    def linearised(self, sub, x_cf, y_bb, valid):
        """The slots' problems with the black box's linearisation, and their curvature."""
        S, slots, m = x_cf.shape
        n = self.r.shape[1]
        at = jnp.where(valid[..., None], x_cf, self.x[:, None, :]).reshape(S * slots, m)
        slope = black_box_jacobian(self.options.black_box, at, n).reshape(S, slots, n, m)
        e0 = y_bb - self.r[:, None, :] - matvec(slope, x_cf - self.x[:, None, :])
        curvature = leaf_curvature(slope.reshape(S * slots, n, m), self.wts.output).reshape(S, slots)
        return sub._replace(coef=slope, e0=e0), curvature

    def step(self, carry, sub, valid, problem, curvature, bounded, move):
        """Solve, then keep the new point where it misses the target by less or, missing it
        by as much, has a lower black-box J (and where ``move``)."""
        options, wts = self.options, self.wts
        x_cf, y_bb, j_bb = carry
        solve_lanes = lanes_leaf_solver(options, self.aim) if options.distance_only else jax.vmap(functools.partial(
            solve_leaf, opts=options.solver, contrast=options.contrast, output_bounded=bounded,
            sparse=options.sparse, feasibility=options.feasibility), (0, None, 0))
        lanes = lambda a: a.reshape((-1,) + a.shape[2:])
        solve = clear_of_epilogue(solve_lanes, (0, None, 0))
        x_new = solve(jax.tree_util.tree_map(lanes, problem), wts, lanes(curvature)).reshape(x_cf.shape)
        # A point short of an unreachable band still counts where it misses by less.
        usable = move & valid & usable_points(problem._replace(e_lower=sub.e_lower, e_upper=sub.e_upper), x_new,
                                              self.x[:, None, :], wts, options, self.aim)
        x_new = jnp.where(usable[..., None], x_new, x_cf)
        y_new = black_box_at(options.black_box, x_new, valid, self.x, self.r.shape[1])
        j_new = jnp.where(usable, self.objective(x_new, y_new, valid), jnp.inf)
        miss_new, miss_old = self.miss(y_new), self.miss(y_bb)
        better = usable & ((miss_new < miss_old) | ((miss_new == miss_old) & (j_new < j_bb)))
        return (jnp.where(better[..., None], x_new, x_cf), jnp.where(better[..., None], y_new, y_bb),
                jnp.where(better, j_new, j_bb)), better

    def best_first(self, x_cf, leaf, valid, y_bb, j_bb, k):
        """The k best slots per state: those meeting the requirement first, then by
        black-box J."""
        order = jnp.lexsort((j_bb, jnp.where(valid, self.miss(y_bb), jnp.inf)), axis=1)[:, :k]
        pick = lambda a: jnp.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)
        return pick(x_cf), pick(leaf), pick(valid), pick(y_bb)


def correct(tree, x, r, x_cf, leaf, valid, y_bb, *, cons, wts, output_scale, options: ExplainOptions, rounds: int,
            chunk: int):
    """``rounds`` Gauss-Newton rounds of black-box correction (``correction_rounds``) of S
    states' k counterfactuals in their leaf boxes, each round on the states that moved in
    the one before (gathered into chunks of ``chunk`` rows): from an unmoved point the
    round would solve the same problem again. x: (S, m), r: (S, n), x_cf: (S, k, m),
    leaf, valid: (S, k), y_bb: (S, k, n) the black box at x_cf. Returns x_cf, leaf, valid,
    y_bb, best first by the black-box objective (in the modes with a requirement, those
    meeting it first)."""
    ctx = _Rounds(x, r, cons=cons, wts=wts, output_scale=output_scale, options=options)

    def chunk_round(x, r, leaf, valid, z, y, j, _):
        rounds = ctx.of_rows(x, r)
        sub = rounds.leaf_problems(tree, leaf)
        problem, curvature = rounds.linearised(sub, z, y, valid)
        (z, y, j), better = rounds.step((z, y, j), sub, valid, problem, curvature, options.output_bounded, True)
        return z, y, j, jnp.any(better, axis=1)

    def correction_round(carry, _):
        return map_selected_chunks(chunk_round, (x, r, leaf, valid), carry, carry[3], chunk), None

    carry = (x_cf, y_bb, ctx.objective(x_cf, y_bb, valid), jnp.any(valid, axis=1))
    (z, y, j, _), _ = jax.lax.scan(correction_round, carry, None, length=rounds)
    return ctx.best_first(z, leaf, valid, y, j, x_cf.shape[1])


def _moving(miss, valid, k):
    """The tracks (S, k + 1) a target round moves: those that miss, of states none of
    whose k counterfactuals meets the requirement yet."""
    missed = (miss > 0) | ~valid
    return missed & jnp.all(missed[:, :k], axis=1, keepdims=True) & valid


def confirm(tree, x, r, y_ref, x_cf, leaf, valid, y_bb, *, cons, wts, output_scale, options: ExplainOptions,
            rounds: int, chunk: int):
    """``rounds`` trust-region rounds (``target_rounds``) on the states none of whose k
    counterfactuals the black box confirms: each state's counterfactuals and one more
    track from the state itself (a counterfactual may sit where the black box cannot
    reach the requirement nearby; the state, with the black box's output there ``y_ref``,
    is the other start). Each round moves the tracks that still miss, of states none of
    whose k counterfactuals meets the requirement yet, gathered into chunks of ``chunk``
    tracks, so the work follows how many miss. Arguments and result as :func:`correct`,
    y_ref: (S, n)."""
    S, k, m = x_cf.shape
    ctx = _Rounds(x, r, cons=cons, wts=wts, output_scale=output_scale, options=options)
    first = valid[:, :1]
    tracks = (jnp.concatenate([x_cf, x[:, None, :]], axis=1), jnp.concatenate([y_bb, y_ref[:, None, :]], axis=1))
    tracks = tracks + (ctx.objective(*tracks, jnp.concatenate([valid, first], axis=1)),)
    leaf_all, valid_all = jnp.concatenate([leaf, leaf[:, :1]], axis=1), jnp.concatenate([valid, first], axis=1)
    selected = jnp.any(_moving(ctx.miss(y_bb), valid, k), axis=1)
    band = 0.9 * options.target_tolerance * output_scale   # a margin for the linearisation's error

    def chunk_round(x, r, leaf, valid, z, y, j, radius):
        # One moving track per row (a slot axis of one). Target mode: the band as output
        # bounds (unless output bounds are given); change mode: the asked change. A trust
        # region around each point over the whole input box in place of the leaf box.
        leaf, valid, z, y, j, radius = (a[:, None] for a in (leaf, valid, z, y, j, radius))
        rounds = ctx.of_rows(x, r)
        sub = rounds.leaf_problems(tree, leaf)
        problem, curvature = rounds.linearised(sub, z, y, valid)
        lo_in = jnp.where(cons.immutable, x, cons.input_lower)[:, None, :]
        hi_in = jnp.where(cons.immutable, x, cons.input_upper)[:, None, :]
        reach = radius[..., None] / wts.feature
        e_lower, e_upper = (problem.e_lower, problem.e_upper) if options.output_bounded or options.mode == "change" \
            else (jnp.maximum(problem.e_lower, -band), jnp.minimum(problem.e_upper, band))
        problem = tightened(problem._replace(lower=jnp.clip(z - reach, lo_in, hi_in),
                                             upper=jnp.clip(z + reach, lo_in, hi_in),
                                             e_lower=e_lower, e_upper=e_upper), options.feasibility)
        (z, y, j), better = rounds.step((z, y, j), sub, valid, problem, curvature, True, valid)
        return z[:, 0], y[:, 0], j[:, 0], jnp.where(better, 2.0 * radius, 0.5 * radius)[:, 0]

    # The rounds gather the moving tracks, not their states: a state whose other track
    # meets the requirement moves one track of two (in the docking job, over half of the
    # states the rounds move).
    rows = lambda a: a.reshape((S * (k + 1),) + a.shape[2:])
    track_inputs = (jnp.repeat(x, k + 1, axis=0), jnp.repeat(r, k + 1, axis=0), rows(leaf_all), rows(valid_all))

    def target_round(carry, _):
        moving = _moving(ctx.miss(carry[1]), valid_all, k)
        moved = map_selected_chunks(chunk_round, track_inputs, tuple(rows(a) for a in carry), rows(moving), chunk)
        return tuple(a.reshape(b.shape) for a, b in zip(moved, carry)), None

    carry, _ = jax.lax.scan(target_round, tracks + (jnp.full((S, k + 1), TRUST_RADIUS),), None, length=rounds)
    z, y, j = carry[:3]
    # Points may have left their leaf.
    leaf_all = jnp.where(valid_all, tree.apply(z.reshape(-1, m)).reshape(S, k + 1), leaf_all)
    best = ctx.best_first(z, leaf_all, valid_all, y, j, k)
    # The other states keep what they had (their order included).
    keep = lambda new, old: jnp.where(selected.reshape((S,) + (1,) * (old.ndim - 1)), new, old)
    return tuple(keep(a, b) for a, b in zip(best, (x_cf, leaf, valid, y_bb)))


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
