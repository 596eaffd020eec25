"""Independent, exact float64 reference solvers for the counterfactual problem.

Nothing here imports the solver under test (lmtcfe_jax.explain / problem / ordering):
only the FlatTree arrays are read. The problem (see the issue):

* contrast: J(x') = sum_j w_j |x'_j - x_j| - alpha sum_i v_i (y'_i - y_i)^2 + lam ||x' - x||_0
* target:   J(x') = sum_j w_j |x'_j - x_j| + beta  sum_i v_i (y'_i - Y_i)^2 + lam ||x' - x||_0

with y'(x') = C_l x' + b_l in leaf l, x' in the (closed) leaf box intersected with the
input bounds, optional output bounds lo <= y' <= hi and immutable features.

Exactness arguments
-------------------
Contrast (concave per orthant cell): on every cell {x' in box, sign pattern of x' - x
fixed, output bounds} J without the L0 term is concave, so its minimum over the closed
cell is at a vertex of the cell. A vertex has m linearly independent active constraints:
for the coordinates outside a set F one of {x'_j = lower_j, x'_j = upper_j, x'_j = x_j},
and |F| output-bound equations that determine x'_F. ``contrast_leaf_optima`` enumerates
all of them (3^m vertices without output bounds). The L0 term only lowers the cost of a
vertex relative to the cell's interior (its changed set is a subset), so enumeration
stays exact with lam > 0.

Target (convex per changed set): every optimum x* lies in the relative interior of a
face of the arrangement {coordinate at lower / upper / x_j, or strictly between with a
sign; output bounds active or not}. Take an optimum in a face of minimal dimension: the
face's quadratic (L1 linearised by the sign pattern) then has x* as its unique minimiser
on the face's affine hull (otherwise one could move along a flat direction, stay
optimal and reach a lower-dimensional face; the box is bounded). That minimiser solves
the face's KKT system, which ``target_leaf_optima`` solves with a pseudo-inverse for
every face; every candidate is checked for feasibility and J is re-evaluated exactly,
so the minimum over candidates is J*. With lam > 0 the face with coordinates outside
the optimum's changed set at x_j is among them, so the same enumeration is exact.

Both are cross-checked in tests/test_explain_exact.py against cvxpy (Clarabel), scipy
and dense random search.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

CHANGE_TOLERANCE = 1e-6  # a feature counts as changed when |dx_j| > this * feature_scale_j
FEAS_TOL = 1e-9          # feasibility slack of candidate points, in scales


@dataclass
class Problem:
    """All constants of one explain call, in float64."""

    mode: str                 # "contrast" | "target"
    lower: np.ndarray         # (L, m) closed feasible box: leaf box and input bounds
    upper: np.ndarray         # (L, m)
    coef: np.ndarray          # (L, n, m)
    intercept: np.ndarray     # (L, n)
    leaf_ok: np.ndarray       # (L,) real leaf with non-empty box
    feature_scale: np.ndarray  # (m,)
    output_scale: np.ndarray  # (n,)
    out_lo: np.ndarray        # (n,)
    out_hi: np.ndarray        # (n,)
    immutable: np.ndarray     # (m,) bool
    alpha: float
    beta: float
    lam: float

    @property
    def w(self):
        return 1.0 / self.feature_scale

    @property
    def v(self):
        return 1.0 / self.output_scale ** 2

    @property
    def change_tol(self):
        return CHANGE_TOLERANCE * self.feature_scale

    @property
    def num_leaves(self):
        return self.coef.shape[0]

    @property
    def m(self):
        return self.coef.shape[2]

    @property
    def n(self):
        return self.coef.shape[1]


def make_problem(tree, *, mode="contrast", input_bounds=None, output_bounds=None,
                 immutable=None, feature_scale=None, output_scale=None, alpha=1.0,
                 beta=1.0, sparsity=0.0) -> Problem:
    """The reference problem for ``explain(tree, ..., **same keyword arguments)``."""
    leaf_lower = np.asarray(tree.leaf_lower, np.float64)
    leaf_upper = np.asarray(tree.leaf_upper, np.float64)
    L, m = leaf_lower.shape
    n = np.asarray(tree.intercept).shape[1]
    if input_bounds is None:
        in_lo, in_hi = np.asarray(tree.data_lower, np.float64), np.asarray(tree.data_upper, np.float64)
    else:
        in_lo = np.broadcast_to(np.asarray(input_bounds[0], np.float64), (m,))
        in_hi = np.broadcast_to(np.asarray(input_bounds[1], np.float64), (m,))
    lower = np.maximum(leaf_lower, in_lo)
    upper = np.minimum(leaf_upper, in_hi)
    leaf_ok = np.asarray(tree.leaf_mask, bool) & np.all(lower <= upper, axis=1)
    if output_bounds is None:
        out_lo, out_hi = np.full(n, -np.inf), np.full(n, np.inf)
    else:
        out_lo = np.broadcast_to(np.asarray(output_bounds[0], np.float64), (n,)).copy()
        out_hi = np.broadcast_to(np.asarray(output_bounds[1], np.float64), (n,)).copy()
    imm = np.zeros(m, bool)
    if immutable is not None:
        immutable = np.asarray(immutable)
        if immutable.dtype == bool:
            imm = immutable.copy()
        else:
            imm[immutable.astype(int)] = True
    fs = np.asarray(tree.feature_scale if feature_scale is None else feature_scale, np.float64)
    os_ = np.asarray(tree.output_scale if output_scale is None else output_scale, np.float64)
    return Problem(mode=mode, lower=lower, upper=upper,
                   coef=np.asarray(tree.coef, np.float64),
                   intercept=np.asarray(tree.intercept, np.float64), leaf_ok=leaf_ok,
                   feature_scale=np.broadcast_to(fs, (m,)).copy(),
                   output_scale=np.broadcast_to(os_, (n,)).copy(),
                   out_lo=out_lo, out_hi=out_hi, immutable=imm, alpha=float(alpha),
                   beta=float(beta), lam=float(sparsity))


# --------------------------------------------------------------------------- objective
def objective(prob: Problem, x, r, x_new, leaf):
    """J in float64. x: (..., m) states, r: (..., n) reference output (contrast) or
    target (target), x_new: (..., m) candidates, leaf: (...) ints -> (...)."""
    x = np.asarray(x, np.float64)
    x_new = np.asarray(x_new, np.float64)
    r = np.asarray(r, np.float64)
    leaf = np.asarray(leaf)
    y = np.einsum("...nm,...m->...n", prob.coef[leaf], x_new) + prob.intercept[leaf]
    dx = x_new - x
    l1 = np.sum(prob.w * np.abs(dx), axis=-1)
    sq = np.sum(prob.v * (y - r) ** 2, axis=-1)
    changed = np.sum(np.abs(dx) > prob.change_tol, axis=-1)
    q = -prob.alpha if prob.mode == "contrast" else prob.beta
    return l1 + q * sq + prob.lam * changed


def feasible(prob: Problem, x, x_new, leaf, tol=FEAS_TOL):
    """Whether candidates satisfy box, input/output bounds and immutables (with slack)."""
    x = np.asarray(x, np.float64)
    x_new = np.asarray(x_new, np.float64)
    leaf = np.asarray(leaf)
    fs = prob.feature_scale
    ok = prob.leaf_ok[leaf]
    ok = ok & np.all(x_new >= prob.lower[leaf] - tol * fs, axis=-1)
    ok = ok & np.all(x_new <= prob.upper[leaf] + tol * fs, axis=-1)
    ok = ok & np.all(~prob.immutable | (x_new == x), axis=-1)
    y = np.einsum("...nm,...m->...n", prob.coef[leaf], x_new) + prob.intercept[leaf]
    os_ = prob.output_scale
    ok = ok & np.all(y >= prob.out_lo - tol * os_, axis=-1) & np.all(y <= prob.out_hi + tol * os_, axis=-1)
    return ok


def _output_rows(prob: Problem):
    """Finite output-bound equations as (output index, bound value)."""
    rows = []
    for i in range(prob.n):
        if np.isfinite(prob.out_lo[i]):
            rows.append((i, prob.out_lo[i]))
        if np.isfinite(prob.out_hi[i]) and prob.out_hi[i] != prob.out_lo[i]:
            rows.append((i, prob.out_hi[i]))
    return rows


def _keep_best(best_J, best_x, J, xc):
    """Running minimum over the candidate axis (-2 of xc, -1 of J)."""
    k = np.argmin(J, axis=-1)
    Jk = np.take_along_axis(J, k[..., None], axis=-1)[..., 0]
    xk = np.take_along_axis(xc, k[..., None, None], axis=-2)[..., 0, :]
    better = Jk < best_J
    best_J = np.where(better, Jk, best_J)
    best_x = np.where(better[..., None], xk, best_x)
    return best_J, best_x


# ----------------------------------------------------------------------------- contrast
def contrast_leaf_optima(prob: Problem, X, Yref, exclude_unchanged=True, chunk=64):
    """Exact contrast optimum of every state in every leaf.

    X: (B, m), Yref: (B, n) reference outputs. Returns J (B, L) (+inf where the leaf is
    infeasible) and the minimiser x_cf (B, L, m). With ``exclude_unchanged`` the point
    x' = x (no feature changed) is not a candidate: it is not a counterfactual."""
    assert prob.mode == "contrast"
    X = np.asarray(X, np.float64)
    Yref = np.asarray(Yref, np.float64)
    Js, xs = [], []
    for s in range(0, X.shape[0], chunk):
        J, xc = _contrast_chunk(prob, X[s:s + chunk], Yref[s:s + chunk], exclude_unchanged)
        Js.append(J)
        xs.append(xc)
    return np.concatenate(Js), np.concatenate(xs)


def _contrast_chunk(prob, X, Yref, exclude_unchanged):
    B, m = X.shape
    L = prob.num_leaves
    rows = _output_rows(prob)
    best_J = np.full((B, L), np.inf)
    best_x = np.zeros((B, L, m))
    leaves = np.arange(L)
    lo = np.broadcast_to(prob.lower[None], (B, L, m))
    hi = np.broadcast_to(prob.upper[None], (B, L, m))
    xx = np.broadcast_to(X[:, None, :], (B, L, m))
    for k in range(0, min(m, len(rows)) + 1):
        for F in itertools.combinations(range(m), k):
            if any(prob.immutable[j] for j in F):
                continue
            fixed = [j for j in range(m) if j not in F]
            # choices per fixed coordinate: 0 -> x_j, 1 -> lower, 2 -> upper (immutable: x_j)
            choices = [(0,) if prob.immutable[j] else (0, 1, 2) for j in fixed]
            combos = list(itertools.product(*choices))
            combos = np.array(combos, dtype=int).reshape(len(combos), len(fixed))
            P = combos.shape[0]
            base = np.broadcast_to(xx[:, :, None, :], (B, L, P, m)).copy()
            for c, j in enumerate(fixed):
                sel = combos[:, c]
                vals = np.stack([xx[..., j], lo[..., j], hi[..., j]], axis=-1)  # (B, L, 3)
                base[..., j] = vals[:, :, sel]
            for R in itertools.combinations(rows, k):
                if len({i for i, _ in R}) < k:
                    continue  # one output can determine only one coordinate
                cand = base.copy()
                if k > 0:
                    out = [i for i, _ in R]
                    bnd = np.array([b for _, b in R])
                    Cf = prob.coef[:, out][:, :, list(F)]                     # (L, k, k)
                    det = np.linalg.det(Cf)
                    scale = np.prod(np.linalg.norm(Cf, axis=2), axis=1) + 1e-300
                    good = np.abs(det) > 1e-12 * scale
                    Cinv = np.zeros_like(Cf)
                    Cinv[good] = np.linalg.inv(Cf[good])
                    Cx = prob.coef[:, out][:, :, fixed]                       # (L, k, m-k)
                    rhs = bnd - prob.intercept[:, out][None, :, None, :] - np.einsum(
                        "lkf,blpf->blpk", Cx, base[..., fixed])
                    xf = np.einsum("lij,blpj->blpi", Cinv, rhs)
                    cand[..., list(F)] = xf
                    bad_leaf = ~good
                else:
                    bad_leaf = np.zeros(L, bool)
                ok = feasible(prob, X[:, None, None, :], cand, leaves[None, :, None])
                ok &= ~bad_leaf[None, :, None]
                J = objective(prob, X[:, None, None, :], Yref[:, None, None, :], cand,
                              leaves[None, :, None])
                if exclude_unchanged:
                    unchanged = np.all(np.abs(cand - X[:, None, None, :]) <= prob.change_tol, axis=-1)
                    ok &= ~unchanged
                J = np.where(ok, J, np.inf)
                best_J, best_x = _keep_best(best_J, best_x, J, cand)
    return best_J, best_x


# ------------------------------------------------------------------------------- target
def target_leaf_optima(prob: Problem, X, T, chunk=32):
    """Exact target-mode optimum of every state in every leaf (KKT face enumeration).

    X: (B, m), T: (B, n) targets. Returns J (B, L) (+inf where infeasible) and x_cf
    (B, L, m)."""
    assert prob.mode == "target"
    X = np.asarray(X, np.float64)
    T = np.asarray(T, np.float64)
    faces = _target_faces(prob)
    Js, xs = [], []
    for s in range(0, X.shape[0], chunk):
        J, xc = _target_chunk(prob, X[s:s + chunk], T[s:s + chunk], faces)
        Js.append(J)
        xs.append(xc)
    return np.concatenate(Js), np.concatenate(xs)


def _target_faces(prob):
    """Per (free set F, active output rows A): pinv of the KKT matrix per leaf."""
    m, n, L = prob.m, prob.n, prob.num_leaves
    rows = _output_rows(prob)
    H = 2 * prob.beta * np.einsum("lim,i,lin->lmn", prob.coef, prob.v, prob.coef)  # (L, m, m)
    faces = []
    mutable = [j for j in range(m) if not prob.immutable[j]]
    for k in range(len(mutable) + 1):
        for F in itertools.combinations(mutable, k):
            for a in range(0, len(rows) + 1):
                for A in itertools.combinations(rows, a):
                    if len({i for i, _ in A}) < a:
                        continue
                    Fm = np.zeros(m, bool)
                    Fm[list(F)] = True
                    out = [i for i, _ in A]
                    size = m + a
                    K = np.zeros((L, size, size))
                    K[:, :m, :m] = H * (Fm[:, None] & Fm[None, :])
                    if a:
                        E = prob.coef[:, out, :] * Fm                         # (L, a, m)
                        K[:, m:, :m] = E
                        K[:, :m, m:] = np.swapaxes(E, 1, 2)
                    Kp = np.linalg.pinv(K, rcond=1e-13, hermitian=True)
                    faces.append((F, Fm, out, np.array([b for _, b in A]), Kp))
    return faces


def _target_chunk(prob, X, T, faces):
    B, m = X.shape
    L = prob.num_leaves
    leaves = np.arange(L)
    best_J = np.full((B, L), np.inf)
    best_x = np.zeros((B, L, m))
    lo = np.broadcast_to(prob.lower[None], (B, L, m))
    hi = np.broadcast_to(prob.upper[None], (B, L, m))
    xx = np.broadcast_to(X[:, None, :], (B, L, m))
    C, b, w, v, beta = prob.coef, prob.intercept, prob.w, prob.v, prob.beta
    for F, Fm, out, bnd, Kp in faces:
        k, a = len(F), len(out)
        fixed = [j for j in range(m) if not Fm[j]]
        choices = [(0,) if prob.immutable[j] else (0, 1, 2) for j in fixed]
        choices += [(1.0, -1.0)] * k  # signs of the free coordinates
        combos = np.array(list(itertools.product(*choices)), dtype=float).reshape(-1, m)
        P = combos.shape[0]
        x0 = np.broadcast_to(xx[:, :, None, :], (B, L, P, m)).copy()
        for c, j in enumerate(fixed):
            sel = combos[:, c].astype(int)
            vals = np.stack([xx[..., j], lo[..., j], hi[..., j]], axis=-1)
            x0[..., j] = vals[:, :, sel]
        sign = np.zeros((P, m))
        sign[:, list(F)] = combos[:, len(fixed):]
        r0 = np.einsum("lnm,blpm->blpn", C, x0) + b[None, :, None, :] - T[:, None, None, :]
        g = sign * w + 2 * beta * np.einsum("lnm,n,blpn->blpm", C, v, r0)          # (B,L,P,m)
        rhs = [-g * Fm]
        if a:
            e = bnd - (np.einsum("lam,blpm->blpa", C[:, out, :], x0) + b[None, :, None, out])
            rhs.append(e)
        rhs = np.concatenate(rhs, axis=-1)
        sol = np.einsum("lij,blpj->blpi", Kp, rhs)
        cand = x0 + sol[..., :m] * Fm
        # clip into the box (exact candidates move by at most the tolerance)
        cand = np.clip(cand, lo[:, :, None, :], hi[:, :, None, :])
        cand = np.where(prob.immutable, X[:, None, None, :], cand)
        ok = feasible(prob, X[:, None, None, :], cand, leaves[None, :, None])
        J = objective(prob, X[:, None, None, :], T[:, None, None, :], cand, leaves[None, :, None])
        J = np.where(ok, J, np.inf)
        best_J, best_x = _keep_best(best_J, best_x, J, cand)
    return best_J, best_x


def leaf_optima(prob: Problem, X, R):
    """Dispatch on the mode. R: reference outputs (contrast) or targets (target)."""
    if prob.mode == "contrast":
        return contrast_leaf_optima(prob, X, R)
    return target_leaf_optima(prob, X, R)


# -------------------------------------------------------------------- cvxpy cross-check
class CvxpyTarget:
    """Target-mode leaf problem with a fixed changed set, solved by cvxpy + Clarabel
    (DPP Parameter-based, compiled once per (m, n)). Used to validate target_leaf_optima."""

    def __init__(self, m, n):
        import cvxpy as cp

        self.cp = cp
        self.d = cp.Variable(m)          # x' - x
        self.dlo = cp.Parameter(m)
        self.dhi = cp.Parameter(m)
        self.C = cp.Parameter((n, m))    # sqrt(beta v) * coef
        self.c = cp.Parameter(n)         # sqrt(beta v) * (coef x + intercept - T)
        self.Co = cp.Parameter((n, m))   # coef, for output bounds
        self.co = cp.Parameter(n)        # coef x + intercept
        self.olo = cp.Parameter(n)       # finite stand-ins for +-inf
        self.ohi = cp.Parameter(n)
        self.w = cp.Parameter(m, nonneg=True)
        obj = self.w @ cp.abs(self.d) + cp.sum_squares(self.C @ self.d + self.c)
        y = self.Co @ self.d + self.co
        cons = [self.d >= self.dlo, self.d <= self.dhi, y >= self.olo, y <= self.ohi]
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        assert self.problem.is_dpp()

    def solve(self, prob: Problem, x, t, leaf, free):
        """Optimum of leaf ``leaf`` with only features ``free`` (bool (m,)) allowed to move
        (no L0 term). Returns (J without L0, x_cf) or (inf, None) if infeasible."""
        x = np.asarray(x, np.float64)
        inside = (prob.lower[leaf] <= x) & (x <= prob.upper[leaf])
        if np.any(~free & ~inside) or not prob.leaf_ok[leaf]:
            return np.inf, None
        lo = np.where(free, prob.lower[leaf], x)
        hi = np.where(free, prob.upper[leaf], x)
        C, b = prob.coef[leaf], prob.intercept[leaf]
        y0 = C @ x + b
        # range of y over the box, to replace infinite output bounds by inactive finite ones
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        y_lo = C @ mid + b - np.abs(C) @ half - 1.0
        y_hi = C @ mid + b + np.abs(C) @ half + 1.0
        sq = np.sqrt(prob.beta * prob.v)
        self.dlo.value, self.dhi.value = lo - x, hi - x
        self.C.value = sq[:, None] * C
        self.c.value = sq * (y0 - t)
        self.Co.value, self.co.value = C, y0
        self.olo.value = np.where(np.isfinite(prob.out_lo), prob.out_lo, np.minimum(y_lo, prob.out_hi - 1))
        self.ohi.value = np.where(np.isfinite(prob.out_hi), prob.out_hi, np.maximum(y_hi, prob.out_lo + 1))
        self.w.value = prob.w
        try:
            self.problem.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10,
                               tol_feas=1e-10)
        except self.cp.error.SolverError as err:
            raise AssertionError(f"cvxpy failed: {err}") from err
        if self.problem.status in ("infeasible", "infeasible_inaccurate"):
            return np.inf, None
        xv = np.clip(x + self.d.value, lo, hi)
        return float(self.problem.value), xv

    def leaf_optimum(self, prob, x, t, leaf):
        """Exact optimum with the L0 term: minimum over the 2^m changed sets."""
        m = prob.m
        best, best_x = np.inf, None
        for S in itertools.product([False, True], repeat=m):
            S = np.array(S)
            if np.any(S & prob.immutable):
                continue
            J0, xv = self.solve(prob, x, t, leaf, S)
            if xv is None:
                continue
            J = objective(prob, x, t, xv, leaf)  # exact re-evaluation (counts L0 itself)
            # cvxpy's point might change fewer features than S; J above counts the truth.
            if J < best:
                best, best_x = J, xv
        return best, best_x


# ------------------------------------------------------------------- orderings and k-best
def tree_order(tree, leaf_a):
    """The paper's leaf order for states in leaves ``leaf_a`` (B,): (B, L) leaf indices,
    sorted by tree distance, then climb level, then depth-first leaf index. Padding
    leaves (leaf_mask False) come last."""
    path = np.asarray(tree.leaf_path)
    depth = np.asarray(tree.leaf_depth)
    mask = np.asarray(tree.leaf_mask, bool)
    L = path.shape[0]
    out = np.zeros((len(leaf_a), L), int)
    for s, a in enumerate(np.asarray(leaf_a)):
        keys = []
        for l in range(L):
            pa, pl = path[a], path[l]
            lca = -1
            for d in range(path.shape[1]):
                if pa[d] >= 0 and pa[d] == pl[d]:
                    lca = d
                else:
                    break
            dist = 0 if l == a else depth[a] + depth[l] - 2 * lca - 1
            climb = depth[a] - lca
            keys.append((not mask[l], dist, climb, l))
        out[s] = [k[3] for k in sorted(keys)]
    return out


def paper_optimum(J_leaf, order, num_explanations):
    """Best J over the first ``num_explanations`` leaves of the paper's order: (B,)."""
    first = order[:, :num_explanations]
    return np.min(np.take_along_axis(J_leaf, first, axis=1), axis=1)


def best_k(J_leaf, k):
    """Indices and values of the k best leaves per state (stable by leaf index)."""
    idx = np.argsort(J_leaf, axis=1, kind="stable")[:, :k]
    return idx, np.take_along_axis(J_leaf, idx, axis=1)
