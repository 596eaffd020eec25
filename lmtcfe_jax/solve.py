"""Per-leaf solvers of the counterfactual problem (see :mod:`lmtcfe_jax.problem`).

Each solver takes one :class:`LeafProblem` (unbatched) and returns a point of the leaf's
feasible box; ``explain`` vmaps them over candidate leaves and states.

* Contrast mode without output bounds maximises a convex function minus a separable
  L1/L0 cost, so on every orthant piece of the box J is concave and its minimum is a
  vertex whose coordinates are each ``x_j``, the lower or the upper bound.
  :func:`vertex_enumeration` tries all ``3^m`` such points (exact);
  :func:`vertex_search` does exact coordinate-wise moves between them from several
  starts (for larger ``m``).
* Target mode (convex without sparsity) and contrast mode with output bounds use
  :func:`proximal_gradient`: FISTA with the exact proximal operator of the box, L1 and
  L0 terms, output bounds through an augmented Lagrangian, and a final Dykstra
  projection onto box and output bounds.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.compilation import ordered_sum, sum_in_order
from lmtcfe_jax.problem import LeafProblem, Weights, matvec, objective, single_output_move


# Refinement steps of the active set's free-block solve against the exact system: free
# blocks can be ill-conditioned (condition numbers near 1e6 in float32), and each step
# brings the solution back towards the exact one (docs/performance.md).
KKT_REFINEMENTS = 3


class SolverOptions(NamedTuple):
    """Static solver settings (hashable)."""

    max_enumeration_dim: int = 6   # enumerate 3^m vertices up to this m
    search_sweeps: int = 4         # coordinate sweeps of vertex_search
    # Proximal-gradient steps (per multiplier round with output bounds). In target mode they
    # warm-start the active-set method, which needs a start near its final active set to
    # finish within its step cap (docs/performance.md).
    iterations: int = 100
    lagrangian_rounds: int = 3     # augmented-Lagrangian multiplier updates (output bounds)
    projection_cycles: int = 200   # Dykstra cycles onto box and output bounds
    max_polytope_points: int = 4096  # vertex candidates per leaf, contrast with output bounds
    # Exact active-set steps after proximal gradient (target): the cap, for lanes that
    # cycle or start far from their active set (docs/performance.md).
    active_set_iterations: int = 24
    max_subset_dim: int = 4        # target mode with L0: enumerate supports up to this m
    projected_iterations: int = 20  # steps with a feasibility projection
    # Target mode with several outputs: coordinate-descent sweeps of the refined bound that
    # open leaves get before they are solved (0: none; see problem.refined_lower_bound).
    refine_sweeps: int = 8
    # The search over every leaf without L0 or a projection (target mode: the paper's
    # objective without output bounds, or the hard band; minimal change), on the CPU: in the native kernel
    # (lmtcfe_jax.native) where it was built; False: the pure-JAX search.
    native: bool = True


def _vertex_choices(p: LeafProblem, wts: Weights):
    """Each coordinate's three candidate values (m, 3): lower, x (clipped), upper, and
    their separable cost w|dx| + lambda [dx != 0]."""
    values = jnp.stack([p.lower, jnp.clip(p.x, p.lower, p.upper), p.upper], axis=1)
    dx = values - p.x[:, None]
    cost = (wts.feature[:, None] * jnp.abs(dx)
            + wts.sparsity * (jnp.abs(dx) > wts.change_tol[:, None]))
    return values, dx, cost


def vertex_enumeration(p: LeafProblem, wts: Weights) -> jax.Array:
    """Exact minimiser of J over the 3^m candidate vertices: (m,)."""
    values, dx, cost = _vertex_choices(p, wts)
    m = values.shape[0]
    total = jnp.zeros((1,), cost.dtype)
    e = p.e0[None, :]                                              # (V, n)
    for j in range(m):  # mixed-radix outer sums: vertex index = sum_j digit_j 3^(m-1-j)
        total = (total[:, None] + cost[j][None, :]).reshape(-1)
        step = dx[j][:, None] * p.coef[:, j][None, :]               # (3, n)
        e = (e[:, None, :] + step[None, :, :]).reshape(-1, e.shape[-1])
    score = total + wts.quadratic * jnp.sum(wts.output * e * e, axis=-1)
    best = jnp.argmin(score)
    digits = (best // (3 ** np.arange(m - 1, -1, -1))) % 3
    return values[jnp.arange(m), digits]


def polytope_vertices(p: LeafProblem, wts: Weights, max_points: int):
    """Contrast mode with output bounds: J is concave on every orthant piece of the
    polytope {box, lo <= y' <= hi}, so its minimum is at a vertex of such a piece. A
    vertex has every coordinate at x_j, a lower or an upper bound, except r coordinates
    fixed by r active output bounds. Enumerates them for r = 0..min(n, m) while the count
    stays within ``max_points`` (exact when all r fit) and returns the best point meeting
    the bounds and its J (+inf where none): (m,), ()."""
    values, _, _ = _vertex_choices(p, wts)
    m, n = p.x.shape[0], p.e0.shape[0]
    points = [_grid_points(values, list(range(m)))]
    count = 3 ** m
    for r in range(1, min(n, m) + 1):
        combos = list(itertools.product(itertools.combinations(range(m), r),
                                        itertools.combinations(range(n), r),
                                        itertools.product((0, 1), repeat=r)))
        if count + len(combos) * 3 ** (m - r) > max_points:
            break
        count += len(combos) * 3 ** (m - r)
        for free, outputs, sides in combos:
            held = [j for j in range(m) if j not in free]
            grid = _grid_points(values, held)                       # (G, m), free cols = x
            a = p.coef[np.array(outputs)][:, np.array(free)]        # (r, r)
            bound = jnp.where(np.array(sides) == 1, p.e_upper[np.array(outputs)],
                              p.e_lower[np.array(outputs)])
            rest = p.e0[np.array(outputs)] + (grid - p.x) @ p.coef[np.array(outputs)].T  # (G, r)
            det = jnp.linalg.det(a)
            safe = jnp.where(jnp.abs(det) > 1e-12, a, jnp.eye(r, dtype=a.dtype))
            d_free = jnp.linalg.solve(safe, (bound - rest).T).T     # (G, r)
            d_free = jnp.where((jnp.abs(det) > 1e-12) & jnp.isfinite(bound), d_free, jnp.nan)
            points.append(grid.at[:, np.array(free)].set(p.x[np.array(free)] + d_free))
    candidates = jnp.concatenate(points, axis=0)
    inside = jnp.all((candidates >= p.lower) & (candidates <= p.upper), axis=1)
    candidates = jnp.clip(jnp.nan_to_num(candidates), p.lower, p.upper)
    e = p.e0 + (candidates - p.x) @ p.coef.T
    met = jax.vmap(output_bounds_met, (None, None, 0))(p, wts, e)
    score = jax.vmap(objective, (None, 0, None))(p, candidates, wts)
    score = jnp.where(inside & met, score, jnp.inf)
    best = jnp.argmin(score)
    return candidates[best], score[best]


def _grid_points(values: jax.Array, coords: list) -> jax.Array:
    """All points with each coordinate in ``coords`` at one of its three candidate values
    and the others at x (the middle value): (3^len(coords), m)."""
    m = values.shape[0]
    digits = np.ones((3 ** len(coords), m), np.int64)
    if coords:
        digits[:, coords] = np.array(list(itertools.product(range(3), repeat=len(coords))))
    return values[np.arange(m)[None, :], digits]


def vertex_search(p: LeafProblem, wts: Weights, sweeps: int) -> jax.Array:
    """Coordinate-wise exact moves between candidate vertices, from the state and from
    the vertices that push each output furthest up or down: (m,)."""
    values, dx, cost = _vertex_choices(p, wts)
    m = values.shape[0]
    toward_upper = jnp.where(p.coef > 0, 2, 0)                      # (n, m) digit raising e_i
    starts = jnp.concatenate([jnp.ones((1, m), jnp.int32), toward_upper,
                              2 - toward_upper], axis=0)            # (1 + 2n, m)

    def run(digits):
        e = p.e0 + p.coef @ dx[jnp.arange(m), digits]

        def move(step, carry):
            digits, e = carry
            j = step % m
            e_options = e[None, :] + (dx[j] - dx[j, digits[j]])[:, None] * p.coef[:, j][None, :]
            score = cost[j] + wts.quadratic * jnp.sum(wts.output * e_options * e_options, axis=-1)
            choice = jnp.argmin(score)
            return digits.at[j].set(choice), e_options[choice]

        digits, e = jax.lax.fori_loop(0, sweeps * m, move, (digits, e))
        score = jnp.sum(cost[jnp.arange(m), digits]) + wts.quadratic * jnp.sum(wts.output * e * e)
        return digits, score

    digits, score = jax.vmap(run)(starts)
    return values[jnp.arange(m), digits[jnp.argmin(score)]]


def single_output_target(p: LeafProblem, wts: Weights) -> jax.Array:
    """Exact minimiser for target mode with one output, no output bounds, no L0: (m,)
    (see :func:`lmtcfe_jax.problem.single_output_move`)."""
    column = lambda a: a[:, None]   # one problem: coordinates on axis -2
    move = single_output_move(p.e0[:1], column(p.coef[0]), column(p.lower - p.x), column(p.upper - p.x),
                              column(wts.feature), wts.quadratic * wts.output[0])[:, 0]
    return jnp.clip(p.x + move, p.lower, p.upper)


def subset_enumeration(p: LeafProblem, wts: Weights, solve) -> jax.Array:
    """Exact L0 handling for small m: solve the L1 problem with each subset of features
    free (the others held at x, where the box allows), keep the best full J: (m,)."""
    m = p.x.shape[0]
    masks = jnp.asarray((np.arange(2 ** m)[:, None] >> np.arange(m)[None, :]) & 1, bool)

    def restricted(free):
        held_ok = (p.lower <= p.x) & (p.x <= p.upper)
        q = p._replace(lower=jnp.where(free, p.lower, p.x), upper=jnp.where(free, p.upper, p.x))
        x_new = solve(q)
        possible = jnp.all(free | held_ok)
        return x_new, jnp.where(possible, _penalised(p, wts, x_new), jnp.inf)

    x_all, j_all = jax.vmap(restricted)(masks)
    return x_all[jnp.argmin(j_all)]


def convex_target_lanes(p: LeafProblem, wts: Weights, curvature: jax.Array, opts: SolverOptions) -> jax.Array:
    """:func:`solve_leaf` of convex target problems (no output bounds, L0 or feasibility
    projection) over lanes: p and curvature (P, ...) -> (P, m). FISTA from the box point
    nearest x with the lanes on the last axis, then the active set per lane. Vmapped one
    lane at a time, each FISTA step's (n, m) products ran as small-axis loops and
    transposes (two fifths of docking-size target mode's time)."""
    m, n = p.x.shape[1], p.e0.shape[1]
    coef = jnp.moveaxis(p.coef, 0, -1)                                   # (n, m, P)
    e0 = p.e0.T                                                          # (n, P)
    d_lower, d_upper = (p.lower - p.x).T, (p.upper - p.x).T              # (m, P)
    step = 1.0 / (2 * jnp.abs(wts.quadratic) * curvature + 1e-12)       # (P,)
    gain = 2 * wts.quadratic * wts.output
    lane_wts = wts._replace(feature=wts.feature[:, None], change_tol=wts.change_tol[:, None])

    def grad(y):
        e = e0 + sum_in_order(coef[:, j] * y[j] for j in range(m))       # (n, P)
        g_e = [gain[i] * e[i] for i in range(n)]
        return jnp.stack([sum_in_order(coef[i, j] * g_e[i] for i in range(n)) for j in range(m)])

    def body(_, state):
        d, y, t = state
        d_new = _prox(y - step * grad(y), step, lane_wts, 0.0, d_lower, d_upper)
        t_new = (1 + jnp.sqrt(1 + 4 * t * t)) / 2
        # Adaptive restart (O'Donoghue & Candes) when the step goes uphill.
        restart = sum_in_order((y - d_new) * (d_new - d)) > 0
        momentum = jnp.where(restart | (wts.quadratic <= 0), 0.0, (t - 1) / t_new)
        return d_new, d_new + momentum * (d_new - d), jnp.where(restart, 1.0, t_new)

    start = jnp.clip(0.0, d_lower, d_upper)
    d, _, _ = jax.lax.fori_loop(0, opts.iterations, body, (start, start, jnp.ones_like(step)))
    x_new = _snap(p, wts, d.T)
    if not opts.active_set_iterations:
        return x_new
    finish = jax.vmap(active_set, (0, None, 0, None, None))
    return jnp.where(wts.quadratic > 0, finish(p, wts, x_new, False, opts.active_set_iterations), x_new)


def _prox(z, step, wts: Weights, sparsity, d_lower, d_upper):
    """Exact prox of step*(w|d| + sparsity [d != 0]) + box indicator, per coordinate."""
    u = jnp.clip(jnp.sign(z) * jnp.maximum(jnp.abs(z) - step * wts.feature, 0.0), d_lower, d_upper)
    cost_u = (u - z) ** 2 / (2 * step) + wts.feature * jnp.abs(u) + sparsity * (jnp.abs(u) > wts.change_tol)
    keep = (d_lower <= 0) & (d_upper >= 0) & (z * z / (2 * step) <= cost_u)
    return jnp.where(keep, 0.0, u)


def leaf_curvature(coef: jax.Array, output_weight: jax.Array, iterations: int = 30) -> jax.Array:
    """Largest eigenvalue of C^T diag(v) C per leaf, by power iteration on the n x n form
    diag(v)^1/2 C C^T diag(v)^1/2, scaled up 5% so 1/L steps stay safe. coef: (L, n, m)."""
    # Elementwise products and sums, not einsum: a dot's summation order depends on the
    # batch's size (a state's result must not).
    a = coef * jnp.sqrt(output_weight)[None, :, None]
    gram = ordered_sum(a[:, :, None, :] * a[:, None, :, :])        # (L, n, n)
    vec = jnp.ones(gram.shape[:2], gram.dtype)

    def power(_, vec):
        vec = matvec(gram, vec)
        return vec / (jnp.sqrt(ordered_sum(vec * vec))[..., None] + 1e-30)

    vec = jax.lax.fori_loop(0, iterations, power, vec)
    rayleigh = ordered_sum(vec * matvec(gram, vec))
    frobenius = jnp.sqrt(jnp.sum(gram * gram, axis=(1, 2)))
    return jnp.minimum(1.05 * rayleigh + 1e-12, frobenius + 1e-12)


def proximal_gradient(p: LeafProblem, wts: Weights, curvature: jax.Array, x_start: jax.Array,
                      opts: SolverOptions, output_bounded: bool, sparse: bool,
                      feasibility=None) -> jax.Array:
    """Accelerated proximal gradient on d = x' - x from ``x_start`` (m,): (m,).

    The smooth part is q sum_i v_i e_i^2 plus, with output bounds, the augmented
    Lagrangian (rho/2) sum_i v_i [max(0, e_i - hi_i + mu_i/rho)^2 + ...]. The nonsmooth
    part (L1, box, and the L0 term when ``sparse``) has an exact separable prox.
    Momentum is used while J is convex (q > 0, L0 left out); otherwise plain proximal
    gradient, a descent method. A ``feasibility`` projection is applied after every
    step (then without momentum, and the exact finishing steps are skipped).
    """
    sparsity = wts.sparsity if sparse else 0.0
    d_lower, d_upper = p.lower - p.x, p.upper - p.x
    rho = 100.0 * jnp.maximum(jnp.abs(wts.quadratic), 1.0) if output_bounded else 0.0
    lipschitz = (2 * jnp.abs(wts.quadratic) + rho) * curvature + 1e-12
    step = 1.0 / lipschitz
    rounds = opts.lagrangian_rounds if output_bounded else 1
    per_round = opts.iterations if feasibility is None else opts.projected_iterations
    accelerate = (wts.quadratic > 0) & (not sparse) & (feasibility is None)
    project = ((lambda d: feasibility.project(p.x + d, p.lower, p.upper) - p.x)
               if feasibility is not None else (lambda d: d))

    def grad(d, mu_lo, mu_hi):
        e = p.e0 + matvec(p.coef, d)
        g_e = 2 * wts.quadratic * wts.output * e
        if output_bounded:
            over = jnp.maximum(0.0, e - p.e_upper + mu_hi / rho)
            under = jnp.maximum(0.0, p.e_lower - e + mu_lo / rho)
            g_e = g_e + rho * wts.output * (over - under)
        return matvec(p.coef.T, g_e)

    def fista_round(carry, _):
        d, mu_lo, mu_hi = carry

        def body(k, state):
            d, y, t = state
            d_new = project(_prox(y - step * grad(y, mu_lo, mu_hi), step, wts, sparsity, d_lower, d_upper))
            t_new = (1 + jnp.sqrt(1 + 4 * t * t)) / 2
            momentum = jnp.where(accelerate, (t - 1) / t_new, 0.0)
            # Adaptive restart (O'Donoghue & Candes) when the step goes uphill.
            restart = ordered_sum((y - d_new) * (d_new - d)) > 0
            momentum = jnp.where(restart, 0.0, momentum)
            t_new = jnp.where(restart, 1.0, t_new)
            return d_new, d_new + momentum * (d_new - d), t_new

        d, _, _ = jax.lax.fori_loop(0, per_round, body, (d, d, jnp.ones((), d.dtype)))
        if output_bounded:
            e = p.e0 + matvec(p.coef, d)
            mu_hi = jnp.maximum(0.0, mu_hi + rho * (e - p.e_upper))
            mu_lo = jnp.maximum(0.0, mu_lo + rho * (p.e_lower - e))
        return (d, mu_lo, mu_hi), None

    n = p.e0.shape[0]
    zeros = jnp.zeros((n,), p.e0.dtype)
    (d, _, _), _ = jax.lax.scan(fista_round, (project(x_start - p.x), zeros, zeros), None, length=rounds)
    x_new = _snap(p, wts, d)
    if feasibility is not None:
        return feasibility.project(x_new, p.lower, p.upper)
    if output_bounded:
        x_new = _project_onto_bounds(p, x_new, opts.projection_cycles)
    if not sparse and opts.active_set_iterations:  # convex target problems only
        x_new = jnp.where(wts.quadratic > 0,
                          active_set(p, wts, x_new, output_bounded, opts.active_set_iterations), x_new)
    return x_new


def active_set(p: LeafProblem, wts: Weights, x_start: jax.Array, output_bounded: bool,
               iterations: int) -> jax.Array:
    """Primal active-set method for the convex leaf problem (target mode, no L0), warm
    started from ``x_start`` (m,) -> (m,).

    The working set pins coordinates at a box bound or at x (d = 0) and holds output
    bounds with equality; every other coordinate keeps the sign of d, so the L1 term is
    linear and each step solves the KKT system of an equality-constrained quadratic
    exactly. A step that would leave the box, cross zero or break an output bound stops
    there and adds that constraint; at a working-set optimum the constraint whose
    multiplier has the wrong sign is released. It ends at the exact optimum when the
    working set is right, within ``iterations`` steps.
    """
    m, n = p.x.shape[0], p.e0.shape[0]
    w = wts.feature
    d_lower, d_upper = p.lower - p.x, p.upper - p.x
    weighted = p.coef * wts.output[:, None]                              # V C: (n, m)
    hessian = 2 * wts.quadratic * ordered_sum(p.coef[:, :, None] * weighted[:, None, :], axis=0)
    grad0 = 2 * wts.quadratic * matvec(weighted.T, p.e0)                # grad of f at d = 0
    e_tol = 1e-6 / jnp.sqrt(wts.output)
    finite_lo, finite_hi = jnp.isfinite(p.e_lower), jnp.isfinite(p.e_upper)

    d = jnp.clip(x_start - p.x, d_lower, d_upper)
    span = d_upper - d_lower  # open sides (infinite or float32-max bounds) have no span
    eps = 1e-6 * jnp.maximum(jnp.where(span < 1e30, span, 0.0), wts.change_tol)
    at_zero = (jnp.abs(d) <= eps) & (d_lower <= 0) & (d_upper >= 0)
    pinned = at_zero | (d <= d_lower + eps) | (d >= d_upper - eps)
    d = jnp.where(at_zero, 0.0, jnp.where(d <= d_lower + eps, d_lower, jnp.where(d >= d_upper - eps, d_upper, d)))
    sign = jnp.sign(d)
    e = p.e0 + matvec(p.coef, d)
    if output_bounded:
        upper_active = finite_hi & (e >= p.e_upper - e_tol)
        lower_active = finite_lo & (e <= p.e_lower + e_tol) & ~upper_active
    else:
        upper_active = lower_active = jnp.zeros(n, bool)

    def kkt(d, pinned, sign, upper_active, lower_active):
        # Factor once with a small ridge on the Hessian (the reduced Hessian is singular
        # when more coordinates are free than there are outputs), then refine against the
        # exact system so the ridge does not bias the step.
        ridge = jnp.where(pinned, 0.0, 1e-6 * (1 + jnp.max(jnp.abs(jnp.diag(hessian)))))
        if not output_bounded:
            # No output bound is active: the free block of the Hessian alone, symmetric
            # positive definite with the ridge, so an unrolled Cholesky (elementwise
            # arithmetic, far faster on CPU than a batched LAPACK LU of the whole KKT system).
            free = ~pinned
            exact = jnp.where(free[:, None] & free[None, :], hessian, 0.0) + jnp.diag(pinned.astype(hessian.dtype))
            rhs = jnp.where(free, -w * sign - grad0 - matvec(hessian, jnp.where(pinned, d, 0.0)), d)
            factor = _cholesky(exact + jnp.diag(ridge))
            solution = _cholesky_solve(factor, rhs)
            for _ in range(KKT_REFINEMENTS):
                solution = solution + _cholesky_solve(factor, rhs - matvec(exact, solution))
            return solution, jnp.zeros(n, d.dtype)
        active = upper_active | lower_active
        bound = jnp.where(upper_active, jnp.where(finite_hi, p.e_upper, 0.0),
                          jnp.where(finite_lo, p.e_lower, 0.0))
        top = jnp.where(pinned[:, None], jnp.concatenate([jnp.eye(m), jnp.zeros((m, n))], axis=1),
                        jnp.concatenate([hessian, jnp.where(active[None, :], p.coef.T, 0.0)], axis=1))
        bottom = jnp.where(active[:, None], jnp.concatenate([p.coef, jnp.zeros((n, n))], axis=1),
                           jnp.concatenate([jnp.zeros((n, m)), jnp.eye(n)], axis=1))
        rhs = jnp.concatenate([jnp.where(pinned, d, -w * sign - grad0),
                               jnp.where(active, bound - p.e0, 0.0)])
        system = jnp.concatenate([top, bottom], axis=0)
        factors = jax.scipy.linalg.lu_factor(system + jnp.diag(jnp.concatenate([ridge, jnp.zeros(n)])))
        solution = jax.scipy.linalg.lu_solve(factors, rhs)
        solution = solution + jax.scipy.linalg.lu_solve(factors, rhs - matvec(system, solution))
        return solution[:m], solution[m:]

    def body(_, state):
        d, pinned, sign, upper_active, lower_active, done = state
        target, mu = kkt(d, pinned, sign, upper_active, lower_active)
        target = jnp.where(pinned, d, target)
        step = target - d
        # Ratio test: free coordinates stay in the box and on their side of zero.
        low = jnp.where(sign > 0, jnp.maximum(d_lower, 0.0), d_lower)
        high = jnp.where(sign < 0, jnp.minimum(d_upper, 0.0), d_upper)
        limit = jnp.where(step < 0, low, high)
        ratio = jnp.where(~pinned & (step != 0), (limit - d) / jnp.where(step != 0, step, 1.0), jnp.inf)
        e_now = p.e0 + matvec(p.coef, d)
        e_step = matvec(p.coef, step)
        out_limit = jnp.where(e_step > 0, p.e_upper, p.e_lower)
        inactive = ~(upper_active | lower_active)
        out_ratio = jnp.where(inactive & (e_step != 0) & jnp.isfinite(out_limit),
                              (out_limit - e_now) / jnp.where(e_step != 0, e_step, 1.0), jnp.inf)
        ratio = jnp.maximum(ratio, 0.0)
        out_ratio = jnp.maximum(out_ratio, 0.0) if output_bounded else jnp.full(n, jnp.inf)
        alpha = jnp.minimum(1.0, jnp.minimum(jnp.min(ratio), jnp.min(out_ratio)))
        blocked = alpha < 1.0
        coord_blocks = jnp.min(ratio) <= jnp.min(out_ratio)
        j_block, i_block = jnp.argmin(ratio), jnp.argmin(out_ratio)
        d_next = jnp.where(pinned, d, d + alpha * step)
        # Pin the blocking coordinate exactly at its limit.
        pin_j = blocked & coord_blocks
        d_next = jnp.where(pin_j & (jnp.arange(m) == j_block), limit, d_next)
        pinned_next = pinned | (pin_j & (jnp.arange(m) == j_block))
        act_i = blocked & ~coord_blocks & (jnp.arange(n) == i_block)
        upper_next = upper_active | (act_i & (e_step > 0))
        lower_next = lower_active | (act_i & (e_step <= 0))

        # At a working-set optimum: release the constraint with the worst multiplier.
        force = -(matvec(hessian, d_next) + grad0 + matvec(p.coef.T, jnp.where(upper_active | lower_active, mu, 0.0)))
        at_zero = pinned & (d_next == 0) & (d_lower < 0) & (d_upper > 0)
        up_cost = jnp.where(d_next >= 0, w, -w)                          # d/dt of w|d| moving up
        down_cost = jnp.where(d_next <= 0, w, -w)
        can_up, can_down = d_next < d_upper, d_next > d_lower
        viol_up = jnp.where(pinned & can_up, force - up_cost, 0.0)      # > 0: moving up helps
        viol_down = jnp.where(pinned & can_down, -force - down_cost, 0.0)
        viol_coord = jnp.maximum(viol_up, viol_down)
        viol_out = jnp.where(upper_active, -mu, jnp.where(lower_active, mu, 0.0))
        worst_coord, worst_out = jnp.max(viol_coord), jnp.max(viol_out)
        tol = 1e-7 * (1 + jnp.max(w))
        release = ~blocked & (jnp.maximum(worst_coord, worst_out) > tol)
        free_j = release & (worst_coord >= worst_out) & (jnp.arange(m) == jnp.argmax(viol_coord))
        new_sign = jnp.where(viol_up >= viol_down, 1.0, -1.0)
        new_sign = jnp.where(at_zero, new_sign, jnp.where(d_next != 0, jnp.sign(d_next), new_sign))
        sign_next = jnp.where(free_j, new_sign, jnp.where(pinned_next, sign, jnp.sign(jnp.where(d_next != 0, d_next, sign))))
        pinned_next = pinned_next & ~free_j
        drop_i = release & (worst_out > worst_coord) & (jnp.arange(n) == jnp.argmax(viol_out))
        upper_next, lower_next = upper_next & ~drop_i, lower_next & ~drop_i
        finished = done | (~blocked & ~release)
        keep = lambda old, new: jnp.where(done, old, new)
        return (keep(d, d_next), keep(pinned, pinned_next), keep(sign, sign_next),
                keep(upper_active, upper_next), keep(lower_active, lower_next), finished)

    state = (jnp.int32(0), d, pinned, sign, upper_active, lower_active, jnp.zeros((), bool))
    # Warm starts usually need a few steps: stop as soon as the working set is optimal.
    _, d, *_ = jax.lax.while_loop(lambda s: (s[0] < iterations) & ~s[-1],
                                  lambda s: (s[0] + 1, *body(s[0], s[1:])), state)
    x_new = _snap(p, wts, d)
    start = jnp.clip(x_start, p.lower, p.upper)
    e_new, e_start = p.e0 + matvec(p.coef, x_new - p.x), p.e0 + matvec(p.coef, start - p.x)
    ok_new = output_bounds_met(p, wts, e_new) | (not output_bounded)
    ok_start = output_bounds_met(p, wts, e_start) | (not output_bounded)
    better = ok_new & (~ok_start | (objective(p, x_new, wts) <= objective(p, start, wts)))
    return jnp.where(better, x_new, start)


def _cholesky(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small symmetric positive definite (m, m) matrix, column
    by column in elementwise arithmetic: (m, m), column j holding L[:, j]. Each column's
    update is one reduction, not a chain of multiply-subtracts: XLA on FMA CPUs fuses such
    chains differently in a batch's last vector of lanes, so a state's bits would depend
    on its place in the batch."""
    m = a.shape[0]
    rows = jnp.arange(m)
    columns = []
    for j in range(m):
        v = a[:, j]
        if columns:
            done = jnp.stack(columns, axis=1)                           # (m, j)
            v = v - ordered_sum(done * done[j], axis=1)
        columns.append(jnp.where(rows >= j, v / jnp.sqrt(jnp.maximum(v[j], 1e-30)), 0.0))
    return jnp.stack(columns, axis=1)


def _cholesky_solve(factor: jax.Array, b: jax.Array) -> jax.Array:
    """x with L L^T x = b, for the factor L of :func:`_cholesky` and b (m,); both
    substitutions entry by entry, each entry's update one reduction (as in
    :func:`_cholesky`)."""
    m = b.shape[0]
    y = []
    for j in range(m):  # forward: L y = b
        rest = b[j] - ordered_sum(factor[j, :j] * jnp.stack(y)) if y else b[j]
        y.append(rest / factor[j, j])
    x = [None] * m
    for j in reversed(range(m)):  # backward: L^T x = y
        rest = y[j] - ordered_sum(factor[j + 1:, j] * jnp.stack(x[j + 1:])) if j + 1 < m else y[j]
        x[j] = rest / factor[j, j]
    return jnp.stack(x)


def _snap(p: LeafProblem, wts: Weights, d: jax.Array) -> jax.Array:
    """x + d inside the box, with coordinates that barely moved set back to x exactly."""
    return jnp.where(jnp.abs(d) <= wts.change_tol, jnp.clip(p.x, p.lower, p.upper),
                     jnp.clip(p.x + d, p.lower, p.upper))


def _project_onto_bounds(p: LeafProblem, x_new: jax.Array, cycles: int) -> jax.Array:
    """Dykstra's projection of x_new onto the box intersected with the output slabs
    e_lower <= e0 + C (x' - x) <= e_upper, so that output bounds hold, not nearly hold."""
    n = p.e0.shape[0]

    def slab(z, i):
        c = p.coef[i]
        value = p.e0[i] + ordered_sum(c * (z - p.x))
        target = jnp.clip(value, p.e_lower[i], p.e_upper[i])
        return z + (target - value) * c / (ordered_sum(c * c) + 1e-30)

    def cycle(_, state):
        z, increments = state  # increments: (n + 1, m), the last for the box
        new_increments = []
        for i in range(n):
            y = z + increments[i]
            z = slab(y, i)
            new_increments.append(y - z)
        y = z + increments[n]
        z = jnp.clip(y, p.lower, p.upper)
        new_increments.append(y - z)
        return z, jnp.stack(new_increments)

    z, _ = jax.lax.fori_loop(0, cycles, cycle, (x_new, jnp.zeros((n + 1,) + x_new.shape, x_new.dtype)))
    return jnp.clip(z, p.lower, p.upper)


def solve_leaf(p: LeafProblem, wts: Weights, curvature: jax.Array, opts: SolverOptions,
               contrast: bool, output_bounded: bool, sparse: bool, feasibility=None) -> jax.Array:
    """Best point found in one leaf: (m,). Dispatches on the static problem structure.
    With a ``feasibility`` projection: projected proximal gradient from the projections
    of the unconstrained solution and of the state."""
    if feasibility is not None:
        free = solve_leaf(p, wts, curvature, opts, contrast, output_bounded, sparse)
        starts = (free, jnp.clip(p.x, p.lower, p.upper))
        candidates = [proximal_gradient(p, wts, curvature, s, opts, output_bounded, sparse, feasibility)
                      for s in starts]
        candidates += [feasibility.project(s, p.lower, p.upper) for s in starts]
        scores = jnp.stack([jnp.where(jnp.all(jnp.isfinite(c)), _penalised(p, wts, jnp.nan_to_num(c)), jnp.inf)
                            for c in candidates])
        return jnp.stack(candidates)[jnp.argmin(scores)]
    m = p.x.shape[0]
    nearest = jnp.clip(p.x, p.lower, p.upper)
    if contrast:
        vertex = (vertex_enumeration(p, wts) if m <= opts.max_enumeration_dim
                  else vertex_search(p, wts, opts.search_sweeps))
        if not output_bounded:
            return vertex
        # Nonconvex with output bounds: the best polytope vertex found, and descents from
        # it, from the best unconstrained vertex and from the state.
        corner, _ = polytope_vertices(p, wts, opts.max_polytope_points)
        starts = (corner, vertex, nearest)
    elif p.e0.shape[0] == 1 and not output_bounded:
        exact = lambda q: single_output_target(q, wts)
        if not sparse:
            return exact(p)
        if m <= opts.max_enumeration_dim:
            return subset_enumeration(p, wts, exact)
        return proximal_gradient(p, wts, curvature, exact(p), opts, False, True)
    elif sparse and m <= opts.max_subset_dim:
        # Exact L0: the convex problem (proximal gradient + active set) per support.
        convex = lambda q: proximal_gradient(q, wts, curvature, jnp.clip(q.x, q.lower, q.upper),
                                             opts, output_bounded, False)
        return subset_enumeration(p, wts, convex)
    elif sparse:
        # L0 makes the problem nonconvex: descend from the state and from the L1 optimum.
        starts = (nearest, proximal_gradient(p, wts, curvature, nearest, opts, output_bounded, False))
    else:
        starts = (nearest,)
    candidates = [proximal_gradient(p, wts, curvature, s, opts, output_bounded, sparse)
                  for s in starts]
    # Starts that are solutions in their own right stay in the running: the polytope
    # corner (contrast) and the L1 optimum (target with L0).
    candidates.extend(starts[:1] if contrast else starts[1:])
    scores = jnp.stack([_penalised(p, wts, c) for c in candidates])
    return jnp.stack(candidates)[jnp.argmin(scores)]


def _penalised(p: LeafProblem, wts: Weights, x_new: jax.Array) -> jax.Array:
    """J, or +inf where output bounds are violated beyond tolerance."""
    e = p.e0 + matvec(p.coef, x_new - p.x)
    return jnp.where(output_bounds_met(p, wts, e), objective(p, x_new, wts), jnp.inf)


def output_bounds_met(p: LeafProblem, wts: Weights, e: jax.Array) -> jax.Array:
    """Output bounds hold to 1e-4 output scales (float32 rounding, projection accuracy)."""
    tol = 1e-4 / jnp.sqrt(wts.output)
    return jnp.all((e >= p.e_lower - tol) & (e <= p.e_upper + tol))
