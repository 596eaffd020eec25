"""Branch and bound over the candidate leaves of a chunk of states: each state's leaves
are opened in order of their lower bound on J and solved exactly until no remaining leaf's
bound is below the state's k-th best J, so the result equals solving every candidate."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from lmtcfe_jax.batching import clear_of_epilogue, map_selected_chunks, vmap_clear_of_epilogue
from lmtcfe_jax.compilation import sum_in_order
from lmtcfe_jax.minimal_change import (change_intervals, change_margin, distance_lower_bounds, knapsack_costs,
                                       solve_band, solve_band_lp, solve_band_lps, solve_change)
from lmtcfe_jax.options import ExplainOptions
from lmtcfe_jax.ordering import box_distance, tree_order_key
from lmtcfe_jax.problem import (Constraints, LeafProblem, Weights, box_offsets, feasible_box, feasible_box_offsets,
                                input_boxes, leaf_problem,
                                lower_bounds, matvec, objective, refined_lower_bound)
from lmtcfe_jax.solve import convex_target_lanes, output_bounds_met, solve_leaf, subset_enumeration

FEASIBILITY_TOLERANCE = 1e-4   # a counterfactual's feasibility residual at most this
# Refined bounds: pairs refined per step, in solve slots (refining one costs a fraction of
# solving it).
REFINE_SLOTS = 4
# A step whose open pairs fit in 1/FEW_SLOTS_SHARE of the slots solves only that many lanes
# (where those are at least FEW_LANES_MIN): a search's late steps have few open pairs left
# (the docking-size band in one piece: 522, 63, 11 and 2 of 8,192 slots), and every lane
# dealt is solved, picked or not. Side by side: 15.4k -> 20.1k states/s, with 1/2 and 1/64
# as well 21.4k but compiled for 4 s more. Small steps (chunks of states) gain nothing
# and would compile the step twice.
FEW_SLOTS_SHARE = 8
FEW_LANES_MIN = 256


def candidate_leaves(tree, x, state_leaf, cons, wts, num_candidates, ordering):
    """(B, K) leaves to search per state, nearest first by the chosen ordering."""
    L = tree.num_leaves
    if num_candidates == L:
        return jnp.broadcast_to(jnp.arange(L, dtype=jnp.int32), (x.shape[0], L))
    if ordering == "tree":
        key = jnp.where(tree.leaf_mask[None, :], tree_order_key(tree, state_leaf),
                        jnp.iinfo(jnp.int32).max)
    else:
        boxes = jax.vmap(lambda l, xi: feasible_box(tree, l, xi, cons), (0, None))
        lower, upper, ok = jax.vmap(lambda xi: boxes(jnp.arange(L), xi))(x)
        key = jnp.where(ok, box_distance(x, lower, upper, wts.feature), jnp.inf)
    # top_k keeps the lower index first among equal keys.
    _, idx = top_k(-key.astype(jnp.float32), num_candidates)
    return idx.astype(jnp.int32)


def branch_and_bound(tree, x, r, state_leaf, j_self, *, cons, wts, curvature, options: ExplainOptions):
    """Branch and bound over the candidate leaves of S states at once.

    A state's leaf is open while unsolved with a lower bound on J below the state's k-th
    best J (and, in contrast mode, below J(x) in its own leaf, ``j_self``). Each step solves
    S * ``leaf_chunk`` open (state, leaf) pairs, each state's in order of bound, dealt
    round-robin over the states with open leaves (up to 4 * ``leaf_chunk`` each), so a state
    with many open leaves takes the slots others no longer need. Where the options use
    refined bounds (:meth:`ExplainOptions.uses_refined_bounds`), a state's leaves beyond its
    ``leaf_chunk`` lowest bounds are solved only once their bound is refined (dealt the same
    way, REFINE_SLOTS times as many per step) and still open. Where the bounds are exact
    (:meth:`ExplainOptions.uses_exact_bounds`) the k lowest are solved and nothing else.
    The result equals solving every candidate.

    x: (S, m), r: (S, n) reference output (contrast) or target, state_leaf, j_self: (S,).
    Returns x_cf (S, k, m), leaf (S, k), J (S, k), whether any leaf is feasible (S,).
    """
    num_explanations, num_candidates, ordering = options.num_explanations, options.num_candidates, options.ordering
    leaf_chunk, solver, contrast = options.leaf_chunk, options.solver, options.contrast
    feasibility = options.feasibility
    S, m = x.shape
    k = num_explanations
    problem = jax.vmap(lambda *a: requirement_problem(leaf_problem(*a), cons, options), (None, 0, 0, 0, None))
    solve = clear_of_epilogue(lanes_leaf_solver(options, cons), (0, None, 0))
    objectives = jax.vmap(objective, (0, 0, None))
    if options.distance_only and options.uses_exact_bounds(r.shape[1], m) and num_candidates == tree.num_leaves:
        cand, bound = nearest_leaf_optima(tree, x, r, k, cons, wts, options)
        return _solve_best(tree, x, r, cand, bound, k, cons, wts, curvature, problem, solve, objectives, options)
    cand = candidate_leaves(tree, x, state_leaf, cons, wts, num_candidates, ordering)  # (S, K)
    K = cand.shape[1]
    slots = S * min(leaf_chunk, K)
    depth = min(K, 4 * leaf_chunk)    # the most leaves one state takes in a step
    few_lanes = slots // FEW_SLOTS_SHARE
    if options.distance_only and not options.sparse and feasibility is None and K == tree.num_leaves:
        # Every leaf's offsets from its box cut once, features first: no (S, K, m) boxes
        # gathered per pair and transposed (the band: 22 -> 8 us per state in the profile).
        d_lower, d_upper, feasible = feasible_box_offsets(tree, x, cons)
        bound = requirement_optima_bounds(x, r, d_lower, d_upper, tree.coef, tree.intercept, feasible, cons, wts,
                                          options)
    else:
        boxes = jax.vmap(jax.vmap(feasible_box, (None, 0, None, None)), (None, 0, 0, None))
        lower, upper, feasible = boxes(tree, cand, x, cons)                   # (S, K, m), (S, K)
        if feasibility is not None:
            lower, upper = feasibility.tighten(lower, upper)
            feasible = feasible & jnp.all(lower <= upper, axis=-1)
        if K == tree.num_leaves:  # all leaves, in order: no per-state copies
            coef, intercept = tree.coef, tree.intercept
        else:
            coef, intercept = tree.coef[cand], tree.intercept[cand]
        if options.distance_only:
            bound = requirement_lower_bounds(x, r, lower, upper, coef, intercept, feasible, cons, wts, options)
        else:
            bound = lower_bounds(x, r, lower, upper, coef, intercept, feasible, cons, wts, contrast)
    # In contrast mode nothing at or above J(x) counts.
    ceiling = jnp.where(contrast, j_self, jnp.inf)
    if options.uses_exact_bounds(r.shape[1], m):
        return _solve_best(tree, x, r, cand, bound, k, cons, wts, curvature, problem, solve, objectives, options)
    state_ids = jnp.arange(S)

    def threshold(best_j):
        return jnp.minimum(best_j[:, k - 1], ceiling)

    def deal(neg_bound, nearest, best_j, count):
        """Up to ``count`` open pairs among each state's eligible pairs by bound, lowest
        first (``neg_bound`` (S, per_state) their bounds negated, ``nearest`` their columns
        in cand), dealt round-robin: every state's first open leaf, then every state's
        second, ... The (owner, position) pairs are distinct, picked or not. Returns picked,
        owner, offset (its rank among the state's), position (its column in cand)."""
        per_state = nearest.shape[1]
        open_count = jnp.sum(-neg_bound < threshold(best_j)[:, None], axis=1)
        is_open = jnp.arange(per_state)[None, :] < open_count[:, None]
        # Each pair's slot, counted (a sort of the S * per_state pairs cost more than the
        # solves it dealt): the open pairs in round-robin order, then the others in index order.
        opened = is_open.astype(jnp.int32)
        per_offset = jnp.sum(opened, axis=0)
        rank = (jnp.cumsum(per_offset) - per_offset)[None, :] + jnp.cumsum(opened, axis=0) - opened
        closed = 1 - opened.reshape(-1)
        place = jnp.where(is_open.reshape(-1), rank.reshape(-1), jnp.sum(per_offset) + jnp.cumsum(closed) - closed)
        pairs = S * per_state
        flat = jnp.zeros(pairs, jnp.int32).at[place].set(jnp.arange(pairs, dtype=jnp.int32), unique_indices=True)
        flat = flat[:count]
        owner, offset = flat // per_state, flat % per_state
        return jnp.arange(count) < jnp.sum(per_offset), owner, offset, nearest[owner, offset]

    def solve_step(remaining, best_j, best_x, best_leaf, eligible):
        """Solves the open pairs of ``eligible`` (up to the slots), in ``few_lanes`` lanes
        where those hold them."""
        listed = top_k(-eligible, depth)          # (S, depth), by bound
        if few_lanes < FEW_LANES_MIN:
            return solve_lanes(slots, remaining, best_j, best_x, best_leaf, listed)
        open_pairs = jnp.sum(-listed[0] < threshold(best_j)[:, None])
        return jax.lax.cond(open_pairs <= few_lanes, functools.partial(solve_lanes, few_lanes),
                            functools.partial(solve_lanes, slots), remaining, best_j, best_x, best_leaf, listed)

    def solve_lanes(lanes, remaining, best_j, best_x, best_leaf, listed):
        picked, owner, offset, position = deal(*listed, best_j, lanes)
        leaves = cand[owner, position]
        sub = tightened(problem(tree, leaves, x[owner], r[owner], cons), feasibility)
        x_new = solve(sub, wts, curvature[leaves])
        usable = usable_points(sub, x_new, x[owner], wts, options, cons)
        x_new = jnp.where(usable[:, None], x_new, sub.x)
        j = objectives(sub, x_new, wts)
        ok = picked & sub.feasible & jnp.isfinite(remaining[owner, position]) & usable & (j < ceiling[owner])
        j = jnp.where(ok, j, jnp.inf)
        # Each state's new solutions, merged with its k best.
        new_j = jnp.full((S, depth), jnp.inf).at[owner, offset].min(j)
        new_x = jnp.zeros((S, depth, m), x.dtype).at[owner, offset].set(x_new)
        new_leaf = jnp.full((S, depth), -1, jnp.int32).at[owner, offset].set(leaves)
        neg, top = top_k(-jnp.concatenate([best_j, new_j], axis=1), k)
        best_x = jnp.take_along_axis(jnp.concatenate([best_x, new_x], axis=1), top[..., None], axis=1)
        best_leaf = jnp.take_along_axis(jnp.concatenate([best_leaf, new_leaf], axis=1), top, axis=1)
        # Unpicked pairs keep their bound.
        remaining = remaining.at[owner, position].set(jnp.where(picked, jnp.inf, remaining[owner, position]))
        return remaining, -neg, best_x, best_leaf

    def is_open(bounds, best_j):
        return jnp.any(bounds < threshold(best_j)[:, None])

    init = (bound, jnp.full((S, k), jnp.inf), jnp.zeros((S, k, m), x.dtype), jnp.full((S, k), -1, jnp.int32))
    if not options.uses_refined_bounds(r.shape[1], m):
        _, best_j, best_x, best_leaf = jax.lax.while_loop(
            lambda carry: is_open(carry[0], carry[1]), lambda carry: solve_step(*carry, carry[0]), init)
        return best_x, best_leaf, best_j, jnp.isfinite(jnp.min(bound, axis=1))

    # Each step solves open leaves whose bound is refined (to begin with, each state's
    # leaf_chunk lowest bounds: those are solved first whatever their refined bound), then
    # refines up to REFINE_SLOTS times the solve slots of the open leaves not yet refined.
    refine_bound = vmap_clear_of_epilogue(refined_lower_bound, (0, None, None))
    refine_depth = min(K, REFINE_SLOTS * depth)

    def refine_step(remaining, unrefined, best_j, waiting):
        picked, owner, _, position = deal(*top_k(-waiting, refine_depth), best_j,
                                          min(REFINE_SLOTS * slots, S * refine_depth))
        sub = problem(tree, cand[owner, position], x[owner], r[owner], cons)
        old = remaining[owner, position]
        tighter = jnp.where(picked, jnp.maximum(old, refine_bound(sub, wts, solver.refine_sweeps)), old)
        return (remaining.at[owner, position].set(tighter),
                unrefined.at[owner, position].set(unrefined[owner, position] & ~picked))

    def body(carry):
        remaining, unrefined, best_j, best_x, best_leaf = carry
        ready = jnp.where(unrefined, jnp.inf, remaining)
        remaining, best_j, best_x, best_leaf = jax.lax.cond(
            is_open(ready, best_j), solve_step, lambda *a: a[:4], remaining, best_j, best_x, best_leaf, ready)
        waiting = jnp.where(unrefined, remaining, jnp.inf)
        remaining, unrefined = jax.lax.cond(is_open(waiting, best_j), refine_step, lambda a, b, *_: (a, b),
                                            remaining, unrefined, best_j, waiting)
        return remaining, unrefined, best_j, best_x, best_leaf

    _, first = top_k(-bound, min(leaf_chunk, K))
    unrefined = jnp.ones_like(feasible).at[state_ids[:, None], first].set(False)
    _, _, best_j, best_x, best_leaf = jax.lax.while_loop(
        lambda carry: is_open(carry[0], carry[2]), body, (init[0], unrefined) + init[1:])
    return best_x, best_leaf, best_j, jnp.isfinite(jnp.min(bound, axis=1))


def top_k(values: jax.Array, k: int):
    """``jax.lax.top_k`` with each output behind an optimization barrier. XLA on CPU runs a
    top_k as its TopK call only where the users take leading slices of both outputs; folded
    into other slices (the (k+1)-th value apart, say) it becomes a stable sort of every row,
    13x slower for 17 of 312 (docs/performance.md, "top_k")."""
    # Per output: one barrier over the pair crashed XLA 0.10.2 compiling for 4 devices.
    return tuple(jax.lax.optimization_barrier(out) for out in jax.lax.top_k(values, k))


def lowest(bound: jax.Array) -> jax.Array:
    """Column of each row's lowest value, the first among equals (top_k's choice): (S, K)
    -> (S, 1). A min and a masked index min, which XLA on CPU runs faster than top_k or
    argmin (a two-operand reduction)."""
    columns = jnp.arange(bound.shape[1])
    first = jnp.min(jnp.where(bound == jnp.min(bound, axis=1, keepdims=True), columns, bound.shape[1] - 1), axis=1)
    return first[:, None]


def tightened(sub: LeafProblem, feasibility) -> LeafProblem:
    """Leaf problems with their boxes tightened to the feasibility set's bounding box."""
    if feasibility is None:
        return sub
    lower, upper = feasibility.tighten(sub.lower, sub.upper)
    return sub._replace(lower=lower, upper=upper,
                        feasible=sub.feasible & jnp.all(lower <= upper, axis=-1))


def usable_points(sub: LeafProblem, x_new, x, wts, options: ExplainOptions, cons: Constraints):
    """Solver points x_new (..., m) of the states x (..., m) that meet the output bounds, the
    feasibility projection and the mode's requirement (contrast: a feature changes; change:
    the asked change of the output, to 1e-5 output scales): (...) bool."""
    e = sub.e0 + matvec(sub.coef, x_new - sub.x)
    met = output_bounds_met
    for _ in range(x_new.ndim - 1):
        met = jax.vmap(met, (0, None, 0))
    ok = met(sub, wts, e) & jnp.all(jnp.isfinite(x_new), axis=-1)
    if options.feasibility is not None:
        ok = ok & (options.feasibility.residual(x_new) <= FEASIBILITY_TOLERANCE)
    if options.contrast:
        ok = ok & jnp.any(jnp.abs(x_new - x) > wts.change_tol, axis=-1)
    if options.mode == "change":
        ok = ok & (change_margin(e, cons.change_up, cons.change_down, 1 / jnp.sqrt(wts.output))[0] >= -1e-5)
    return ok


def _solve_best(tree, x, r, cand, bound, k, cons, wts, curvature, problem, solve, objectives, options):
    """Where each bound is its leaf's optimum: no search, the k best leaves by bound solved
    (each solve checked by ``usable_points``). Returns as :func:`branch_and_bound`."""
    S, m = x.shape
    position = lowest(bound) if k == 1 else top_k(-bound, k)[1]   # (S, k)
    owner, position = jnp.repeat(jnp.arange(S), k), position.reshape(-1)
    leaves = cand[owner, position]
    sub = problem(tree, leaves, x[owner], r[owner], cons)
    x_new = solve(sub, wts, curvature[leaves])
    j = objectives(sub, x_new, wts)
    ok = sub.feasible & jnp.isfinite(bound[owner, position]) & usable_points(sub, x_new, x[owner], wts, options, cons)
    neg, top = top_k(-jnp.where(ok, j, jnp.inf).reshape(S, k), k)
    best_x = jnp.take_along_axis(x_new.reshape(S, k, m), top[..., None], axis=1)
    return (best_x, jnp.take_along_axis(leaves.reshape(S, k), top, axis=1), -neg,
            jnp.isfinite(jnp.min(bound, axis=1)))


def requirement_problem(sub: LeafProblem, cons: Constraints, options: ExplainOptions) -> LeafProblem:
    """The leaf problem with the hard target band as bounds on its output error (within
    the output bounds); unchanged in the other modes."""
    if not options.target_band:
        return sub
    return sub._replace(e_lower=jnp.maximum(sub.e_lower, -cons.band), e_upper=jnp.minimum(sub.e_upper, cons.band))


def closed_form_solver(options: ExplainOptions, cons: Constraints):
    """The closed-form per-leaf solver of minimal change, or of the hard band with one
    output: solve(sub, wts) -> x' (m,), D (); None in the other modes."""
    if options.mode == "change":
        return lambda sub, wts: solve_change(sub, wts, cons.change_up, cons.change_down, options.sparse)
    if options.target_band and cons.output_lower.shape[0] == 1:
        return lambda sub, wts: solve_band(sub, wts, options.sparse)
    return None


def lanes_leaf_solver(options: ExplainOptions, cons: Constraints):
    """The exact per-leaf solver of the options' mode over lanes: solve(sub, wts, curvature)
    with sub and curvature (P, ...) -> (P, m)."""
    closed_form = closed_form_solver(options, cons)
    if closed_form is not None:
        one = lambda sub, wts, curvature: closed_form(sub, wts)[0]
    elif options.target_band and not options.sparse:
        # Worked lanes last: vmapping the one-lane LP ran as gathers and scatters per lane.
        return lambda sub, wts, curvature: solve_band_lps(sub, wts)[0]
    elif (options.mode == "target" and not options.target_band and cons.output_lower.shape[0] > 1
          and not (options.sparse or options.output_bounded or options.feasibility is not None)):
        return lambda sub, wts, curvature: convex_target_lanes(sub, wts, curvature, options.solver)
    elif options.target_band and cons.input_lower.shape[0] <= options.solver.max_subset_dim:
        # Exact L0: the exact LP per support.
        one = lambda sub, wts, curvature: subset_enumeration(sub, wts, lambda q: solve_band_lp(q, wts)[0])
    else:
        one = functools.partial(solve_leaf, opts=options.solver, contrast=options.contrast,
                                output_bounded=options.output_bounded or options.target_band, sparse=options.sparse,
                                feasibility=options.feasibility)
    return jax.vmap(one, (0, None, 0))


def requirement_lower_bounds(x, r, lower, upper, coef, intercept, feasible, cons: Constraints, wts: Weights,
                             options: ExplainOptions):
    """Lower bounds on D (the distance alone) for the modes with a hard requirement. Where
    the leaf problem has a closed form (:meth:`ExplainOptions.uses_exact_bounds`) each
    leaf's optimum; the band with several outputs (no L0), the larger of two relaxations
    of its LP (its outputs' bands one at a time, and the missed bands summed: see
    :func:`_leaf_optima`); with L0, the cost of reaching each leaf's box,
    +inf where the output's range over the box cannot meet the requirement (change: any
    asked (output, direction); band: every output's band, within the output bounds).
    Shapes as :func:`lmtcfe_jax.problem.lower_bounds`."""
    S, n = r.shape
    if not options.sparse:
        offsets = (jnp.moveaxis(lower - x[:, None, :], -1, 0), jnp.moveaxis(upper - x[:, None, :], -1, 0))
        return requirement_optima_bounds(x, r, *offsets, coef, intercept, feasible, cons, wts, options)
    out_lower, out_upper = cons.output_lower - r, cons.output_upper - r            # (S, n)
    if options.mode == "change":
        lo, hi = change_intervals(cons.change_up, cons.change_down, out_lower, out_upper)   # (S, 2n)
    else:
        lo, hi = jnp.maximum(out_lower, -cons.band), jnp.minimum(out_upper, cons.band)
    if coef.ndim == 3:
        coef, intercept = coef[None], intercept[None]
    return distance_lower_bounds(x, lower, upper, coef, intercept, r, feasible, wts, lo, hi,
                                 any_of=options.mode == "change")


def requirement_optima_bounds(x, r, d_lower, d_upper, coef, intercept, feasible, cons, wts, options):
    """:func:`requirement_lower_bounds` without L0, from the boxes' offsets from the states,
    features first (d_lower, d_upper (m, S, K)): each leaf's optimum where it has a closed
    form, else the band's relaxations (:func:`_leaf_optima`)."""
    optima = _leaf_optima(x, r, d_lower, d_upper, coef, intercept, feasible, cons, wts, options)
    if options.uses_exact_bounds(r.shape[1], x.shape[1]):
        return optima
    # The band's relaxations bound it below; shrunk by a relative 1e-5, so that float32
    # rounding never puts a bound above its leaf's solved D.
    return optima * (1 - 1e-5)


# Closed-form modes with at least NEAREST_FIRST_FEATURES features: each state's exact optima
# are computed first in NEAREST_LEAVES leaves, its nearest by :func:`_reach_costs`; the
# others only where one of them might beat those (4 against 8, side by side: the docking
# job's search 14.1 -> 10.8 us per state, docking-size uniform states 47.8k -> 47.5k
# states/s). With fewer features every leaf's optimum costs about what its bound and the
# selection do.
NEAREST_FIRST_FEATURES = 5
NEAREST_LEAVES = 4
# States whose nearest leaves do not settle them get every leaf's optimum, this many at a time.
UNSETTLED_CHUNK = 64
MOSTLY_SETTLED = 0.5


def nearest_leaf_optima(tree, x, r, k, cons, wts, options):
    """Each state's exact optima D (closed-form modes, no L0) in :data:`NEAREST_LEAVES` (at
    least k) of its leaves that hold its k best: its nearest leaves by :func:`_reach_costs`,
    where the next nearest leaf's bound exceeds their k-th best D (no other leaf can then do better, nor tie); else the k
    best of every leaf. Leaves in index order (so ties go to the lower index, as over every
    leaf), with their D: (S, T) int32, (S, T)."""
    L = tree.num_leaves
    T = min(max(NEAREST_LEAVES, k), L)
    if T == L or x.shape[1] < NEAREST_FIRST_FEATURES:
        d_lower, d_upper, feasible = feasible_box_offsets(tree, x, cons)
        optima = _leaf_optima(x, r, d_lower, d_upper, tree.coef, tree.intercept, feasible, cons, wts, options)
        return jnp.broadcast_to(jnp.arange(L, dtype=jnp.int32), optima.shape), optima
    lower, upper = input_boxes(tree, cons)
    reach = _reach_costs(tree, x, r, lower, upper, cons, wts, options)
    neg_reach, nearest = top_k(-reach, T + 1)
    leaves = jnp.sort(nearest[:, :T], axis=1)
    # The T leaves' offsets from their boxes, not gathered from every leaf's: those are
    # never made (an (m, S, L) array, written and read again).
    d_lower, d_upper, non_empty = box_offsets(lower[leaves], upper[leaves], x, cons)
    optima = _leaf_optima(x, r, d_lower, d_upper, tree.coef[leaves], tree.intercept[leaves],
                          non_empty & tree.leaf_mask[leaves], cons, wts, options)
    kth_best = -top_k(-optima, k)[0][:, k - 1]
    settled = -neg_reach[:, T] > kth_best

    def best_of_every_leaf(x, r, *_):
        d_lower, d_upper, feasible = feasible_box_offsets(tree, x, cons)
        all_optima = _leaf_optima(x, r, d_lower, d_upper, tree.coef, tree.intercept, feasible, cons, wts, options)
        best = jnp.sort(top_k(-all_optima, T)[1], axis=1)
        return best, jnp.take_along_axis(all_optima, best, axis=1)

    # Where most states are unsettled, every leaf for all of them costs less than gathering.
    return jax.lax.cond(jnp.mean(settled) < MOSTLY_SETTLED, lambda: best_of_every_leaf(x, r),
                        lambda: map_selected_chunks(best_of_every_leaf, (x, r), (leaves, optima), ~settled,
                                                    UNSETTLED_CHUNK))


def _asks(i, cons, options, out_lower, out_upper):
    """The intervals [lo, hi] of output i's error the closed-form modes ask for, within its
    output bounds (out_lower, out_upper: error bounds (S, 1, n)), and whether each is
    asked: change, up then down; band, the band."""
    if options.mode == "change":
        asks = ((cons.change_up[i], jnp.inf, jnp.isfinite(cons.change_up[i])),
                (-jnp.inf, -cons.change_down[i], jnp.isfinite(cons.change_down[i])))
    else:
        asks = ((-cons.band[i], cons.band[i], True),)
    return [(jnp.maximum(lo, out_lower[..., i]), jnp.minimum(hi, out_upper[..., i]), asked) for lo, hi, asked in asks]


def _leaf_optima(x, r, d_lower, d_upper, coef, intercept, feasible, cons, wts, options):
    """D at each leaf's exact optimum (closed-form modes, no L0; see
    :func:`lmtcfe_jax.minimal_change.knapsack_costs`) from the boxes' offsets from the
    states, features first (d_lower, d_upper (m, S, K)), coef (K, n, m) or (S, K, n, m):
    (S, K), +inf where none. Change: the cheapest asked (output, direction); band: the
    largest of the outputs' optima, each output's band alone within its bounds (the
    optimum with one output), and with several outputs of the missed bands summed into one
    (:func:`_combined_band_cost`): a lower bound on the leaf's optimum."""
    S, n = r.shape
    if coef.ndim == 3:
        coef, intercept = coef[None], intercept[None]
    out_lower, out_upper = (cons.output_lower - r)[:, None, :], (cons.output_upper - r)[:, None, :]   # (S, 1, n)
    change = options.mode == "change"
    best = jnp.full(feasible.shape, jnp.inf if change else 0.0)
    outputs = []
    for i in range(n):
        c = jnp.moveaxis(coef[..., i, :], -1, 0)                              # (m, S|1, K)
        e0 = jnp.sum(coef[..., i, :] * x[:, None, :], axis=-1) + intercept[..., i] - r[:, None, i]
        for lo, hi, asked in _asks(i, cons, options, out_lower, out_upper):
            cost = knapsack_costs(d_lower, d_upper, c, e0, lo, hi, wts.feature)
            best = jnp.minimum(best, jnp.where(asked, cost, jnp.inf)) if change else jnp.maximum(best, cost)
            outputs.append((c, e0, lo, hi))
    if not change and n > 1:
        best = jnp.maximum(best, _combined_band_cost(d_lower, d_upper, outputs, wts))
    return jnp.where(feasible, best, jnp.inf)


def _combined_band_cost(d_lower, d_upper, outputs, wts):
    """The band's bands (c (m, ...), e0, lo, hi) summed into one requirement, weighted by
    how far each is missed at the box point nearest the state (u_i > 0 where e_i must rise
    to lo_i, < 0 where it must fall to hi_i): u . e >= sum of u_i times the band edge it
    must reach, implied by the bands together. Its exact optimum (a fractional knapsack)
    bounds the band's optimum below where the outputs pull on the same features."""
    m = d_lower.shape[0]
    near = [jnp.clip(0.0, d_lower[j], d_upper[j]) for j in range(m)]
    weights, edge = [], 0.0
    for (c, e0, lo, hi), v in zip(outputs, wts.output):
        e_near = e0 + sum_in_order(c[j] * near[j] for j in range(m))
        u = jnp.where(e_near < lo, v * (lo - e_near), jnp.where(e_near > hi, -v * (e_near - hi), 0.0))
        u = jnp.where(lo > hi, 0.0, u)   # an empty band: its own optimum is +inf already
        weights.append(u)
        edge = edge + jnp.where(u > 0, u * lo, jnp.where(u < 0, u * hi, 0.0))
    coef = jnp.stack([sum_in_order(u * c[j] for u, (c, *_) in zip(weights, outputs)) for j in range(m)])
    e0 = sum_in_order(u * e0 for u, (_, e0, *_) in zip(weights, outputs))
    return knapsack_costs(d_lower, d_upper, coef, e0, edge, jnp.inf, wts.feature)


def _reach_costs(tree, x, r, lower, upper, cons, wts, options):
    """Lower bounds on :func:`_leaf_optima` for S states x (S, m), r (S, n) over every
    leaf, from the leaves' boxes within the input bounds (lower, upper (L, m)): the
    weighted distance to the box point p nearest the state, plus, where the output error
    at p falls short of every asked interval, the least shortfall at the leaf's lowest
    price (a unit of output i costs at least min_j w_j / |c_ij| over the mutable features,
    whatever the box's room); +inf where the box is empty (or misses an immutable
    feature's value). Slacks for round-off (1e-5 of the terms' sizes) keep a bound from
    ever exceeding its optimum: (S, L).

    O(n m) per (state, leaf) pair. At docking size (uniform states, throughput.py's) its 4
    nearest leaves settle 90% of the states and 8 settle 98.9%, where the distance alone
    (with the output ranges' reach) settled 0% and 0.2%."""
    m = x.shape[1]
    coef, intercept = tree.coef, tree.intercept                               # (L, n, m), (L, n)
    moves = ~cons.immutable & (coef != 0)
    lowest_price = jnp.min(jnp.where(moves, wts.feature / jnp.where(moves, jnp.abs(coef), 1.0), jnp.inf), axis=-1)
    coef_size = jnp.sum(jnp.abs(coef), axis=-1)                               # (L, n)
    out_lower, out_upper = (cons.output_lower - r)[:, None, :], (cons.output_upper - r)[:, None, :]
    d_lower, d_upper, non_empty = box_offsets(lower, upper, x, cons)
    near = [jnp.clip(0.0, d_lower[j], d_upper[j]) for j in range(m)]
    cost = sum_in_order(wts.feature[j] * jnp.abs(near[j]) for j in range(m))
    point = [x[:, None, j] + near[j] for j in range(m)]
    largest_point = functools.reduce(jnp.maximum, [jnp.abs(p) for p in point])
    shortfall_cost = jnp.full(cost.shape, jnp.inf)
    for i in range(r.shape[1]):
        e_near = sum_in_order(coef[None, :, i, j] * point[j] for j in range(m)) + intercept[None, :, i] - r[:, None, i]
        slack = 1e-5 * (jnp.abs(intercept[None, :, i]) + jnp.abs(r[:, None, i]) + largest_point * coef_size[None, :, i])
        for lo, hi, asked in _asks(i, cons, options, out_lower, out_upper):
            shortfall = jnp.maximum(jnp.maximum(lo - (e_near + slack), (e_near - slack) - hi), 0.0)
            price = jnp.where(shortfall > 0, shortfall * lowest_price[None, :, i], 0.0)
            shortfall_cost = jnp.minimum(shortfall_cost, jnp.where(asked & (lo <= hi), price, jnp.inf))
    # A shortfall's bound shrunk by a relative 1e-5: its optimum sums other rounded terms.
    bound = jnp.where(shortfall_cost > 0, (cost + shortfall_cost) * (1 - 1e-5), cost)
    return jnp.where(non_empty & tree.leaf_mask[None, :], bound, jnp.inf)
