r"""The counterfactual problem in one leaf.

For a state :math:`x \in R^m` and a leaf :math:`l` with linear model
:math:`y'(x') = C_l x' + b_l`, both modes minimise

.. math::

    J(x') = \sum_j w_j |x'_j - x_j| + q \sum_i v_i (y'_i(x') - r_i)^2
            + \lambda \|x' - x\|_0

* contrast ("what if"): :math:`q = -\alpha`, :math:`r = y` (the reference output at x);
* target ("why not Y"): :math:`q = +\beta`, :math:`r = Y`;

with :math:`w_j = 1/\mathrm{feature\_scale}_j`, :math:`v_i = 1/\mathrm{output\_scale}_i^2`,
subject to :math:`x'` in the leaf's box and the input bounds, optional output bounds
:math:`lo \le y' \le hi`, and immutable features :math:`x'_j = x_j`. A feature counts as
changed when :math:`|x'_j - x_j| > 10^{-6}\,\mathrm{feature\_scale}_j`.

Writing :math:`e = y' - r = e_0 + C_l (x' - x)` with :math:`e_0 = C_l x + b_l - r` makes
the problem in a leaf depend on the leaf only through its box, :math:`C_l` and
:math:`e_0`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from lmtcfe_jax.compilation import ordered_sum, sort_pairs, sum_in_order
from lmtcfe_jax.tree import FlatTree

CHANGE_TOLERANCE = 1e-6  # in feature scales
# Target-mode bounds: the projection bound costs m^2 per leaf; above this m it costs more
# than it saves (docs/performance.md).
MAX_PROJECTED_DIM = 12


class Weights(NamedTuple):
    """Problem constants shared by every state and leaf."""

    feature: jax.Array      # w: (m,)
    output: jax.Array       # v: (n,)
    change_tol: jax.Array   # (m,) a feature is changed when |dx| exceeds this
    quadratic: jax.Array    # q: scalar, -alpha (contrast) or +beta (target)
    sparsity: jax.Array     # lambda: scalar

    @classmethod
    def of_scales(cls, feature_scale, output_scale, quadratic, sparsity) -> "Weights":
        """The weights of the problem with these scales: w = 1/feature_scale,
        v = 1/output_scale^2, a change tolerance of CHANGE_TOLERANCE feature scales."""
        return cls(feature=1.0 / feature_scale, output=1.0 / output_scale ** 2,
                   change_tol=CHANGE_TOLERANCE * feature_scale, quadratic=quadratic, sparsity=sparsity)


class Constraints(NamedTuple):
    """Constraints shared by every state: input bounds, output bounds, immutables."""

    input_lower: jax.Array   # (m,)
    input_upper: jax.Array   # (m,)
    output_lower: jax.Array  # (n,) -inf where unbounded
    output_upper: jax.Array  # (n,) +inf where unbounded
    immutable: jax.Array     # (m,) bool
    # Minimal-change contrast: the least change asked of each output, up and down, in its
    # units (+inf: not asked). Hard target band: its half-width around the target.
    change_up: jax.Array | None = None    # (n,)
    change_down: jax.Array | None = None  # (n,)
    band: jax.Array | None = None         # (n,)


class LeafProblem(NamedTuple):
    """One state's problem in one leaf (vmapped over leaves and states)."""

    x: jax.Array      # (m,) the state
    lower: jax.Array  # (m,) feasible box: leaf box, input bounds, immutables
    upper: jax.Array  # (m,)
    coef: jax.Array   # C: (n, m)
    e0: jax.Array     # (n,) y'(x) - r
    e_lower: jax.Array  # (n,) output bounds as bounds on e
    e_upper: jax.Array  # (n,)
    feasible: jax.Array  # () bool: box non-empty and leaf real


def feasible_box(tree: FlatTree, leaf: jax.Array, x: jax.Array, cons: Constraints):
    """Closed box of points of ``leaf`` allowed for state ``x``. leaf: (), x: (m,) ->
    lower, upper: (m,), non_empty: (). Leaf lower bounds are exclusive, so the
    closed box starts one float32 step above them: tree.apply then maps every point of
    the box to the leaf."""
    lower = jnp.nextafter(tree.leaf_lower[leaf], jnp.inf)
    lower = jnp.maximum(lower, cons.input_lower)
    upper = jnp.minimum(tree.leaf_upper[leaf], cons.input_upper)
    fixed_ok = (lower <= x) & (x <= upper)
    lower = jnp.where(cons.immutable, x, lower)
    upper = jnp.where(cons.immutable, x, upper)
    non_empty = jnp.all((lower <= upper) & (fixed_ok | ~cons.immutable))
    return lower, upper, non_empty & tree.leaf_mask[leaf]


def input_boxes(tree: FlatTree, cons: Constraints):
    """Every leaf's closed box within the input bounds (before the immutables' checks):
    lower, upper (L, m)."""
    return (jnp.maximum(jnp.nextafter(tree.leaf_lower, jnp.inf), cons.input_lower),
            jnp.minimum(tree.leaf_upper, cons.input_upper))


def box_offsets(lower: jax.Array, upper: jax.Array, x: jax.Array, cons: Constraints):
    """Boxes of :func:`input_boxes` (K of them, or K per state: (K, m) or (S, K, m)) as
    offsets from the states x (S, m), features first, with the immutables' checks: d_lower,
    d_upper (m, S, K) = box - x (0 in an immutable feature), non_empty (S, K)."""
    lower, upper = jnp.moveaxis(lower, -1, 0), jnp.moveaxis(upper, -1, 0)
    if lower.ndim == 2:
        lower, upper = lower[:, None, :], upper[:, None, :]                                   # (m, 1, K)
    xt = x.T[:, :, None]                                                                        # (m, S, 1)
    fixed = cons.immutable[:, None, None]
    non_empty = jnp.all(lower <= upper, axis=0) & jnp.all(~fixed | ((lower <= xt) & (xt <= upper)), axis=0)
    return jnp.where(fixed, 0.0, lower - xt), jnp.where(fixed, 0.0, upper - xt), non_empty


def feasible_box_offsets(tree: FlatTree, x: jax.Array, cons: Constraints):
    """:func:`feasible_box` of every leaf for S states, features first and as offsets from
    the state: d_lower, d_upper (m, S, L) = box − x, non_empty (S, L). The leaf boxes are
    cut once; only the offsets and the immutables' checks are per state."""
    d_lower, d_upper, non_empty = box_offsets(*input_boxes(tree, cons), x, cons)
    return d_lower, d_upper, non_empty & tree.leaf_mask[None, :]


def within_support(tree: FlatTree, margin: jax.Array, min_support: int) -> FlatTree:
    """The tree with each leaf's box cut to its data support widened by ``margin`` (m,)
    (feature units), and leaves of fewer than ``min_support`` fitting samples masked out
    (a count of -1, unknown, keeps the leaf). The splits, and so ``apply``, are unchanged;
    the searches of explain() then stay where the leaf's data lay."""
    # Leaf lower bounds are exclusive: one float32 step below the widened inclusive minimum.
    lower = jnp.maximum(tree.leaf_lower, jnp.nextafter(tree.support_lower - margin, -jnp.inf))
    upper = jnp.minimum(tree.leaf_upper, tree.support_upper + margin)
    enough = (tree.support_count >= min_support) | (tree.support_count < 0)
    return tree.replace(leaf_lower=lower, leaf_upper=upper, leaf_mask=tree.leaf_mask & enough)


def in_support(tree: FlatTree, x: jax.Array, leaf: jax.Array, margin: jax.Array, min_support: int) -> jax.Array:
    """Whether points x (..., m) lie in their leaf's (...) data support widened by
    ``margin`` (m,), in a leaf of at least ``min_support`` samples (or of unknown count):
    (...) bool."""
    inside = jnp.all((x >= tree.support_lower[leaf] - margin) & (x <= tree.support_upper[leaf] + margin), axis=-1)
    count = tree.support_count[leaf]
    return inside & ((count >= min_support) | (count < 0))


def leaf_problem(tree: FlatTree, leaf: jax.Array, x: jax.Array, r: jax.Array,
                 cons: Constraints) -> LeafProblem:
    """The problem of state ``x`` (m,) with reference ``r`` (n,) in leaf ``leaf`` ()."""
    lower, upper, feasible = feasible_box(tree, leaf, x, cons)
    coef = tree.coef[leaf]                                          # (n, m)
    e0 = ordered_sum(coef * x) + tree.intercept[leaf] - r           # (n,)
    return LeafProblem(x=x, lower=lower, upper=upper, coef=coef, e0=e0,
                       e_lower=cons.output_lower - r, e_upper=cons.output_upper - r,
                       feasible=feasible)


def objective(p: LeafProblem, x_new: jax.Array, wts: Weights) -> jax.Array:
    """J at ``x_new`` for one leaf problem (unbatched): () float32."""
    dx = x_new - p.x
    return objective_of_error(dx, p.e0 + matvec(p.coef, dx), wts)


def matvec(a: jax.Array, v: jax.Array) -> jax.Array:
    """a @ v for a small matrix (..., n, m) and vector (..., m), as elementwise multiply and
    sum (XLA on CPU runs tiny batched dots far slower than the fused arithmetic)."""
    return ordered_sum(a * v[..., None, :])


def objective_of_error(dx: jax.Array, e: jax.Array, wts: Weights) -> jax.Array:
    """J of a move ``dx`` (..., m) whose output misses the reference by ``e`` (..., n),
    whichever model gives the output: (...)."""
    changed = jnp.abs(dx) > wts.change_tol
    return (ordered_sum(wts.feature * jnp.abs(dx))
            + wts.quadratic * ordered_sum(wts.output * e * e)
            + wts.sparsity * jnp.sum(changed, axis=-1))


def single_output_move(e0: jax.Array, c: jax.Array, d_lower: jax.Array, d_upper: jax.Array,
                       feature: jax.Array, gain: jax.Array) -> jax.Array:
    """Exact minimiser d of sum_j w_j |d_j| + gain (e0 + c.d)^2 over d_lower <= d <= d_upper
    (gain >= 0), for many problems at once with the coordinates on axis -2 and the problems
    on the other axes (XLA on CPU vectorises a long last axis far better than a short
    coordinate axis): e0 (..., P), c, d_lower, d_upper (..., m, P), feature w (m, 1).
    Returns (..., m, P).

    From d0 = clip(0, box), reaching a change t of c.d towards the target costs a
    piecewise-linear convex amount: coordinates are used in order of cost per unit of
    output, w_j/|c_j|, each up to its room in the box. The optimum stops where that
    marginal cost meets the marginal gain 2 gain |E - t| (E the residual at d0). Each
    coordinate's share follows from the room of the cheaper ones, no sort needed.
    """
    d0 = jnp.clip(0.0, d_lower, d_upper)
    residual = e0 + jnp.sum(c * d0, axis=-2)
    towards = -jnp.sign(residual)[..., None, :] * jnp.sign(c)       # each d_j's direction
    room = jnp.where(towards > 0, d_upper - d0, d0 - d_lower) * jnp.abs(c)
    room = jnp.where(c != 0, room, 0.0)
    safe_c = jnp.where(c != 0, jnp.abs(c), 1.0)
    ratio = jnp.where(c != 0, feature / safe_c, jnp.inf)
    # The room of the coordinates used before each j, summed k by k (unrolled: elementwise
    # work XLA fuses, where an (m, m) comparison tensor would be built and reduced).
    index = jnp.arange(c.shape[-2])[:, None]
    used_before = jnp.zeros_like(room)
    for k in range(c.shape[-2]):
        ratio_k = ratio[..., k:k + 1, :]
        cheaper = (ratio_k < ratio) | ((ratio_k == ratio) & (k < index))   # k used before j
        used_before = used_before + jnp.where(cheaper, room[..., k:k + 1, :], 0.0)
    slope = 2 * gain
    stop = jnp.abs(residual)[..., None, :] - jnp.where(slope > 0, ratio / jnp.where(slope > 0, slope, 1.0), jnp.inf)
    used = jnp.clip(stop - used_before, 0.0, room)
    return d0 + jnp.where(c != 0, towards * used / safe_c, 0.0)


def lower_bounds(x: jax.Array, r: jax.Array, lower: jax.Array, upper: jax.Array,
                 coef: jax.Array, intercept: jax.Array, feasible: jax.Array,
                 cons: Constraints, wts: Weights, contrast: bool) -> jax.Array:
    """Lower bounds on J for S states over K leaves at once, +inf where a leaf is
    infeasible or cannot meet the output bounds; used to skip leaves that cannot win.

    x: (S, m), r: (S, n); the leaves' closed boxes lower, upper: (K, m) or (S, K, m),
    coef: (K, n, m) or (S, K, n, m), intercept: (K, n) or (S, K, n), feasible: (K,) or
    (S, K). Returns (S, K).

    With gap the distance from x to the box and t_j >= 0 the move beyond the box point
    nearest x, J = base + sum_j w_j t_j + q sum_i v_i e_i^2 with base the cost of
    reaching the box. Each e_i ranges over an exact interval. Target (q > 0): each e_i^2
    is at least its minimum over that interval; and for a unit vector u, sum_i v_i e_i^2
    >= (u . V^1/2 e)^2, so J is at least the exact minimum of the one-output problem in
    that direction (:func:`single_output_move`), taken along V^1/2 e at the box point
    nearest x (exact with one output and no L0), and along each output's axis as well.
    Contrast (q < 0): |e_i| <= a_i +
    sum_j |C_ij| t_j <= M_i (a_i = |e_i| at the nearest point), so e_i^2 <= M_i (a_i +
    |C_i| t), a bound linear in t that is minimised coordinate by coordinate.
    """
    # Computed with the leaves on the last axis (see single_output_move).
    lower, upper = jnp.swapaxes(lower, -1, -2), jnp.swapaxes(upper, -1, -2)   # (S?, m, K)
    coef, intercept = jnp.moveaxis(coef, -3, -1), jnp.swapaxes(intercept, -1, -2)  # (S?, n, m, K), (S?, n, K)
    xs, rs = x[:, :, None], r[:, :, None]                                  # (S, m, 1), (S, n, 1)
    w, v = wts.feature[:, None], wts.output[:, None]
    out_lower, out_upper = cons.output_lower[:, None] - rs, cons.output_upper[:, None] - rs
    abs_coef = jnp.abs(coef)
    gap = jnp.maximum(jnp.maximum(lower - xs, xs - upper), 0.0)            # (S, m, K)
    moved = gap > wts.change_tol[:, None]
    base = jnp.sum(w * gap, axis=-2) + wts.sparsity * jnp.sum(moved, axis=-2)
    if contrast:  # explain requires finite input bounds there: every box is closed
        mid, half = (lower + upper) / 2, (upper - lower) / 2
        reach = abs_coef * half[..., None, :, :]
    else:
        # Where a side is open (unbounded inputs: +-inf, or the largest float32 that the
        # boxes' one-step-above lower bounds give), e's range is open along a non-zero
        # coefficient; no inf - inf or 0 * inf.
        closed = upper - lower < 1e30
        mid = jnp.where(closed, (lower + upper) / 2, jnp.clip(xs, lower, upper))
        half = jnp.where(closed, (upper - lower) / 2, jnp.inf)
        reach = jnp.where(coef != 0, abs_coef * half[..., None, :, :], 0.0)
    centre = jnp.sum(coef * mid[..., None, :, :], axis=-2) + intercept - rs  # (S, n, K)
    radius = jnp.sum(reach, axis=-2)
    e_lo = jnp.maximum(centre - radius, out_lower)
    e_hi = jnp.minimum(centre + radius, out_upper)
    reachable = jnp.all(e_lo <= e_hi, axis=-2)
    sq_max = jnp.maximum(e_lo * e_lo, e_hi * e_hi)
    sq_min = jnp.where((e_lo <= 0) & (e_hi >= 0), 0.0, jnp.minimum(e_lo * e_lo, e_hi * e_hi))
    if not contrast:
        bound = base + wts.quadratic * jnp.sum(v * sq_min, axis=-2)
        if x.shape[-1] <= MAX_PROJECTED_DIM:
            bound = jnp.maximum(bound, _projected_bound(xs, rs, lower, upper, coef, intercept, moved, wts))
        return jnp.where(feasible & reachable, bound, jnp.inf)

    near = jnp.clip(xs, lower, upper)
    a = jnp.abs(jnp.sum(coef * near[..., None, :, :], axis=-2) + intercept - rs)   # (S, n, K)
    room = jnp.where(near == xs, jnp.maximum(upper - xs, xs - lower), upper - lower)
    room = jnp.where(jnp.isfinite(room), room, 0.0)
    peak = jnp.minimum(a + jnp.sum(abs_coef * room[..., None, :, :], axis=-2), jnp.sqrt(sq_max))
    slope = w + wts.quadratic * jnp.sum((v * peak)[..., :, None, :] * abs_coef, axis=-3)  # (S, m, K)
    bound = (base + wts.quadratic * jnp.sum(v * peak * a, axis=-2)
             + jnp.sum(jnp.minimum(0.0, slope * room + wts.sparsity * ~moved), axis=-2))
    return jnp.where(feasible & reachable, bound, jnp.inf)


def _projected_bound(xs, rs, lower, upper, coef, intercept, moved, wts):
    """Target mode: the one-output bound along V^1/2 e at the box point nearest x (see
    :func:`lower_bounds`), in its layout (leaves last), shrunk by a relative 1e-6 for the
    float32 rounding of its exact minimum: (S, K)."""
    d_lower, d_upper = lower - xs, upper - xs                              # (S, m, K)
    root_v = jnp.sqrt(wts.output)[:, None]
    e0 = root_v * (jnp.sum(coef * xs[:, None], axis=-2) + intercept - rs)  # (S, n, K), V^1/2 e at x
    scaled = root_v[:, :, None] * coef                                     # V^1/2 C: (S?, n, m, K)
    e_near = e0 + jnp.sum(scaled * jnp.clip(0.0, d_lower, d_upper)[..., None, :, :], axis=-2)
    if e0.shape[-2] > 1:
        u = e_near / (jnp.linalg.norm(e_near, axis=-2, keepdims=True) + 1e-30)
        e_u, c_u = jnp.sum(u * e0, axis=-2), jnp.sum(u[..., :, None, :] * scaled, axis=-3)
    else:
        # Left unbroadcast: XLA would hoist a per-state copy of the leaves' coefficients
        # out of explain's chunk loop and read it back per chunk.
        e_u, c_u = e0[..., 0, :], scaled[..., 0, :, :]
    moved_l0 = wts.sparsity * jnp.sum(moved, axis=-2)                      # the L0 of reaching the box
    return (_one_output_minimum(e_u, c_u, d_lower, d_upper, wts) + moved_l0) * (1 - 1e-6)


def _one_output_minimum(e_u, c_u, d_lower, d_upper, wts):
    """min over the box of sum_j w_j |d_j| + q (e_u + c_u.d)^2, exactly, in the layout of
    :func:`single_output_move`: e_u (..., P), c_u, d_lower, d_upper (..., m, P) -> (..., P).

    Computed without the minimiser: from d0, the box point nearest 0 (every move
    beyond it costs w_j per unit), the coordinates fill the residual in order of price
    w_j/|c_j| (a sorting network, not single_output_move's m^2 comparisons), each until
    its price meets the marginal gain 2 q |residual left|: those used before it have
    moved the residual by their whole room."""
    m = c_u.shape[-2]
    w = wts.feature
    c = [c_u[..., j, :] for j in range(m)]
    d0 = [jnp.clip(0.0, d_lower[..., j, :], d_upper[..., j, :]) for j in range(m)]
    residual = e_u + sum_in_order(c[j] * d0[j] for j in range(m))
    size = jnp.abs(residual)
    room, price = [], []
    for j in range(m):
        towards = -jnp.sign(residual) * jnp.sign(c[j])
        room_j = jnp.where(towards > 0, d_upper[..., j, :] - d0[j], d0[j] - d_lower[..., j, :]) * jnp.abs(c[j])
        room_j = jnp.where(c[j] != 0, room_j, 0.0)
        room.append(room_j)
        # Without room a coordinate costs nothing: price 0, never +inf times 0.
        price.append(jnp.where(room_j > 0, w[j] / jnp.where(c[j] != 0, jnp.abs(c[j]), 1.0), 0.0))
    price, room = sort_pairs(price, room)
    slope = 2 * wts.quadratic
    safe_slope = jnp.where(slope > 0, slope, 1.0)
    filled, moved, cost = 0.0, 0.0, sum_in_order(w[j] * jnp.abs(d0[j]) for j in range(m))
    for p_k, room_k in zip(price, room):
        stop = jnp.where(slope > 0, size - p_k / safe_slope, -jnp.inf)   # where p_k meets the gain
        used = jnp.clip(stop - filled, 0.0, room_k)
        cost = cost + p_k * used
        filled, moved = filled + room_k, moved + used
    left = size - moved
    return cost + wts.quadratic * left * left


def refined_lower_bound(p: LeafProblem, wts: Weights, sweeps: int) -> jax.Array:
    """Target mode, no output bounds, no L0: a lower bound on J in one leaf (unbatched),
    usually far tighter than :func:`lower_bounds`' and a fraction of a leaf solve's cost.

    The one-output bound of :func:`lower_bounds` holds along any unit u; at the optimum's
    residual direction it is the optimum itself. So u is taken as V^1/2 e after ``sweeps``
    sweeps of exact coordinate descent on the leaf problem from the box point nearest x,
    shrunk by a relative 1e-6 like that bound: ()."""
    m = p.x.shape[0]
    d_lower, d_upper = p.lower - p.x, p.upper - p.x
    root_v = jnp.sqrt(wts.output)
    scaled = p.coef * root_v[:, None]                                       # V^1/2 C: (n, m)
    e0 = root_v * p.e0
    column_sq = jnp.sum(scaled * scaled, axis=0)
    safe_sq = jnp.where(column_sq > 0, column_sq, 1.0)
    shrink = wts.feature / (2 * wts.quadratic * safe_sq)

    def sweep(_, state):
        d, e = state
        for j in range(m):  # the exact minimiser in coordinate j, the others held
            free = d[j] - jnp.sum(scaled[:, j] * e) / safe_sq[j]
            new = jnp.clip(jnp.sign(free) * jnp.maximum(jnp.abs(free) - shrink[j], 0.0), d_lower[j], d_upper[j])
            new = jnp.where(column_sq[j] > 0, new, d[j])
            e = e + scaled[:, j] * (new - d[j])
            d = d.at[j].set(new)
        return d, e

    d = jnp.clip(0.0, d_lower, d_upper)
    _, e = jax.lax.fori_loop(0, sweeps, sweep, (d, e0 + scaled @ d))
    u = e / (jnp.linalg.norm(e) + 1e-30)
    column = lambda a: a[:, None]   # one problem: coordinates on axis -2
    value = _one_output_minimum(jnp.sum(u * e0)[None], column(u @ scaled), column(d_lower), column(d_upper), wts)
    return value[0] * (1 - 1e-6)
