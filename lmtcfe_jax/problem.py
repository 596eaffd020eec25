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

from lmtcfe_jax.tree import FlatTree

CHANGE_TOLERANCE = 1e-6  # in feature scales


class Weights(NamedTuple):
    """Problem constants shared by every state and leaf."""

    feature: jax.Array      # w: (m,)
    output: jax.Array       # v: (n,)
    change_tol: jax.Array   # (m,) a feature is changed when |dx| exceeds this
    quadratic: jax.Array    # q: scalar, -alpha (contrast) or +beta (target)
    sparsity: jax.Array     # lambda: scalar


class Constraints(NamedTuple):
    """Constraints shared by every state: input bounds, output bounds, immutables."""

    input_lower: jax.Array   # (m,)
    input_upper: jax.Array   # (m,)
    output_lower: jax.Array  # (n,) -inf where unbounded
    output_upper: jax.Array  # (n,) +inf where unbounded
    immutable: jax.Array     # (m,) bool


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


def leaf_problem(tree: FlatTree, leaf: jax.Array, x: jax.Array, r: jax.Array,
                 cons: Constraints) -> LeafProblem:
    """The problem of state ``x`` (m,) with reference ``r`` (n,) in leaf ``leaf`` ()."""
    lower, upper, feasible = feasible_box(tree, leaf, x, cons)
    coef = tree.coef[leaf]                                          # (n, m)
    e0 = jnp.sum(coef * x, axis=-1) + tree.intercept[leaf] - r      # (n,)
    return LeafProblem(x=x, lower=lower, upper=upper, coef=coef, e0=e0,
                       e_lower=cons.output_lower - r, e_upper=cons.output_upper - r,
                       feasible=feasible)


def objective(p: LeafProblem, x_new: jax.Array, wts: Weights) -> jax.Array:
    """J at ``x_new`` for one leaf problem (unbatched): () float32."""
    dx = x_new - p.x
    e = p.e0 + p.coef @ dx
    changed = jnp.abs(dx) > wts.change_tol
    return (jnp.sum(wts.feature * jnp.abs(dx)) + wts.quadratic * jnp.sum(wts.output * e * e)
            + wts.sparsity * jnp.sum(changed))


def output_interval(p: LeafProblem) -> tuple[jax.Array, jax.Array]:
    """Exact range of each component of e over the leaf's box (unbatched): (n,), (n,).
    Written around the box point nearest x so that open (infinite) sides stay exact."""
    near = jnp.clip(p.x, p.lower, p.upper)
    base = p.e0 + p.coef @ (near - p.x)
    up, down = p.upper - near, near - p.lower                        # >= 0, maybe inf
    c = p.coef
    rise = jnp.where(c > 0, c * up, jnp.where(c < 0, -c * down, 0.0))
    fall = jnp.where(c > 0, c * down, jnp.where(c < 0, -c * up, 0.0))
    return base - jnp.sum(fall, axis=-1), base + jnp.sum(rise, axis=-1)


def lower_bound(p: LeafProblem, wts: Weights) -> jax.Array:
    """A lower bound on J over the leaf (unbatched), +inf when the leaf is infeasible or
    cannot meet the output bounds. Used to skip leaves that cannot win."""
    gap = jnp.maximum(jnp.maximum(p.lower - p.x, p.x - p.upper), 0.0)
    forced = jnp.sum(gap > wts.change_tol)
    e_lo, e_hi = output_interval(p)
    # Each output's square, bounded separately: max for q < 0, min for q > 0.
    e_lo_c, e_hi_c = jnp.maximum(e_lo, p.e_lower), jnp.minimum(e_hi, p.e_upper)
    reachable = jnp.all(e_lo_c <= e_hi_c)
    sq_max = jnp.maximum(e_lo_c * e_lo_c, e_hi_c * e_hi_c)
    sq_min = jnp.where((e_lo_c <= 0) & (e_hi_c >= 0), 0.0,
                       jnp.minimum(e_lo_c * e_lo_c, e_hi_c * e_hi_c))
    sq = jnp.where(wts.quadratic < 0, sq_max, sq_min)
    bound = (jnp.sum(wts.feature * gap) + wts.quadratic * jnp.sum(wts.output * sq)
             + wts.sparsity * forced)
    return jnp.where(p.feasible & reachable, bound, jnp.inf)
