r"""The nearest point of a leaf whose output meets a linear requirement, exactly.

Minimal-change contrast (``mode="change"``) and the hard target band
(``target_band=True``) both minimise the distance alone,

.. math::

    D(x') = \sum_j w_j |x'_j - x_j| + \lambda \|x' - x\|_0,

over the leaf's closed box, subject to a requirement on the leaf's output error
:math:`e(x') = e_0 + C (x' - x)`:

* change: :math:`e_i \ge \delta^+_i` or :math:`e_i \le -\delta^-_i` for at least one
  output i (with e measured from the reference output y, so :math:`|y'_i - y_i| \ge
  \delta_i` in a stated direction); the union over (i, sign) of problems with one linear
  inequality each;
* band, one output: :math:`lo \le e \le hi`.

With one linear function :math:`g(d) = c \cdot d` to move into an interval, the problem is
a fractional knapsack: from the box point nearest x (:math:`d^0`, the cheapest point of
the box), each coordinate moves g at a constant cost per unit (:math:`w_j / |c_j|`, up to
the box's room in the helpful direction), so filling the shortfall with the cheapest
coordinates first is optimal. With :math:`\lambda > 0` every support of the moving
coordinates is tried (``2^m`` of them; m up to :data:`MAX_SUBSET_DIM`). The band with
several outputs moves several linear functions at once: an LP per leaf, solved exactly by
:func:`solve_band_lp`.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.batching import map_selected_chunks
from lmtcfe_jax.compilation import ordered_sum, sort_pairs, sum_in_order
from lmtcfe_jax.problem import LeafProblem, Weights

MAX_SUBSET_DIM = 10   # with L0: 2^m supports enumerated per leaf problem


def interval_move(d_lower, d_upper, coef, e0, lo, hi, wts: Weights, sparse: bool):
    """The cheapest move d (m,) in the box [d_lower, d_upper] (containing the state's
    own position where d = 0 lies inside) with ``lo <= e0 + coef . d <= hi`` (coef (m,),
    e0, lo, hi scalars), and its cost D(d): (m,), (). Cost +inf where no point of the box
    meets it. With ``sparse``, every support of the moving coordinates is tried."""
    forced = jnp.abs(jnp.clip(0.0, d_lower, d_upper)) > wts.change_tol

    def fill(allowed):
        moves, met = _knapsack_moves(d_lower, d_upper, coef, e0, lo, hi, wts.feature, allowed)
        d = jnp.stack(moves)
        changed = forced | (jnp.abs(d) > wts.change_tol)
        cost = ordered_sum(wts.feature * jnp.abs(d)) + wts.sparsity * jnp.sum(changed)
        return d, jnp.where(met, cost, jnp.inf)

    m = d_lower.shape[0]
    if not sparse:
        return fill(None)
    supports = jnp.asarray(list(itertools.product([False, True], repeat=m)))   # (2^m, m)
    d, cost = jax.vmap(fill)(supports)
    best = jnp.argmin(cost)
    return d[best], cost[best]


def knapsack_costs(d_lower, d_upper, coef, e0, lo, hi, feature_weight):
    """D of :func:`interval_move` without L0 for a batch of problems laid out features
    first: d_lower, d_upper, coef (m, ...), e0, lo, hi (...), feature_weight (m,); +inf where
    no point of the box meets the interval. The cost of the box point nearest the state
    plus, the coordinates sorted by price (a sorting network of min/max pairs), each price
    times what its coordinate fills of the shortfall: elementwise operations over the
    batch, which XLA on CPU vectorises (the moves' m² price comparisons cost about twice
    as much)."""
    m = coef.shape[0]
    start, _, _, _, capacity, price, shortfall = _knapsack_setup(d_lower, d_upper, coef, e0, lo, hi, feature_weight)
    # Coordinates without room have capacity 0 and then cost nothing: price 0, not +inf.
    price, capacity = sort_pairs([jnp.where(capacity[j] > 0, price[j], 0.0) for j in range(m)], capacity)
    filled, extra = 0.0, 0.0
    for p, c in zip(price, capacity):
        extra = extra + p * jnp.clip(shortfall - filled, 0.0, c)
        filled = filled + c
    reach = sum_in_order(feature_weight[j] * jnp.abs(start[j]) for j in range(m))
    return jnp.where((filled >= shortfall) & (lo <= hi), reach + extra, jnp.inf)


class _Knapsack(NamedTuple):
    """A fractional knapsack per coordinate (lists of m arrays): its start (the box point
    nearest the state), its coefficient signed to move the output towards the interval,
    that coefficient's size (and where 0, 1: a safe divisor), its capacity (output moved
    within the box's room) and its price per unit of output (+inf without room); and the
    shortfall at the start."""
    start: list
    toward: list
    slope: list
    safe_slope: list
    capacity: list
    price: list
    shortfall: jax.Array


def _knapsack_setup(d_lower, d_upper, coef, e0, lo, hi, feature_weight) -> _Knapsack:
    """The fractional knapsack of moving ``e0 + coef . d`` into [lo, hi] from the box point
    nearest the state (features first, as :func:`_knapsack_moves`)."""
    m = coef.shape[0]
    d0 = [jnp.clip(0.0, d_lower[j], d_upper[j]) for j in range(m)]
    g0 = e0 + sum_in_order(coef[j] * d0[j] for j in range(m))
    down = g0 > hi
    shortfall = jnp.where(g0 < lo, lo - g0, jnp.where(down, g0 - hi, 0.0))
    c = [jnp.where(down, -coef[j], coef[j]) for j in range(m)]      # moving c . d up by the shortfall
    slope = [jnp.abs(cj) for cj in c]
    room = [jnp.where(c[j] > 0, d_upper[j] - d0[j], jnp.where(c[j] < 0, d0[j] - d_lower[j], 0.0)) for j in range(m)]
    capacity = [jnp.where(slope[j] > 0, slope[j] * room[j], 0.0) for j in range(m)]
    safe_slope = [jnp.where(sl > 0, sl, 1.0) for sl in slope]
    price = [jnp.where(capacity[j] > 0, feature_weight[j] / safe_slope[j], jnp.inf) for j in range(m)]
    return _Knapsack(d0, c, slope, safe_slope, capacity, price, shortfall)


def _knapsack_moves(d_lower, d_upper, coef, e0, lo, hi, feature_weight, allowed=None):
    """The fractional knapsack behind both: from the box point nearest the state, the
    coordinates that move ``e0 + coef . d`` most per unit of weighted distance fill the
    shortfall first (ties: the lower index), only the ``allowed`` ones (m,) where given.
    Features first: d_lower, d_upper, coef (m, ...), e0, lo, hi (...). Returns the move per
    coordinate (a list of m (...) arrays) and whether it meets [lo, hi] (...)."""
    m = coef.shape[0]
    d0, c, slope, safe_slope, capacity, price, shortfall = _knapsack_setup(d_lower, d_upper, coef, e0, lo, hi,
                                                                           feature_weight)
    cap = capacity if allowed is None else [jnp.where(allowed[j], capacity[j], 0.0) for j in range(m)]
    moves = []
    for j in range(m):
        before = sum_in_order(jnp.where((price[i] < price[j]) | ((price[i] == price[j]) & (i < j)), cap[i], 0.0)
                      for i in range(m) if i != j)
        used = jnp.clip(shortfall - before, 0.0, cap[j])
        moves.append(d0[j] + jnp.sign(c[j]) * jnp.where(slope[j] > 0, used / safe_slope[j], 0.0))
    return moves, (sum_in_order(cap) >= shortfall) & (lo <= hi)


def change_requirement(change_up, change_down):
    """The change requirement as the (2n,) intervals of e, one per (output, direction): up
    ``[change_up_i, +inf)``, down ``(-inf, -change_down_i]``, and which are asked for
    (a finite change): lo, hi, asked: (2n,)."""
    n = change_up.shape[0]
    lo = jnp.concatenate([change_up, jnp.full(n, -jnp.inf)])
    hi = jnp.concatenate([jnp.full(n, jnp.inf), -change_down])
    asked = jnp.concatenate([jnp.isfinite(change_up), jnp.isfinite(change_down)])
    return lo, hi, asked


def change_intervals(change_up, change_down, e_lower, e_upper):
    """The change requirement within the output bounds as error bounds e_lower, e_upper
    (S, n): the (S, 2n) intervals [lo, hi] of e (up, then down), empty (lo = +inf, hi =
    -inf) where a change is not asked."""
    lo, hi, asked = change_requirement(change_up, change_down)
    lo, hi = jnp.where(asked, lo, jnp.inf), jnp.where(asked, hi, -jnp.inf)
    both = lambda a: jnp.concatenate([a, a], axis=-1)
    return jnp.maximum(lo, both(e_lower)), jnp.minimum(hi, both(e_upper))


def solve_change(p: LeafProblem, wts: Weights, change_up, change_down, sparse: bool):
    """Minimal-change contrast in one leaf (unbatched): the nearest x' of the leaf box whose
    output error e meets one of the asked (output, direction) changes, within the output
    bounds where there is one output: x' (m,), its D (+inf where none can)."""
    lo, hi, asked = change_requirement(change_up, change_down)
    n = p.coef.shape[0]
    output = jnp.concatenate([jnp.arange(n), jnp.arange(n)])
    # Output bounds hold on the same output (explain allows them with one output only).
    lo = jnp.maximum(lo, p.e_lower[output])
    hi = jnp.minimum(hi, p.e_upper[output])
    d_lower, d_upper = p.lower - p.x, p.upper - p.x
    moves, costs = jax.vmap(lambda c, e, a, b: interval_move(d_lower, d_upper, c, e, a, b, wts, sparse))(
        p.coef[output], p.e0[output], lo, hi)
    costs = jnp.where(asked & p.feasible, costs, jnp.inf)
    best = jnp.argmin(costs)
    # Clipped: x + (lower - x) can round past the box's edge in float32.
    return jnp.clip(p.x + moves[best], p.lower, p.upper), costs[best]


def solve_band(p: LeafProblem, wts: Weights, sparse: bool):
    """The hard target band with one output in one leaf (unbatched): the nearest x' of the
    leaf box with ``e_lower <= e(x') <= e_upper`` (the band, within the output bounds, as
    the problem's output bounds): x' (m,), its D (+inf where none can)."""
    d, cost = interval_move(p.lower - p.x, p.upper - p.x, p.coef[0], p.e0[0], p.e_lower[0], p.e_upper[0],
                            wts, sparse)
    return jnp.clip(p.x + d, p.lower, p.upper), jnp.where(p.feasible, cost, jnp.inf)


def change_margin(e, change_up, change_down, output_scale):
    """How far errors e (..., n) from the reference exceed the asked change, in output
    scales, over the asked (output, direction) pairs: the largest margin and its output
    ((...), (...) int32; -inf and -1 where nothing is asked)."""
    up = jnp.where(jnp.isfinite(change_up), (e - change_up) / output_scale, -jnp.inf)
    down = jnp.where(jnp.isfinite(change_down), (-e - change_down) / output_scale, -jnp.inf)
    margin = jnp.maximum(up, down)
    return jnp.max(margin, axis=-1), jnp.argmax(margin, axis=-1).astype(jnp.int32)


def distance_lower_bounds(x, lower, upper, coef, intercept, r, feasible, wts: Weights, lo, hi, any_of: bool):
    """Lower bounds on D for S states over K leaves (the cost of reaching each leaf's box),
    +inf where e's range over the box misses the requirement: with ``any_of``, one of the
    intervals [lo, hi] (q,) of the outputs ``output`` ... (change: q = 2n, over outputs
    0..n-1 then 0..n-1); else all of them (band: q = n).

    x: (S, m), lower, upper: (S, K, m), coef: (K, n, m) or (S, K, n, m), intercept: (K, n)
    or (S, K, n), r: (S, n), feasible: (S, K), lo, hi: (S, q). Returns (S, K)."""
    gap = jnp.maximum(jnp.maximum(lower - x[:, None, :], x[:, None, :] - upper), 0.0)
    base = jnp.sum(wts.feature * gap, axis=-1) + wts.sparsity * jnp.sum(gap > wts.change_tol, axis=-1)
    closed = upper - lower < 1e30
    mid = jnp.where(closed, (lower + upper) / 2, jnp.clip(x[:, None, :], lower, upper))
    half = jnp.where(closed, (upper - lower) / 2, jnp.inf)
    centre = jnp.sum(coef * mid[..., None, :], axis=-1) + intercept - r[:, None, :]   # (S, K, n)
    radius = jnp.sum(jnp.where(coef != 0, jnp.abs(coef) * half[..., None, :], 0.0), axis=-1)
    e_lo, e_hi = centre - radius, centre + radius
    n = r.shape[1]
    output = np.arange(lo.shape[1]) % n
    meets = (e_hi[..., output] >= lo[:, None, :]) & (e_lo[..., output] <= hi[:, None, :]) & (lo <= hi)[:, None, :]
    reachable = jnp.any(meets, axis=-1) if any_of else jnp.all(meets, axis=-1)
    return jnp.where(feasible & reachable, base, jnp.inf)


# The band LP's dual simplex: a basic value counts as within its bounds to this many of its
# scales (output or feature scales), and pivots on smaller entries (relative to the row)
# are refused.
BAND_LP_TOLERANCE = 1e-6
BAND_LP_PIVOT_TOLERANCE = 1e-7
BAND_LP_PIVOTS_PER_VARIABLE = 4   # the cap on pivots: this many per feature and output
# From this many lanes on, every lane takes BAND_LP_FIRST_PIVOTS pivots, then the lanes still
# running go on in chunks of 1 / BAND_LP_STRAGGLER_SHARE of the lanes.
BAND_LP_COMPACTED_LANES = 256
BAND_LP_FIRST_PIVOTS = 8
BAND_LP_STRAGGLER_SHARE = 4


def solve_band_lp(p: LeafProblem, wts: Weights):
    """The hard band with several outputs in one leaf, exactly (unbatched): the nearest x'
    of the box (weighted L1, no L0) with ``e_lower <= e0 + C (x' - x) <= e_upper``: x' (m,)
    and its D (), +inf where none meets the band. See :func:`solve_band_lps`."""
    x_new, cost = solve_band_lps(jax.tree_util.tree_map(lambda a: a[None], p), wts)
    return x_new[0], cost[0]


def solve_band_lps(p: LeafProblem, wts: Weights):
    """:func:`solve_band_lp` for P leaf problems at once (each field with a leading (P,)
    axis), worked lanes last: every pivot is elementwise arithmetic over the lanes, the
    rows and columns picked by one-hot selections, with no gathers or scatters (vmapping
    the one-lane pivot ran as small gathers and scatters per lane, 260 ns per lane-pivot at
    docking size).

    A bounded dual simplex with one row per output: from the box point nearest x (d0, the
    cheapest point, so every move's reduced cost w_j >= 0: dual feasible), the variables
    are the moves up p and down q from d0 (cost w_j per unit, bounded by the box) and the
    outputs' errors s = e(d0) + C (p - q) (bounded by the band), the basis starts as the
    errors and each pivot brings the most violated error (in output scales) to its band's
    edge by the move with the least reduced cost per unit of it. A row that no move can
    fix means no point of the box meets the band. Each row keeps its basic variable's
    value, bounds and scale (the other variables sit at a bound), so a pivot reads them
    per row, not from all N variables. Returns x' (P, m) and D (P,), +inf where none meets
    the band or the pivots ran out (a cap of BAND_LP_PIVOTS_PER_VARIABLE * (n + m))."""
    lanes_last = lambda a: jnp.moveaxis(a, 0, -1)
    x, lower, upper = lanes_last(p.x), lanes_last(p.lower), lanes_last(p.upper)           # (m, P)
    coef = jnp.moveaxis(p.coef, 0, -1)                                                  # (n, m, P)
    e0, e_lower, e_upper = lanes_last(p.e0), lanes_last(p.e_lower), lanes_last(p.e_upper)  # (n, P)
    n, m, P = coef.shape
    N = 2 * m + n
    d_lower, d_upper = lower - x, upper - x
    d0 = jnp.clip(0.0, d_lower, d_upper)
    low = jnp.concatenate([jnp.zeros((2 * m, P)), e_lower])                             # (N, P)
    high = jnp.concatenate([d_upper - d0, d0 - d_lower, e_upper])
    scale = jnp.broadcast_to(jnp.concatenate([1 / wts.feature, 1 / wts.feature, 1 / jnp.sqrt(wts.output)])[:, None],
                             (N, P))
    movable = high > low
    # B^-1 A with the basis B = -I of the errors' columns in C p - C q - s = -e(d0).
    identity = jnp.broadcast_to(jnp.eye(n)[:, :, None], (n, n, P))
    e_near = e0 + sum_in_order(coef[:, j] * d0[j] for j in range(m))
    errors = jnp.arange(2 * m, N)
    columns = jnp.arange(N)[:, None]                                                    # (N, 1)
    # (tableau, each row's basic value, low, high, scale and variable, which variables are
    # basic, which sit at their upper bound, reduced costs, pivots, optimal, infeasible)
    start = (jnp.concatenate([-coef, coef, identity], axis=1), e_near, e_lower, e_upper, scale[2 * m:],
             jnp.broadcast_to(errors[:, None], (n, P)), jnp.broadcast_to(columns >= 2 * m, (N, P)),
             jnp.zeros((N, P), bool),
             jnp.broadcast_to(jnp.concatenate([wts.feature, wts.feature, jnp.zeros(n)])[:, None], (N, P)),
             jnp.zeros(P, jnp.int32), jnp.zeros(P, bool), jnp.zeros(P, bool))

    def first_of(hits):
        """The first True along axis 0 of hits (K, P), one-hot; a one-operand reduction
        (an argmin's two-operand reduction ran 4x slower here)."""
        index = jnp.arange(hits.shape[0])[:, None]
        return index == jnp.min(jnp.where(hits, index, hits.shape[0] - 1), axis=0)

    def pick(a, one_hot, axis):
        """The entry of a that one_hot marks along axis (exactly: one term)."""
        return jnp.sum(jnp.where(one_hot, a, 0.0), axis=axis)

    def violations(state):
        """How far each row's basic value lies below its low and above its high, in its
        scale: (n, P) each."""
        value, row_low, row_high, row_scale = state[1:5]
        return (row_low - value) / row_scale, (value - row_high) / row_scale

    def running(state, limit):
        return ~state[10] & ~state[11] & (state[9] < limit)

    def pivots(bounds, state, limit):
        """Pivots of every lane until it is optimal, infeasible or at ``limit`` pivots."""
        low, high, scale, movable = bounds

        def pivot(state):
            tableau, value, row_low, row_high, row_scale, basis, basic, at_upper, reduced, count, _, _ = state
            below, above = violations(state)
            worst = jnp.maximum(below, above)                                           # (n, P)
            row_one_hot = first_of(worst == jnp.max(worst, axis=0))                     # (n, P): argmax
            worst_r, below_r, above_r = (pick(a, row_one_hot, 0) for a in (worst, below, above))
            optimal = worst_r <= BAND_LP_TOLERANCE
            rising = below_r >= above_r
            row = pick(tableau, row_one_hot[:, None, :], 0)                             # (N, P)
            alpha = jnp.where(rising, -row, row)   # > 0: raising that variable moves the row's way
            big = BAND_LP_PIVOT_TOLERANCE * jnp.max(jnp.abs(row), axis=0)
            eligible = movable & ~basic & jnp.where(at_upper, alpha < -big, alpha > big)
            ratio = jnp.where(eligible, jnp.abs(reduced) / jnp.where(eligible, jnp.abs(alpha), 1.0), jnp.inf)
            least = jnp.min(ratio, axis=0)
            col_one_hot = first_of(ratio == least)                                      # (N, P): argmin
            j = jnp.sum(jnp.where(col_one_hot, columns, 0), axis=0)
            infeasible = ~optimal & ~jnp.isfinite(least)
            k_one_hot = columns == pick(basis, row_one_hot, 0)                          # (N, P): basis[r]
            edge = jnp.where(rising, pick(row_low, row_one_hot, 0), pick(row_high, row_one_hot, 0))
            row_j = pick(row, col_one_hot, 0)
            step = (pick(value, row_one_hot, 0) - edge) / row_j
            column = pick(tableau, col_one_hot[None], 1)                                # (n, P)
            entering = pick(jnp.where(at_upper, high, low), col_one_hot, 0) + step
            new_value = jnp.where(row_one_hot, entering, value - column * step)
            enter = lambda a, rows: jnp.where(row_one_hot, pick(a, col_one_hot, 0), rows)
            new_row = row / row_j
            new_tableau = jnp.where(row_one_hot[:, None, :], new_row[None],
                                    tableau - column[:, None, :] * new_row[None])
            new_reduced = jnp.where(col_one_hot, 0.0, reduced - pick(reduced, col_one_hot, 0) * new_row)
            new_basis = jnp.where(row_one_hot, j[None], basis)
            new_basic = col_one_hot | (basic & ~k_one_hot)
            new_at_upper = jnp.where(k_one_hot, ~rising, at_upper)
            moving = running(state, limit)
            go = moving & ~(optimal | infeasible)
            keep = lambda old, new: jnp.where(go, new, old)
            return (keep(tableau, new_tableau), keep(value, new_value), keep(row_low, enter(low, row_low)),
                    keep(row_high, enter(high, row_high)), keep(row_scale, enter(scale, row_scale)),
                    keep(basis, new_basis), keep(basic, new_basic), keep(at_upper, new_at_upper),
                    keep(reduced, new_reduced), jnp.where(moving, count + 1, count),
                    jnp.where(moving, optimal, state[10]), jnp.where(moving, infeasible, state[11]))

        return jax.lax.while_loop(lambda state: jnp.any(running(state, limit)), pivot, state)

    bounds = (low, high, scale, movable)
    cap = BAND_LP_PIVOTS_PER_VARIABLE * (n + m)
    if P < BAND_LP_COMPACTED_LANES:
        final = pivots(bounds, start, cap)
    else:
        # Most lanes end within a few pivots, the slowest take 3-4x as many: after the first
        # pivots, only the lanes still running go on, gathered into chunks.
        first = pivots(bounds, start, min(BAND_LP_FIRST_PIVOTS, cap))
        lanes_first = lambda a: jnp.moveaxis(a, -1, 0)

        def rest(*lanes):
            out = pivots(tuple(lanes_last(a) for a in lanes[:4]), tuple(lanes_last(a) for a in lanes[4:]), cap)
            return tuple(lanes_first(a) for a in out)

        final = map_selected_chunks(rest, tuple(lanes_first(a) for a in bounds), tuple(lanes_first(a) for a in first),
                                    running(first, cap), -(-P // BAND_LP_STRAGGLER_SHARE))
        final = tuple(lanes_last(a) for a in final)
    below, above = violations(final)
    optimal = ~final[11] & (jnp.max(jnp.maximum(below, above), axis=0) <= BAND_LP_TOLERANCE)
    # Each variable's value: its row's where basic, else the bound it sits at.
    basic_one_hot = final[5][None] == columns[:, :, None]                               # (N, n, P)
    value = jnp.where(final[6], pick(final[1][None], basic_one_hot, 1), jnp.where(final[7], high, low))
    d = jnp.clip(d0 + value[:m] - value[m:2 * m], d_lower, d_upper)                    # (m, P)
    cost = sum_in_order(wts.feature[j] * jnp.abs(d[j]) for j in range(m))
    return (x + d).T, jnp.where(optimal & p.feasible, cost, jnp.inf)
