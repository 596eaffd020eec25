"""Accuracy of explain() against exact float64 reference optima (tests/reference.py).

Part 1 validates the references themselves (cvxpy/Clarabel, dense random search), so a
failure in part 2 points at the solver. Part 2 runs explain(..., candidates="all") on
small random trees, ~200 states per configuration, and checks:

* J within 1e-4 (1 + |J*|) of the exact optimum on >= 99% of states;
* never below J* by more than that (J recomputed in float64 from x_cf, and the reported
  objective agreeing with the recomputation);
* never worse than the paper's method (first num_explanations leaves in tree-distance
  order, each solved exactly) by more than 1e-6 (1 + |J|);
* num_explanations=3: distinct leaves, ranked, each optimal in its leaf, matching the
  3 best leaves' optima;
* contrast: J* >= 0 -> Status.NO_IMPROVEMENT;
* tree.apply(x_cf) == leaf for every valid explanation.
"""

from __future__ import annotations

import functools
import itertools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reference as R
from conftest import explain_or_skip, random_states, random_tree, tree_prediction
from lmtcfe_jax.solve import SolverOptions

NUM_STATES = 200
TOL = 1e-4        # J tolerance, relative to 1 + |J*|
PAPER_TOL = 1e-6  # "never worse than the paper", relative to 1 + |J|
FRACTION = 0.99   # share of states that must reach the optimum


# ------------------------------------------------------------- part 1: the references
def _random_search_leaf(prob, x, r, leaf, rng, count=3000):
    """Best J over random points of the leaf (uniform, with coordinates snapped to x or
    the box bounds so that sparse faces are sampled too)."""
    m = prob.m
    lo, hi = prob.lower[leaf], prob.upper[leaf]
    pts = lo + rng.uniform(size=(count, m)) * (hi - lo)
    snap = rng.uniform(size=(count, m)) < 0.4
    choice = rng.integers(0, 3, size=(count, m))
    values = np.stack([np.broadcast_to(x, (count, m)), np.broadcast_to(lo, (count, m)),
                       np.broadcast_to(hi, (count, m))], axis=-1)
    pts = np.where(snap, np.take_along_axis(values, choice[..., None], -1)[..., 0], pts)
    pts = np.where(prob.immutable, x, pts)
    ok = R.feasible(prob, x, pts, np.full(count, leaf))
    if prob.mode == "contrast":
        ok &= ~np.all(np.abs(pts - x) <= prob.change_tol, axis=-1)
    if not ok.any():
        return np.inf
    return R.objective(prob, x, r, pts[ok], np.full(ok.sum(), leaf)).min()


def _reference_problem(seed, m, n, mode, lam, immutable, bounded):
    tree, _ = random_tree(100 + seed, m=m, n=n, num_leaves=10)
    S = random_states(tree, 5, seed)
    Y, leaf_a = tree_prediction(tree, S)
    ob = None
    if bounded:
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        lo[0], hi[0] = Y[:, 0].mean() - 1.0, Y[:, 0].mean() + 0.5
        if n > 1:
            lo[1] = Y[:, 1].mean() - 0.5
        ob = (lo, hi)
    prob = R.make_problem(tree, mode=mode, sparsity=lam, output_bounds=ob, immutable=immutable)
    rng = np.random.default_rng(seed)
    Rr = Y if mode == "contrast" else Y + rng.normal(size=Y.shape) * 1.5
    return prob, S.astype(np.float64), Rr, leaf_a


REF_CASES = [(seed, m, n, mode, lam, imm, bounded)
             for seed, (m, n) in enumerate([(2, 1), (3, 2), (4, 3)])
             for mode in ("contrast", "target")
             for lam, imm, bounded in ((0.0, None, False), (0.2, [0], False), (0.0, None, True),
                                       (0.2, [1], True))]


@pytest.mark.parametrize("case", REF_CASES, ids=lambda c: "-".join(map(str, c)))
def test_reference_not_beaten_by_random_search(case):
    seed, m, n, mode, lam, imm, bounded = case
    prob, S, Rr, leaf_a = _reference_problem(seed, m, n, mode, lam, imm, bounded)
    J, xc = R.leaf_optima(prob, S, Rr)
    leaves = np.broadcast_to(np.arange(prob.num_leaves), J.shape)
    fin = np.isfinite(J)
    assert fin.any()
    # the minimisers are feasible and reproduce J
    np.testing.assert_allclose(R.objective(prob, S[:, None], Rr[:, None], xc, leaves)[fin], J[fin])
    assert R.feasible(prob, S[:, None], xc, leaves)[fin].all()
    rng = np.random.default_rng(seed)
    for b in range(S.shape[0]):
        for l in range(prob.num_leaves):
            if not prob.leaf_ok[l]:
                continue
            if mode == "contrast" and l == leaf_a[b] and J[b, l] >= 0:
                continue  # own leaf without improvement: points near x approach 0 (+lambda)
            best = _random_search_leaf(prob, S[b], Rr[b], l, rng)
            if np.isinf(J[b, l]):
                assert np.isinf(best), f"reference calls leaf {l} infeasible for {S[b]}, random search {best}"
                continue
            assert best >= J[b, l] - 1e-9 * (1 + abs(J[b, l])), (
                f"random search beats the reference: state {S[b]}, leaf {l}, J*={J[b, l]}, "
                f"random {best}")


@pytest.mark.parametrize("case", [c for c in REF_CASES if c[3] == "target"],
                         ids=lambda c: "-".join(map(str, c)))
def test_target_reference_matches_cvxpy(case):
    seed, m, n, mode, lam, imm, bounded = case
    prob, S, Rr, _ = _reference_problem(seed, m, n, mode, lam, imm, bounded)
    J, _ = R.leaf_optima(prob, S, Rr)
    solver = _cvxpy(m, n)
    for b in range(2):
        for l in range(prob.num_leaves):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                Jc, _ = solver.leaf_optimum(prob, S[b], Rr[b], l)
            if np.isinf(Jc) or np.isinf(J[b, l]):
                assert np.isinf(Jc) and np.isinf(J[b, l]), (b, l, J[b, l], Jc)
                continue
            assert abs(Jc - J[b, l]) <= 1e-6 * (1 + abs(Jc)), (
                f"state {S[b]}, leaf {l}: KKT enumeration {J[b, l]}, cvxpy {Jc}")


@pytest.mark.parametrize("seed,m,n", [(0, 2, 1), (1, 3, 2), (2, 4, 3)])
def test_contrast_reference_matches_scipy_multistart(seed, m, n):
    """Contrast with output bounds: SLSQP from several starts in every orthant cell of
    every leaf (smooth there) never beats the vertex enumeration."""
    from scipy.optimize import minimize

    prob, S, Rr, leaf_a = _reference_problem(seed, m, n, "contrast", 0.0, None, True)
    J, _ = R.leaf_optima(prob, S, Rr)
    rng = np.random.default_rng(seed)
    finite = [(i, lo_, hi_) for i, (lo_, hi_) in enumerate(zip(prob.out_lo, prob.out_hi))]
    for b in range(2):
        x = S[b]
        for l in range(prob.num_leaves):
            if not prob.leaf_ok[l] or (l == leaf_a[b] and J[b, l] >= 0):
                continue
            C, c0 = prob.coef[l], prob.intercept[l]
            cons = []
            for i, lo_, hi_ in finite:
                if np.isfinite(lo_):
                    cons.append(dict(type="ineq", fun=lambda z, i=i, lo_=lo_: C[i] @ z + c0[i] - lo_,
                                     jac=lambda z, i=i: C[i]))
                if np.isfinite(hi_):
                    cons.append(dict(type="ineq", fun=lambda z, i=i, hi_=hi_: hi_ - C[i] @ z - c0[i],
                                     jac=lambda z, i=i: -C[i]))
            for signs in itertools.product([-1.0, 1.0], repeat=m):
                signs = np.array(signs)
                lo_c = np.where(signs > 0, np.maximum(x, prob.lower[l]), prob.lower[l])
                hi_c = np.where(signs > 0, prob.upper[l], np.minimum(x, prob.upper[l]))
                if np.any(lo_c > hi_c):
                    continue

                def f(z, signs=signs):
                    e = C @ z + c0 - Rr[b]
                    return (np.sum(prob.w * signs * (z - x)) - prob.alpha * np.sum(prob.v * e * e),
                            prob.w * signs - 2 * prob.alpha * C.T @ (prob.v * e))

                for _ in range(2):
                    z0 = lo_c + rng.uniform(size=m) * (hi_c - lo_c)
                    res = minimize(f, z0, jac=True, method="SLSQP", bounds=list(zip(lo_c, hi_c)),
                                   constraints=cons, options=dict(maxiter=200, ftol=1e-12))
                    z = np.clip(res.x, lo_c, hi_c)
                    if not R.feasible(prob, x, z, l) or np.all(np.abs(z - x) <= prob.change_tol):
                        continue
                    Jz = R.objective(prob, x, Rr[b], z, l)
                    assert Jz >= J[b, l] - 1e-8 * (1 + abs(J[b, l])), (
                        f"SLSQP beats the vertex enumeration: state {x}, leaf {l}, J*={J[b, l]}, "
                        f"SLSQP {Jz} at {z}")


@functools.lru_cache(maxsize=None)
def _cvxpy(m, n):
    return R.CvxpyTarget(m, n)


def test_tree_order_matches_definition():
    tree, _ = random_tree(7, m=3, n=1, num_leaves=20)
    path, depth = np.asarray(tree.leaf_path), np.asarray(tree.leaf_depth)
    L = tree.num_leaves
    order = R.tree_order(tree, np.arange(L))
    for a in range(L):
        assert order[a, 0] == a
        dist = []
        for l in order[a]:
            common = np.sum((path[a] == path[l]) & (path[a] >= 0)) - 1
            dist.append(0 if l == a else depth[a] + depth[l] - 2 * common - 1)
        assert np.all(np.diff(dist) >= 0), (a, dist)
        # siblings (distance 1) exist for a leaf whose parent's other child is a leaf
        assert sorted(order[a]) == list(range(L))


# --------------------------------------------------------------- part 2: explain()
def _bounds_from(Y, kind):
    n = Y.shape[1]
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    if kind == "target":
        lo[0] = np.quantile(Y[:, 0], 0.3)
        if n > 1:
            hi[1] = np.quantile(Y[:, 1], 0.6)
    else:  # contrast: limit how far y' may move
        lo[0], hi[0] = np.quantile(Y[:, 0], 0.1), np.quantile(Y[:, 0], 0.9)
    return lo, hi


# name: (tree seed, m, n, leaves, mode, options)
CONFIGS = {
    "contrast-basic": (1, 3, 2, 16, "contrast", {}),
    "contrast-sparse": (2, 4, 3, 32, "contrast", dict(sparsity=0.3)),
    "contrast-immutable": (3, 4, 2, 24, "contrast", dict(immutable=[1], alpha=2.0)),
    "contrast-immutable-sparse": (4, 3, 2, 40, "contrast", dict(immutable=[0], sparsity=0.15)),
    "contrast-scales-bounds": (5, 3, 1, 20, "contrast", dict(
        feature_scale="half", output_scale="double", input_bounds="inner", alpha=4.0)),
    "contrast-output-bounds": (6, 3, 2, 12, "contrast", dict(output_bounds="contrast")),
    "target-basic": (11, 3, 2, 16, "target", {}),
    "target-sparse": (12, 4, 3, 32, "target", dict(sparsity=0.2, beta=2.0)),
    "target-immutable": (13, 4, 2, 24, "target", dict(immutable=[0, 2])),
    "target-immutable-sparse": (14, 3, 2, 40, "target", dict(immutable=[1], sparsity=0.1)),
    "target-output-bounds": (15, 3, 2, 16, "target", dict(output_bounds="target")),
    "target-output-bounds-sparse": (16, 3, 2, 12, "target", dict(
        output_bounds="target", sparsity=0.2, immutable=[2])),
    "target-scales": (17, 4, 1, 20, "target", dict(
        feature_scale="half", output_scale="double", beta=0.5)),
    # Target mode's pure-JAX search, which the native kernel replaces on the CPU.
    "target-basic-pure-jax": (11, 3, 2, 16, "target", dict(solver=SolverOptions(native=False))),
    "target-immutable-pure-jax": (13, 4, 2, 24, "target", dict(immutable=[0, 2], solver=SolverOptions(native=False))),
}


class Case:
    """One configuration: tree, states, reference per-leaf optima and explain's answer."""

    def __init__(self, name):
        seed, m, n, leaves, mode, opts = CONFIGS[name]
        self.name, self.mode = name, mode
        self.tree, _ = random_tree(seed, m=m, n=n, num_leaves=leaves)
        tree = self.tree
        self.S = random_states(tree, NUM_STATES, 1000 + seed)
        self.Y, self.leaf_a = tree_prediction(tree, self.S)
        kw = dict(opts)
        if kw.get("feature_scale") == "half":
            kw["feature_scale"] = np.asarray(tree.feature_scale) * np.linspace(0.5, 1.5, m)
        if kw.get("output_scale") == "double":
            kw["output_scale"] = np.asarray(tree.output_scale) * 2.0
        if kw.get("input_bounds") == "inner":
            lo, hi = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
            kw["input_bounds"] = (lo + 0.1 * (hi - lo), hi - 0.05 * (hi - lo))
        if isinstance(kw.get("output_bounds"), str):
            kw["output_bounds"] = _bounds_from(self.Y, kw["output_bounds"])
        if mode == "target":
            rng = np.random.default_rng(seed)
            scale = np.asarray(kw.get("output_scale", tree.output_scale), np.float64)
            self.T = (self.Y + rng.normal(size=self.Y.shape) * 0.5 * scale).astype(np.float32)
            self.R = self.T.astype(np.float64)
        else:
            self.T, self.R = None, self.Y
        self.kw = kw
        self.prob = R.make_problem(tree, mode=mode, **{k: v for k, v in kw.items() if k != "solver"})
        self.J_leaf, self.x_leaf = R.leaf_optima(self.prob, self.S, self.R)
        self.J_star = self.J_leaf.min(axis=1)
        self.order = R.tree_order(tree, self.leaf_a)

    def explain(self, **extra):
        lm = explain_or_skip()
        target = {} if self.T is None else dict(target=self.T)
        exp = lm.explain(self.tree, self.S, mode=self.mode, **target, **self.kw, **extra)
        return lm, exp

    @functools.cached_property
    def exp3(self):
        return self.explain(num_explanations=3, candidates="all")


@functools.lru_cache(maxsize=None)
def _case(name):
    return Case(name)


@pytest.fixture(params=list(CONFIGS), scope="module")
def case(request):
    return _case(request.param)


def _np(exp):
    return {k: (None if getattr(exp, k) is None else np.asarray(getattr(exp, k)))
            for k in ("x_cf", "y_cf_tree", "leaf", "objective", "valid", "status")}


def _improving(case):
    """States where an explanation must exist: J* finite (and < 0 in contrast mode,
    with a margin so that borderline states are left out)."""
    J = case.J_star
    if case.mode == "contrast":
        return np.isfinite(J) & (J < -TOL)
    return np.isfinite(J)


def _fmt(case, b, got, want, leaf=None):
    return (f"[{case.name}] state {b}: x={case.S[b].tolist()} (leaf {case.leaf_a[b]}), "
            f"J={got!r} vs J*={want!r}" + ("" if leaf is None else f", explain leaf {leaf}, "
                                            f"reference best leaf {int(np.argmin(case.J_leaf[b]))}"))


def test_exact_optimum(case):
    lm, exp = case.exp3
    e = _np(exp)
    J0 = e["objective"][:, 0]
    need = _improving(case)
    err = np.abs(J0 - case.J_star)
    ok = err <= TOL * (1 + np.abs(case.J_star))
    bad = np.flatnonzero(need & ~ok)
    msg = "\n".join(_fmt(case, b, J0[b], case.J_star[b], e["leaf"][b, 0]) for b in bad[:10])
    assert ok[need].mean() >= FRACTION, (
        f"{len(bad)}/{need.sum()} states miss the optimum by more than {TOL}(1+|J*|):\n{msg}")
    assert np.all(e["status"][need] == lm.Status.OK), [
        (int(b), int(e["status"][b])) for b in np.flatnonzero(need & (e["status"] != lm.Status.OK))[:10]]


def test_never_below_optimum_and_objective_consistent(case):
    _, exp = case.exp3
    e = _np(exp)
    valid = e["leaf"] >= 0
    assert np.array_equal(valid, e["valid"]), "valid must be exactly the slots with a leaf"
    b_idx, s_idx = np.nonzero(valid)
    leaf = e["leaf"][b_idx, s_idx]
    x_cf = e["x_cf"][b_idx, s_idx].astype(np.float64)
    J_re = R.objective(case.prob, case.S[b_idx].astype(np.float64), case.R[b_idx], x_cf, leaf)
    J_rep = e["objective"][b_idx, s_idx].astype(np.float64)
    J_leaf_opt = case.J_leaf[b_idx, leaf]
    tol = TOL * (1 + np.abs(J_leaf_opt))
    # x_cf must be feasible (output bounds with the 1e-4 scale slack)
    feas = R.feasible(case.prob, case.S[b_idx], x_cf, leaf, tol=1e-4)
    assert feas.all(), "infeasible x_cf: " + "; ".join(
        f"state {b} slot {s} leaf {l} x_cf {x.tolist()}" for b, s, l, x in
        list(zip(b_idx[~feas], s_idx[~feas], leaf[~feas], x_cf[~feas]))[:5])
    # the reported objective is J at x_cf
    inconsistent = np.abs(J_rep - J_re) > TOL * (1 + np.abs(J_re))
    assert not inconsistent.any(), "reported objective != J(x_cf): " + "; ".join(
        f"state {b} slot {s}: reported {r} recomputed {j}" for b, s, r, j in
        list(zip(b_idx[inconsistent], s_idx[inconsistent], J_rep[inconsistent], J_re[inconsistent]))[:5])
    # nothing beats the exact optimum of its leaf
    below = J_re < J_leaf_opt - tol
    assert not below.any(), "J below the exact optimum of its leaf (a bug):\n" + "\n".join(
        _fmt(case, b, j, jl, l) for b, j, jl, l in
        list(zip(b_idx[below], J_re[below], J_leaf_opt[below], leaf[below]))[:10])


def test_not_worse_than_paper(case):
    _, exp = case.exp3
    e = _np(exp)
    x_cf = e["x_cf"][:, 0].astype(np.float64)
    leaf = e["leaf"][:, 0]
    J = np.where(leaf >= 0, R.objective(case.prob, case.S, case.R, np.nan_to_num(x_cf),
                                        np.maximum(leaf, 0)), np.inf)
    for k in (1, 3):
        paper = R.paper_optimum(case.J_leaf, case.order, k)
        if case.mode == "contrast":
            paper = np.where(paper < 0, paper, np.inf)  # no counterfactual from the paper either
        worse = np.isfinite(paper) & (J > paper + PAPER_TOL * (1 + np.abs(paper)))
        assert not worse.any(), f"worse than the paper's method with {k} leaves:\n" + "\n".join(
            _fmt(case, b, J[b], paper[b], leaf[b]) for b in np.flatnonzero(worse)[:10])


def test_top3_distinct_ranked_and_optimal(case):
    _, exp = case.exp3
    e = _np(exp)
    valid = e["leaf"] >= 0
    obj = e["objective"]
    for b in range(NUM_STATES):
        leaves = e["leaf"][b][valid[b]]
        assert len(set(leaves.tolist())) == len(leaves), f"state {b}: repeated leaves {leaves}"
        assert np.all(valid[b][:-1] >= valid[b][1:]), f"state {b}: valid slots not first {valid[b]}"
        assert np.all(np.diff(obj[b][valid[b]]) >= -1e-6), f"state {b}: not ranked {obj[b]}"
    # each slot matches the k-th best leaf optimum
    ref_leaf, best_raw = R.best_k(case.J_leaf, 3)
    best = np.where(best_raw < 0, best_raw, np.inf) if case.mode == "contrast" else best_raw
    for s in range(3):
        want, got = best[:, s], obj[:, s].astype(np.float64)
        clear = np.isfinite(want) & ((case.mode != "contrast") | (want < -TOL))
        with np.errstate(invalid="ignore"):
            ok = np.abs(got - want) <= TOL * (1 + np.abs(want))
        rate = ok[clear].mean() if clear.any() else 1.0
        assert rate >= FRACTION, (
            f"slot {s}: only {rate:.3f} of states match the {s + 1}-th best leaf optimum:\n"
            + "\n".join(_fmt(case, b, got[b], want[b], e["leaf"][b, s])
                        + f", reference {s + 1}-th leaf {ref_leaf[b, s]}"
                        for b in np.flatnonzero(clear & ~ok)[:10]))
        # no explanation in slot s when fewer than s + 1 leaves have one
        none_wanted = (best_raw[:, s] >= TOL) if case.mode == "contrast" else ~np.isfinite(best_raw[:, s])
        extra = np.flatnonzero(valid[:, s] & none_wanted)
        assert len(extra) == 0, f"slot {s} filled although no leaf qualifies: " + "; ".join(
            _fmt(case, b, got[b], best_raw[b, s], e["leaf"][b, s]) for b in extra[:5])


def test_contrast_no_improvement_status(case):
    if case.mode != "contrast":
        pytest.skip("contrast mode only")
    lm, exp = case.exp3
    e = _np(exp)
    none = case.J_star >= TOL * 1  # clearly no improving counterfactual
    bad = np.flatnonzero(none & (e["status"] != lm.Status.NO_IMPROVEMENT))
    assert len(bad) == 0, "expected NO_IMPROVEMENT:\n" + "\n".join(
        _fmt(case, b, e["objective"][b, 0], case.J_star[b]) + f" status {e['status'][b]}" for b in bad[:10])
    assert not e["valid"][none].any()


def test_target_status(case):
    if case.mode != "target":
        pytest.skip("target mode only")
    lm, exp = case.exp3
    e = _np(exp)
    want = np.where(np.isfinite(case.J_star), lm.Status.OK, lm.Status.INFEASIBLE)
    bad = np.flatnonzero(e["status"] != want)
    assert len(bad) == 0, [(int(b), int(e["status"][b]), float(case.J_star[b])) for b in bad[:10]]


def test_apply_matches_leaf(case):
    _, exp = case.exp3
    e = _np(exp)
    b_idx, s_idx = np.nonzero(e["leaf"] >= 0)
    x_cf = e["x_cf"][b_idx, s_idx]
    applied = np.asarray(case.tree.apply(x_cf))
    wrong = applied != e["leaf"][b_idx, s_idx]
    assert not wrong.any(), "tree.apply(x_cf) != leaf: " + "; ".join(
        f"state {b} slot {s} x_cf {x.tolist()} leaf {l} apply {a}" for b, s, x, l, a in
        list(zip(b_idx[wrong], s_idx[wrong], x_cf[wrong], e["leaf"][b_idx, s_idx][wrong], applied[wrong]))[:5])
    # y_cf_tree is the leaf model at x_cf
    y = np.asarray(case.tree.predict_leaf(x_cf, e["leaf"][b_idx, s_idx]))
    np.testing.assert_allclose(e["y_cf_tree"][b_idx, s_idx], y, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------- restricted candidate sets
def _box_order(case):
    """Leaves by weighted L1 distance from x to the feasible box (infeasible last)."""
    p = case.prob
    gap = np.maximum(np.maximum(p.lower[None] - case.S[:, None], case.S[:, None] - p.upper[None]), 0)
    dist = np.sum(gap * p.w, axis=-1)
    imm_out = np.any(p.immutable & (gap > 0), axis=-1)
    dist = np.where(p.leaf_ok[None] & ~imm_out, dist, np.inf)
    return np.argsort(dist, axis=1, kind="stable")


@pytest.mark.parametrize("name,ordering", [
    ("contrast-sparse", "tree"), ("contrast-immutable", "box"), ("target-sparse", "box"),
    ("target-output-bounds", "tree")])
def test_candidates_k(name, ordering):
    K = 4
    case = _case(name)
    _, exp = case.explain(num_explanations=1, candidates=K, ordering=ordering)
    e = _np(exp)
    x_cf, leaf = e["x_cf"][:, 0].astype(np.float64), e["leaf"][:, 0]
    J = np.where(leaf >= 0, R.objective(case.prob, case.S, case.R, np.nan_to_num(x_cf),
                                        np.maximum(leaf, 0)), np.inf)
    order = case.order if ordering == "tree" else _box_order(case)
    want = R.paper_optimum(case.J_leaf, order, K)
    if case.mode == "contrast":
        want = np.where(want < 0, want, np.inf)
    # never better than the global optimum, never worse than the paper with K leaves
    below = J < case.J_star - TOL * (1 + np.abs(case.J_star))
    assert not below.any(), [_fmt(case, b, J[b], case.J_star[b]) for b in np.flatnonzero(below)[:5]]
    if ordering == "tree":
        worse = np.isfinite(want) & (J > want + PAPER_TOL * (1 + np.abs(want)))
        assert not worse.any(), "worse than the paper with K leaves:\n" + "\n".join(
            _fmt(case, b, J[b], want[b], leaf[b]) for b in np.flatnonzero(worse)[:10])
    clear = np.isfinite(want) & ((case.mode != "contrast") | (want < -TOL))
    with np.errstate(invalid="ignore"):
        ok = np.abs(J - want) <= TOL * (1 + np.abs(want))
    assert ok[clear].mean() >= FRACTION, "\n".join(
        _fmt(case, b, J[b], want[b], leaf[b]) for b in np.flatnonzero(clear & ~ok)[:10])


@pytest.mark.parametrize("m", [1, 3, 8])
def test_unrolled_cholesky_solves_spd_systems(m):
    from lmtcfe_jax.solve import _cholesky, _cholesky_solve
    rng = np.random.default_rng(m)
    a = rng.normal(size=(m, m + 2))
    spd = (a @ a.T + 0.1 * np.eye(m)).astype(np.float32)
    b = rng.normal(size=m).astype(np.float32)
    factor = np.asarray(_cholesky(jnp.asarray(spd)))
    np.testing.assert_allclose(factor @ factor.T, spd, rtol=1e-4, atol=1e-4)
    assert np.all(np.triu(factor, 1) == 0)
    np.testing.assert_allclose(np.asarray(_cholesky_solve(jnp.asarray(factor), jnp.asarray(b))),
                               np.linalg.solve(spd.astype(np.float64), b), rtol=1e-3, atol=1e-4)


# Two docking-tree leaf problems (target mode, beta = 10, 8 features, 5 outputs) whose
# free blocks are ill-conditioned: with one refinement of the active set's solve and 16
# steps, the leaf optimum came out 5.7e-4 and 4.6e-4 (relative) above float64's.
_DOCKING_WEIGHTS = dict(
    feature=[0.051968552, 0.047163438, 0.15952066, 0.09820016, 0.16846524, 0.74702847, 1.4679126, 1.3319846],
    output=[1.2959883e-02, 2.1525782e-03, 1.6664534e+00, 2.8247505e-03, 2.4698546e+00])
_ILL_CONDITIONED_LEAVES = [
    dict(x=[10.803691, 5.1589813, 2.5911844, 3.342823, 0.6903868, 0.2052017, 0.0, 0.0],
         lower=[9.6697168, 3.581917, 2.2797146, 8.5067749e-04, -3.0400071, -0.16473673, -0.48140985, -0.31200698],
         upper=[15.241321, 10.569423, 3.128618, 10.184134, 2.8959358, 1.1739004, 0.19982967, 0.43875244],
         coef=[[-0.705542684, 1.17305326, -3.16437912, 1.80602968, -0.532554626, -6.36295652, -27.1211224, 25.0728073],
               [0.111955136, -0.0855061784, -0.429115891, 0.251926899, 0.5515728, -1.33744133, -1.17772675, 2.19774222],
               [0.00785316713, -0.106953412, 0.151898012, 0.02103623, -0.24112007, -0.23848787, -2.20299697, 4.0920577],
               [-0.00987343676, -0.0757843331, 0.057800144, 0.0310811047, 0.240974277, 0.246574134, 2.71517777, 0.111343406],
               [0.026113959, -0.17833811, 0.258931667, 0.0285495799, -0.186169714, -0.795111001, -3.6092267, 4.53248215]],
         e0=[-7.8072286, -0.60643387, 0.13036996, -0.13294029, 0.13512963]),
    dict(x=[10.40828, -6.9143314, 1.3439186, 4.5142994, -0.2290852, 0.33580375, 0.06341243, -0.17983428],
         lower=[7.1181335, -10.633442, 1.4624943, 8.5067749e-04, -3.0400071, -0.16473673, -0.48140985, -0.31200698],
         upper=[8.575528, -4.080645, 3.128618, 10.184134, 2.8959358, 1.1739004, 0.19982967, 0.43875244],
         coef=[[-1.13898706, 1.51863205, -0.532262802, -3.07913589, -9.20910931, -4.58241272, 20.5644913, 28.151062],
               [1.62431085, 0.0699996203, -14.7420549, 1.63626826, 3.30774736, -16.2820854, -118.110489, -42.4636459],
               [0.0530245043, -0.0658710971, 0.193617433, -0.236310363, -0.41690892, -0.0977976322, -1.7379092, 0.856523633],
               [2.33889532, 0.296764612, -12.2975798, 2.76234579, 8.24644566, 16.3662663, 57.5979538, 1.30382049],
               [0.107630074, -0.0909872949, -0.0749594048, -0.261605203, -0.237986654, 0.189161316, -3.59568524, 1.63195336]],
         e0=[-5.696656, 7.5777264, 0.13379481, 8.432768, 0.24829909]),
]


@pytest.mark.parametrize("leaf", range(len(_ILL_CONDITIONED_LEAVES)))
def test_active_set_reaches_the_float64_optimum_of_ill_conditioned_leaves(leaf):
    import cvxpy as cp
    from lmtcfe_jax.problem import LeafProblem, Weights, objective
    from lmtcfe_jax.solve import SolverOptions, leaf_curvature, solve_leaf

    case = {k: np.asarray(v, np.float32) for k, v in _ILL_CONDITIONED_LEAVES[leaf].items()}
    w, v = (np.asarray(_DOCKING_WEIGHTS[k], np.float32) for k in ("feature", "output"))
    n = case["e0"].shape[0]
    p = LeafProblem(**{k: jnp.asarray(a) for k, a in case.items()}, e_lower=jnp.full(n, -jnp.inf),
                    e_upper=jnp.full(n, jnp.inf), feasible=jnp.asarray(True))
    wts = Weights(jnp.asarray(w), jnp.asarray(v), jnp.asarray(1e-6 / w), jnp.float32(10.0), jnp.float32(0.0))
    x_new = solve_leaf(p, wts, leaf_curvature(p.coef[None], wts.output)[0], SolverOptions(), False, False, False)
    found = float(objective(p, x_new, wts))

    c64 = {k: a.astype(np.float64) for k, a in case.items()}
    d = cp.Variable(c64["x"].shape[0])
    exact = cp.Problem(cp.Minimize(w.astype(np.float64) @ cp.abs(d) + 10.0 * cp.sum(
        cp.multiply(v.astype(np.float64), cp.square(c64["e0"] + c64["coef"] @ d)))),
        [d >= c64["lower"] - c64["x"], d <= c64["upper"] - c64["x"]])
    exact.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert found <= exact.value * (1 + 1e-5), (found, exact.value)
    assert found >= exact.value * (1 - 1e-5), (found, exact.value)   # the same problem in both


def test_one_output_minimum_is_the_value_at_the_exact_minimiser():
    """The projected bound's closed form (prices sorted by a network) equals J at
    single_output_move's minimiser, with open sides, zero coefficients and x outside the
    box."""
    from lmtcfe_jax.problem import Weights, _one_output_minimum, single_output_move

    rng = np.random.default_rng(5)
    m, P = 8, 4000
    d_lower = rng.uniform(-2, 1, size=(m, P))
    d_upper = d_lower + rng.uniform(0, 3, size=(m, P))
    d_upper[1, ::5] = np.inf
    d_lower[2, ::3] = -np.inf
    c = rng.normal(size=(m, P)) * (rng.uniform(size=(m, P)) > 0.2)
    e0 = rng.normal(size=P) * 4
    w = rng.uniform(0.1, 2, size=m)
    wts = Weights(jnp.asarray(w, jnp.float32), jnp.ones(1, jnp.float32), jnp.full(m, 1e-6, jnp.float32),
                  jnp.float32(3.0), jnp.float32(0.0))
    args = [jnp.asarray(a, jnp.float32) for a in (e0, c, d_lower, d_upper)]
    value = np.asarray(_one_output_minimum(*args, wts), np.float64)
    d = np.asarray(single_output_move(*args, wts.feature[:, None], wts.quadratic), np.float64)
    d = np.clip(d, d_lower, d_upper)
    at_minimiser = np.sum(w[:, None] * np.abs(d), axis=0) + 3.0 * (e0 + np.sum(c * d, axis=0)) ** 2
    np.testing.assert_allclose(value, at_minimiser, rtol=2e-5, atol=1e-5)


def test_convex_target_lanes_equal_the_one_lane_solver():
    """Target mode's lanes-last solver (explain's, several outputs) gives each lane what
    solve_leaf gives it alone (the same FISTA steps and active set), whatever the lanes
    beside it; the ill-conditioned docking leaves among them."""
    from lmtcfe_jax.problem import LeafProblem, Weights, objective
    from lmtcfe_jax.solve import SolverOptions, convex_target_lanes, leaf_curvature, solve_leaf

    rng = np.random.default_rng(3)
    P, m, n = 48, 8, 5
    x = rng.normal(size=(P, m))
    lower = x - rng.uniform(-0.5, 2.0, size=(P, m))
    upper = lower + rng.uniform(0.1, 3.0, size=(P, m))
    upper[::7, 2] = np.inf   # open sides as unbounded inputs give
    case = dict(x=x, lower=lower, upper=upper, coef=rng.normal(size=(P, n, m)) * rng.uniform(0.1, 5, size=(P, n, 1)),
                e0=rng.normal(size=(P, n)) * 3)
    for i, leaf in enumerate(_ILL_CONDITIONED_LEAVES):
        for k, a in leaf.items():
            case[k][i] = a
    p = LeafProblem(**{k: jnp.asarray(a, jnp.float32) for k, a in case.items()}, e_lower=jnp.full((P, n), -jnp.inf),
                    e_upper=jnp.full((P, n), jnp.inf), feasible=jnp.ones(P, bool))
    w, v = (jnp.asarray(_DOCKING_WEIGHTS[k], jnp.float32) for k in ("feature", "output"))
    wts = Weights(w, v, 1e-6 / w, jnp.float32(10.0), jnp.float32(0.0))
    curvature = leaf_curvature(p.coef, wts.output)
    opts = SolverOptions()
    lanes = np.asarray(convex_target_lanes(p, wts, curvature, opts))
    one = np.asarray(jax.vmap(lambda q, c: solve_leaf(q, wts, c, opts, False, False, False))(p, curvature))
    j_lanes, j_one = (np.asarray(jax.vmap(objective, (0, 0, None))(p, jnp.asarray(a), wts)) for a in (lanes, one))
    np.testing.assert_allclose(j_lanes, j_one, rtol=1e-6)
    np.testing.assert_allclose(lanes, one, rtol=1e-5, atol=1e-5)
    first = jax.tree.map(lambda a: a[:5], p)
    np.testing.assert_array_equal(np.asarray(convex_target_lanes(first, wts, curvature[:5], opts)), lanes[:5])


def test_lowest_picks_top_ks_column():
    """The exact path's leaf choice for k = 1 equals top_k's: the first of equal lowest
    bounds, column 0 where every bound is +inf."""
    from lmtcfe_jax.branch_and_bound import lowest
    rng = np.random.default_rng(0)
    bound = rng.integers(0, 4, size=(64, 9)).astype(np.float32)   # many ties
    bound[rng.random(bound.shape) < 0.3] = np.inf
    bound[5] = np.inf
    want = np.asarray(jax.lax.top_k(-jnp.asarray(bound), 1)[1])
    np.testing.assert_array_equal(np.asarray(lowest(jnp.asarray(bound))), want)
    assert want[5, 0] == 0


def _bound_case(case):
    """A reference case's leaf optima J (states, leaves) and, in float32, its tree, states,
    references, constraints and weights, for checking bounds leaf by leaf."""
    from lmtcfe_jax.problem import Constraints, Weights

    seed, m, n, mode, lam, imm, bounded = case
    prob, S, Rr, _ = _reference_problem(seed, m, n, mode, lam, imm, bounded)
    J, _ = R.leaf_optima(prob, S, Rr)
    tree, _ = random_tree(100 + seed, m=m, n=n, num_leaves=10)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    cons = Constraints(f32(tree.data_lower), f32(tree.data_upper), f32(prob.out_lo), f32(prob.out_hi),
                       jnp.asarray(prob.immutable))
    quadratic = -prob.alpha if mode == "contrast" else prob.beta
    wts = Weights(f32(prob.w), f32(prob.v), f32(prob.change_tol), jnp.float32(quadratic), jnp.float32(lam))
    return J, tree, f32(S), f32(Rr), cons, wts


@pytest.mark.parametrize("case", REF_CASES, ids=lambda c: "-".join(map(str, c)))
def test_lower_bounds_never_exceed_a_leafs_optimum(case):
    """The branch and bound's per-leaf bounds (the one-output projections in target mode)
    are below the reference optimum of every leaf, so no leaf that could win is skipped."""
    from lmtcfe_jax.problem import feasible_box, lower_bounds

    seed, m, n, mode, lam, imm, bounded = case
    J, tree, x, r, cons, wts = _bound_case(case)
    boxes = jax.vmap(jax.vmap(feasible_box, (None, 0, None, None)), (None, None, 0, None))
    lower, upper, ok = boxes(tree, jnp.arange(tree.num_leaves), x, cons)
    bound = np.asarray(lower_bounds(x, r, lower, upper, tree.coef, tree.intercept, ok, cons, wts,
                                    contrast=mode == "contrast"), np.float64)
    finite = np.isfinite(J)
    assert finite.any()
    assert np.all(bound[finite] <= J[finite] + 1e-5 * (1 + np.abs(J[finite]))), (
        np.max(bound[finite] - J[finite]))
    if mode == "target" and lam == 0 and not bounded and n == 1:
        # One output, no L0, no output bounds: the projection bound is the optimum itself.
        np.testing.assert_allclose(bound[finite], J[finite], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("case", [c for c in REF_CASES if c[3] == "target" and c[4] == 0 and not c[6] and c[2] > 1],
                         ids=lambda c: "-".join(map(str, c)))
@pytest.mark.parametrize("sweeps", [0, 1, 8])
def test_refined_bounds_never_exceed_a_leafs_optimum(case, sweeps):
    """The branch and bound's refined bound (the one-output bound along the residual after
    coordinate descent) stays below the reference optimum of every leaf, whatever the
    number of sweeps, and with many sweeps it is close to it."""
    from lmtcfe_jax.problem import leaf_problem, refined_lower_bound

    J, tree, x, r, cons, wts = _bound_case(case)
    per_leaf = jax.vmap(lambda l, xi, ri: refined_lower_bound(leaf_problem(tree, l, xi, ri, cons), wts, sweeps),
                        (0, None, None))
    bound = np.asarray(jax.vmap(per_leaf, (None, 0, 0))(jnp.arange(tree.num_leaves), x, r), np.float64)
    finite = np.isfinite(J)
    assert finite.any()
    assert np.all(bound[finite] <= J[finite] + 1e-5 * (1 + np.abs(J[finite]))), np.max(bound[finite] - J[finite])
    if sweeps == 8:
        assert np.median(bound[finite] / np.maximum(J[finite], 1e-12)) > 0.9


@pytest.mark.parametrize("n", [1, 3])
def test_target_mode_with_unbounded_inputs(n):
    """Open input bounds leave leaf boxes infinite (and constant leaves have zero
    coefficients): the bounds must not turn 0 * inf or inf - inf into NaN and call every
    leaf infeasible. With the optimum inside the data box, the answer is the same as with
    bounds far outside it."""
    lm = explain_or_skip()
    tree, _ = random_tree(40 + n, m=4, n=n, num_leaves=24, constant_fraction=0.25)
    S = random_states(tree, 64, 7)
    Y, _ = tree_prediction(tree, S)
    T = (Y + 0.3 * np.asarray(tree.output_scale)).astype(np.float32)
    lo, hi = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    wide = (lo - 100 * (hi - lo), hi + 100 * (hi - lo))
    open_ = (np.full(4, -np.inf), np.full(4, np.inf))
    a = lm.explain(tree, S, mode="target", target=T, input_bounds=open_)
    b = lm.explain(tree, S, mode="target", target=T, input_bounds=wide)
    assert np.all(np.asarray(a.status) == lm.Status.OK)
    np.testing.assert_allclose(np.asarray(a.objective), np.asarray(b.objective), rtol=1e-5, atol=1e-6)


def test_refined_bounds_leave_the_branch_and_bound_exact():
    """Target mode with several outputs refines open leaves' bounds before solving them:
    the same optima as without refinement (k = 2) on an 8-input, 5-output tree; and the
    native kernel's (its own lazily refined bounds, float64 solves) the same again."""
    from lmtcfe_jax import SolverOptions, explain

    tree, _ = random_tree(7, m=8, n=5, num_leaves=48)
    states = random_states(tree, 96, 3)
    target = np.asarray(tree.predict(states)) + np.random.default_rng(3).normal(size=(96, 5)).astype(np.float32)
    kw = dict(mode="target", target=target, beta=4.0, num_explanations=2)
    refined = explain(tree, states, **kw, solver=SolverOptions(native=False))
    plain = explain(tree, states, **kw, solver=SolverOptions(refine_sweeps=0, native=False))
    kernel = explain(tree, states, **kw)
    assert np.isfinite(np.asarray(plain.objective)).all()
    np.testing.assert_allclose(np.asarray(refined.objective), np.asarray(plain.objective), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(kernel.objective), np.asarray(plain.objective), rtol=1e-5, atol=1e-6)
