"""Minimal-change contrast (mode="change") and the hard target band (target_band=True)
against an independent reference: every leaf's LP/MILP solved by scipy's HiGHS in
float64, the best over the leaves; plus the properties every explanation must have."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import Bounds, LinearConstraint, milp

from lmtcfe_jax import FlatTree, Status, branch_and_bound, explain
from lmtcfe_jax.solve import SolverOptions
from lmtcfe_jax.synthetic import fit_tree, make_function

RELATIVE = 1e-5


def _tree(m, n, leaves, seed):
    return fit_tree(make_function(m, n, seed), m, leaves, num_samples=3000, seed=seed)


def _leaf_box(tree, leaf, x, lower, upper, immutable):
    lo = np.maximum(np.nextafter(np.asarray(tree.leaf_lower[leaf], np.float32), np.float32(np.inf)), lower)
    hi = np.minimum(np.asarray(tree.leaf_upper[leaf]), upper)
    outside = immutable & ((x < lo) | (x > hi))     # an immutable feature the leaf excludes
    lo, hi = np.where(immutable, x, lo), np.where(immutable, x, hi)
    lo = np.where(np.any(outside), np.inf, lo)
    return lo.astype(np.float64), hi.astype(np.float64)


def _reference(tree, x, requirement, w, lam, lower, upper, immutable, support=None):
    """min sum w|d| + lam * #(d != 0) over every leaf box, subject to one of the linear
    requirements (c (n,)-row, e0, lo, hi) on e = e0 + C d: as a MILP in (d+, d-, z)."""
    m = x.shape[0]
    best = np.inf
    for leaf in range(tree.num_leaves):
        if not bool(tree.leaf_mask[leaf]):
            continue
        lo, hi = _leaf_box(tree, leaf, x, lower, upper, immutable)
        if support is not None:
            lo = np.maximum(lo, np.asarray(tree.support_lower[leaf], np.float64))
            hi = np.minimum(hi, np.asarray(tree.support_upper[leaf], np.float64))
        if np.any(lo > hi):
            continue
        coef = np.asarray(tree.coef[leaf], np.float64)
        e0 = coef @ x + np.asarray(tree.intercept[leaf], np.float64)
        for rows, e_lo, e_hi in requirement(coef, e0):
            dl, du = lo - x, hi - x
            big = np.maximum(np.abs(dl), np.abs(du))
            # variables: d+ (m), d- (m), z (m) binary with d+ + d- <= big z
            cost = np.concatenate([w, w, np.full(m, lam)])
            A = [np.hstack([rows, -rows, np.zeros((rows.shape[0], m))]),          # e bounds
                 np.hstack([np.eye(m), -np.eye(m), np.zeros((m, m))]),           # d in box
                 np.hstack([np.eye(m), np.eye(m), -np.diag(big)])]               # z switches
            cons = [LinearConstraint(A[0], e_lo - rows @ np.zeros(m), e_hi),
                    LinearConstraint(A[1], dl, du),
                    LinearConstraint(A[2], -np.inf, 0.0)]
            res = milp(cost, constraints=cons, integrality=np.r_[np.zeros(2 * m), np.ones(m) if lam > 0 else np.zeros(m)],
                       bounds=Bounds(np.zeros(3 * m), np.r_[np.full(2 * m, np.inf), np.ones(m)]),
                       options=dict(mip_rel_gap=1e-9))
            if res.status == 0:
                best = min(best, res.fun)
    return best


def _matches_reference(result, b, want, unexplained) -> bool:
    """State b's J equals the reference optimum ``want``, or both say there is none (the
    state's status then ``unexplained``). Whether there is an explanation to check further."""
    if not np.isfinite(want):
        assert int(result.status[b]) == unexplained, b
        return False
    got = float(result.objective[b, 0])
    assert int(result.status[b]) == Status.OK, b
    assert abs(got - want) <= RELATIVE * (1 + abs(want)) + 1e-6, (b, got, want)
    return True


def _change_requirement(delta, y):
    def requirement(coef, e0):
        n = coef.shape[0]
        out = []
        for i in range(n):
            shift = e0[i] - y[i]
            out.append((coef[i:i + 1], np.array([delta[i] - shift]), np.array([np.inf])))
            out.append((coef[i:i + 1], np.array([-np.inf]), np.array([-delta[i] - shift])))
        return out
    return requirement


def _band_requirement(target, half):
    def requirement(coef, e0):
        return [(coef, target - half - e0, target + half - e0)]
    return requirement


CASES = [  # (seed, m, n, leaves, sparsity, immutable)
    (0, 2, 1, 12, 0.0, None),
    (1, 3, 1, 16, 0.0, [1]),
    (2, 3, 2, 16, 0.0, None),
    (3, 4, 2, 20, 0.05, None),
    (4, 3, 3, 16, 0.1, [0]),
    (5, 6, 2, 40, 0.0, None),    # m >= NEAREST_FIRST_FEATURES: the nearest leaves first
]


@pytest.mark.parametrize("native", [True, False], ids=["native", "pure-jax"])
@pytest.mark.parametrize("case", CASES)
def test_change_mode_equals_the_milp_over_every_leaf(case, native):
    """Without L0 the CPU's default runs minimal change in the native kernel; both
    searches (and with L0 the pure-JAX one) equal the MILP reference."""
    seed, m, n, leaves, lam, imm = case
    tree = _tree(m, n, leaves, seed)
    rng = np.random.default_rng(seed)
    lower, upper = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    states = rng.uniform(lower, upper, (12, m)).astype(np.float32)
    y = np.asarray(tree.predict(states))
    delta = 0.3 * np.asarray(tree.output_scale)
    immutable = np.zeros(m, bool) if imm is None else np.isin(np.arange(m), imm)
    result = explain(tree, states, mode="change", min_change=delta, sparsity=lam, immutable=imm,
                     solver=SolverOptions(native=native))
    w = 1.0 / np.asarray(tree.feature_scale, np.float64)
    for b in range(len(states)):
        x = states[b].astype(np.float64)
        want = _reference(tree, x, _change_requirement(delta, y[b].astype(np.float64)), w, lam,
                          lower, upper, immutable)
        if not _matches_reference(result, b, want, Status.UNREACHABLE):
            continue
        # the change holds under the tree, in the leaf, immutables fixed
        x_cf = np.asarray(result.x_cf[b, 0])
        assert int(tree.apply(x_cf[None])[0]) == int(result.leaf[b, 0])
        change = np.asarray(result.y_cf_tree[b, 0]) - y[b]
        assert np.any(np.abs(change) >= delta * (1 - 1e-5)), (change, delta)
        assert float(result.margin_tree[b, 0]) >= -1e-5
        np.testing.assert_array_equal(x_cf[immutable], states[b][immutable])


# (case, the target's shift from the tree's output, per output, in output scales). With
# several outputs each leaf is an LP (with L0, one per support), and the leaves' bounds
# (each output alone, the missed bands summed) prune before it is solved.
BAND_CASES = [(case, (0.5,) * case[2]) for case in CASES[:4]] + [
    ((4, 3, 3, 16, 0.1, [0]), (0.2, -0.2, 0.2)), ((7, 4, 3, 24, 0.0, [2]), (0.2, -0.2, 0.2)),
    ((8, 5, 4, 30, 0.0, None), (0.2, -0.2, 0.2, -0.2))]


@pytest.mark.parametrize("native", [True, False], ids=["native", "pure-jax"])
@pytest.mark.parametrize("case, shift", BAND_CASES)
def test_target_band_equals_the_lp_over_every_leaf(case, shift, native):
    """Without L0 the CPU's default runs the band in the native kernel; both searches
    (and with L0 the pure-JAX one) equal the LP/MILP reference."""
    (seed, m, n, leaves, lam, imm) = case
    tree = _tree(m, n, leaves, seed)
    rng = np.random.default_rng(seed + 10)
    lower, upper = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    states = rng.uniform(lower, upper, (12, m)).astype(np.float32)
    target = np.asarray(tree.predict(states)) + np.asarray(shift) * np.asarray(tree.output_scale)
    tol = 0.1
    immutable = np.zeros(m, bool) if imm is None else np.isin(np.arange(m), imm)
    result = explain(tree, states, mode="target", target=target, target_band=True, target_tolerance=tol,
                     sparsity=lam, immutable=imm, solver=SolverOptions(native=native))
    w = 1.0 / np.asarray(tree.feature_scale, np.float64)
    half = tol * np.asarray(tree.output_scale, np.float64)
    for b in range(len(states)):
        x = states[b].astype(np.float64)
        want = _reference(tree, x, _band_requirement(target[b].astype(np.float64), half), w, lam,
                          lower, upper, immutable)
        if not _matches_reference(result, b, want, Status.INFEASIBLE):
            continue
        miss = np.abs(np.asarray(result.y_cf_tree[b, 0]) - target[b]) - half
        assert np.all(miss <= 1e-4 * np.asarray(tree.output_scale)), miss


def test_band_lp_equals_highs_on_docking_sized_leaves():
    """The band's per-leaf LP (m = 8, n = 5, the docking size) on 400 random leaf problems,
    the state inside or outside the box, some with no point meeting the band: the
    optimum D equals HiGHS's to 1e-5 relative, x' lies in the box and meets the band, and
    +inf exactly where the LP is infeasible."""
    from scipy.optimize import linprog

    from lmtcfe_jax.minimal_change import solve_band_lp
    from lmtcfe_jax.problem import LeafProblem, Weights

    B, m, n = 400, 8, 5
    rng = np.random.default_rng(0)
    x = rng.normal(size=(B, m))
    centre = x + rng.normal(scale=0.7, size=(B, m))
    half = rng.uniform(0.2, 1.5, size=(B, m))
    lower, upper = centre - half, centre + half
    coef = rng.normal(size=(B, n, m))
    e0 = rng.normal(size=(B, n))
    # Bands around the output at a random point of the box, moved by a few of their widths.
    inside = rng.uniform(lower, upper)
    width = rng.uniform(0.05, 0.6, size=(B, n))
    mid = e0 + np.einsum("bnm,bm->bn", coef, inside - x) + rng.normal(scale=2.0, size=(B, n)) * width
    e_lower, e_upper = mid - width, mid + width
    feature_weight = rng.uniform(0.5, 2.0, size=m)
    f32 = lambda a: np.asarray(a, np.float32)
    problems = LeafProblem(f32(x), f32(lower), f32(upper), f32(coef), f32(e0), f32(e_lower), f32(e_upper),
                           np.ones(B, bool))
    wts = Weights(f32(feature_weight), np.ones(n, np.float32), np.full(m, 1e-6, np.float32), np.float32(0.0),
                  np.float32(0.0))
    x_new, cost = (np.asarray(a, np.float64) for a in jax.jit(jax.vmap(lambda p: solve_band_lp(p, wts)))(problems))
    infeasible = 0
    for b in range(B):
        # Exact in float64 from the float32 data: d = up - down, cost w (up + down).
        xb, lo, hi, c, e, el, eu = (np.asarray(a[b], np.float32).astype(np.float64)
                                    for a in (x, lower, upper, coef, e0, e_lower, e_upper))
        w = feature_weight.astype(np.float32).astype(np.float64)
        ref = linprog(np.r_[w, w], A_ub=np.block([[c, -c], [-c, c], [np.eye(m), -np.eye(m)], [-np.eye(m), np.eye(m)]]),
                      b_ub=np.r_[eu - e, e - el, hi - xb, xb - lo], bounds=(0, None), method="highs")
        if ref.status == 2:
            infeasible += 1
            assert not np.isfinite(cost[b]), b
            continue
        assert ref.status == 0, ref.message
        assert abs(cost[b] - ref.fun) <= 1e-5 * (1 + ref.fun), (b, cost[b], ref.fun)
        assert np.all(x_new[b] >= lo - 1e-6) and np.all(x_new[b] <= hi + 1e-6), b
        e_new = e + c @ (x_new[b] - xb)
        assert np.all(e_new >= el - 1e-4) and np.all(e_new <= eu + 1e-4), (b, e_new, el, eu)
    assert 0 < infeasible < B // 2, infeasible
    # All 400 at once (lanes last; past BAND_LP_FIRST_PIVOTS pivots the lanes still running
    # go on in chunks): the same bits as one lane at a time.
    from lmtcfe_jax import minimal_change
    assert B >= minimal_change.BAND_LP_COMPACTED_LANES
    for first_pivots in (2, minimal_change.BAND_LP_FIRST_PIVOTS):   # 2: most lanes go on
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(minimal_change, "BAND_LP_FIRST_PIVOTS", first_pivots)
            together = jax.jit(lambda p: minimal_change.solve_band_lps(p, wts))(problems)
        np.testing.assert_array_equal(np.asarray(together[0], np.float64), x_new)
        np.testing.assert_array_equal(np.asarray(together[1], np.float64), cost)


def test_data_support_keeps_counterfactuals_where_the_leaf_was_fitted():
    tree = _tree(3, 1, 16, 5)
    assert int(np.min(tree.support_count)) >= 0   # fitted here: the support is recorded
    rng = np.random.default_rng(5)
    states = rng.uniform(tree.data_lower, tree.data_upper, (64, 3)).astype(np.float32)
    delta = 0.3 * np.asarray(tree.output_scale)
    leaf_only = explain(tree, states, mode="change", min_change=delta)
    data = explain(tree, states, mode="change", min_change=delta, support="data")
    ok = np.asarray(data.status) == Status.OK
    assert np.all(np.asarray(data.in_support[:, 0])[ok])
    # a smaller region: never nearer than over the whole leaf boxes
    both = ok & (np.asarray(leaf_only.status) == Status.OK)
    assert np.all(np.asarray(data.objective[both, 0]) >= np.asarray(leaf_only.objective[both, 0]) - 1e-6)
    x_cf, leaf = np.asarray(data.x_cf[ok, 0]), np.asarray(data.leaf[ok, 0])
    assert np.all(x_cf >= np.asarray(tree.support_lower)[leaf] - 1e-6)
    assert np.all(x_cf <= np.asarray(tree.support_upper)[leaf] + 1e-6)
    # min_support above every leaf's count: nothing is a candidate
    none = explain(tree, states, mode="change", min_change=delta, support="data", min_support=10 ** 6)
    assert np.all(np.asarray(none.status) != Status.OK)


def test_change_mode_with_a_black_box_reports_what_the_black_box_does():
    f = make_function(3, 2, 7)
    tree = fit_tree(f, 3, 24, num_samples=3000, seed=7)
    states = np.random.default_rng(7).uniform(tree.data_lower, tree.data_upper, (50, 3)).astype(np.float32)
    delta = 0.2 * np.asarray(tree.output_scale)
    result = explain(tree, states, mode="change", min_change=delta, black_box=f, correction_rounds=3)
    ok = np.asarray(result.valid[:, 0])
    y_ref = np.asarray(f(states))
    y_cf = np.asarray(f(np.nan_to_num(np.asarray(result.x_cf[:, 0]))))
    margin = np.max(np.maximum(np.abs(y_cf - y_ref) - delta, -np.inf) / np.asarray(tree.output_scale), axis=1)
    np.testing.assert_allclose(np.asarray(result.margin_black_box[ok, 0]), margin[ok], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(result.change_met[:, 0]), ok & (margin >= 0))
    assert np.mean(np.asarray(result.change_met[ok, 0])) > 0.8


def test_target_rounds_in_change_mode_confirm_the_change_with_the_black_box():
    """Trust-region rounds take the counterfactuals the black box does not confirm out of
    their leaf until it shows the change; each confirmed point really shows it, and a
    state's result is the same alone as in its batch."""
    f = make_function(3, 2, 7)
    tree = fit_tree(f, 3, 4, num_samples=3000, seed=7)   # coarse: often wrong about the change
    states = np.random.default_rng(8).uniform(tree.data_lower, tree.data_upper, (64, 3)).astype(np.float32)
    delta = 0.3 * np.asarray(tree.output_scale)
    kwargs = dict(mode="change", min_change=delta, black_box=f, correction_rounds=0)
    before = explain(tree, states, **kwargs)
    after = explain(tree, states, target_rounds=6, **kwargs)
    ok = np.asarray(after.valid[:, 0])
    met_before = np.asarray(before.change_met[:, 0]).sum()
    met = np.asarray(after.change_met[:, 0])
    assert met.sum() > met_before and met.sum() >= 0.95 * ok.sum()
    y_cf = np.asarray(f(np.nan_to_num(np.asarray(after.x_cf[:, 0]))))
    moved = np.abs(y_cf - np.asarray(f(states)))
    assert np.all(np.any(moved[met] >= delta * (1 - 1e-5), axis=1))
    # points that left their leaf report the leaf they lie in
    np.testing.assert_array_equal(np.asarray(after.leaf[ok, 0]),
                                  np.asarray(tree.apply(np.asarray(after.x_cf[ok, 0]))))
    alone = explain(tree, states[5:6], target_rounds=6, **kwargs)
    np.testing.assert_allclose(np.asarray(alone.x_cf), np.asarray(after.x_cf[5:6]), rtol=1e-6, atol=1e-6)


def test_change_direction_and_outputs_are_respected():
    tree = _tree(3, 2, 16, 9)
    states = np.random.default_rng(9).uniform(tree.data_lower, tree.data_upper, (40, 3)).astype(np.float32)
    y = np.asarray(tree.predict(states))
    delta = 0.2 * np.asarray(tree.output_scale)
    result = explain(tree, states, mode="change", min_change=delta, change_outputs=[1], change_direction="down")
    ok = np.asarray(result.status) == Status.OK
    drop = y[ok, 1] - np.asarray(result.y_cf_tree[ok, 0, 1])
    assert np.all(drop >= delta[1] * (1 - 1e-5))
    np.testing.assert_array_equal(np.asarray(result.margin_output[ok, 0]), 1)


@pytest.mark.parametrize("kwargs, message", [
    (dict(mode="change"), "min_change"),
    (dict(mode="change", min_change=-1.0), "positive"),
    (dict(mode="change", min_change=1.0, change_direction="sideways"), "change_direction"),
    (dict(mode="change", min_change=1.0, change_outputs=[5]), "change_outputs"),
    (dict(mode="contrast", min_change=1.0), "change mode"),
    (dict(mode="contrast", target_band=True), "target_band"),
    (dict(mode="change", min_change=1.0, support="box"), "support"),
    (dict(mode="change", min_change=1.0, support_margin=-1.0), "support_margin"),
])
def test_bad_change_settings_are_named(kwargs, message):
    tree = _tree(2, 1, 8, 0)
    with pytest.raises((ValueError, TypeError), match=message):
        explain(tree, np.zeros((2, 2), np.float32), **kwargs)


def test_nearest_leaves_first_equal_every_leaf(monkeypatch):
    """The nearest-first search of the closed-form modes (m >= 5) gives the same bits as
    every leaf's optimum, in change mode and for the hard band: with the unsettled states
    gathered (16 nearest leaves, some settled) and with every leaf for all (2 nearest)."""
    assert branch_and_bound.NEAREST_FIRST_FEATURES <= 6
    states = np.random.default_rng(12).uniform(-1, 1, (150, 6)).astype(np.float32)
    change_tree, band_tree = _tree(6, 3, 60, 12), _tree(6, 1, 60, 13)
    runs = {
        "change": (change_tree, dict(mode="change", min_change=0.3 * np.asarray(change_tree.output_scale),
                                     change_direction="up", solver=SolverOptions(native=False))),   # the pure-JAX search's
        "band": (band_tree, dict(mode="target", target_band=True, target=np.asarray(band_tree.predict(states[::-1])),
                                 target_tolerance=0.2, solver=SolverOptions(native=False))),
    }
    for name, (t, kwargs) in runs.items():
        results = {}
        for nearest, mostly_settled in ((10**6, 0.5), (16, 0.0), (2, 1.01)):
            monkeypatch.setattr(branch_and_bound, "NEAREST_LEAVES", nearest)
            monkeypatch.setattr(branch_and_bound, "MOSTLY_SETTLED", mostly_settled)
            jax.clear_caches()   # the constants are read when explain() is traced
            results[nearest] = explain(t, states, support="data", state_chunk=64, **kwargs)
        assert np.mean(np.asarray(results[16].status) == Status.OK) > 0.5, name
        for nearest in (16, 2):
            for field in ("x_cf", "objective", "leaf", "status"):
                np.testing.assert_array_equal(np.asarray(getattr(results[nearest], field)),
                                              np.asarray(getattr(results[10**6], field)), err_msg=(name, field))
    jax.clear_caches()


def test_nearest_leaves_first_with_immutables_and_more_explanations_than_nearest_leaves(monkeypatch):
    """The nearest-first search takes at least k leaves (k above NEAREST_LEAVES) and its
    bounds hold with immutable features: the same bits as every leaf's optima."""
    states = np.random.default_rng(14).uniform(-1, 1, (100, 6)).astype(np.float32)
    t = _tree(6, 2, 60, 14)
    kwargs = dict(mode="change", min_change=0.3 * np.asarray(t.output_scale), immutable=[1, 4], num_explanations=3,
                  solver=SolverOptions(native=False))   # the pure-JAX search's
    results = {}
    for nearest in (10**6, 2):
        monkeypatch.setattr(branch_and_bound, "NEAREST_LEAVES", nearest)
        jax.clear_caches()   # the constants are read when explain() is traced
        results[nearest] = explain(t, states, support="data", state_chunk=64, **kwargs)
    assert np.mean(np.asarray(results[2].valid[:, 2])) > 0.5
    np.testing.assert_array_equal(np.asarray(results[2].x_cf)[..., [1, 4]],
                                  np.where(np.asarray(results[2].valid)[..., None], states[:, None, [1, 4]], np.nan))
    for field in ("x_cf", "objective", "leaf", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(results[2], field)), np.asarray(getattr(results[10**6], field)),
                                      err_msg=field)
    jax.clear_caches()


def test_change_mode_results_do_not_depend_on_the_batch():
    tree = _tree(3, 2, 16, 11)
    states = np.random.default_rng(11).uniform(tree.data_lower, tree.data_upper, (70, 3)).astype(np.float32)
    delta = 0.25 * np.asarray(tree.output_scale)
    whole = explain(tree, states, mode="change", min_change=delta, support="data", state_chunk=32)
    reversed_ = explain(tree, states[::-1], mode="change", min_change=delta, support="data", state_chunk=32)
    for name in ("x_cf", "objective", "leaf", "status", "margin_tree"):
        a, b = np.asarray(getattr(whole, name)), np.asarray(getattr(reversed_, name))[::-1]
        np.testing.assert_array_equal(a, b)   # rows are computed independently: the same bits
    assert isinstance(tree, FlatTree)


def test_target_rounds_leave_the_other_states_of_their_chunk_alone():
    """A state that meets its target keeps its explanation whatever the states before it
    in the batch (they once made it filler of their target rounds' last chunk)."""
    f = make_function(3, 1, 3)
    tree = fit_tree(f, 3, 24, num_samples=3000, seed=3)
    rng = np.random.default_rng(3)
    states = rng.uniform(tree.data_lower, tree.data_upper, (41, 3)).astype(np.float32)
    y = np.asarray(f(states))
    target = np.concatenate([np.full((40, 1), 1e3, np.float32), y[40:] + 0.02 * np.asarray(tree.output_scale)])   # the state itself meets it
    kwargs = dict(mode="target", black_box=f, correction_rounds=1, target_rounds=2)
    alone = explain(tree, states[40:], target=target[40:], **kwargs)
    after = explain(tree, states, target=target, **kwargs)
    for name in ("x_cf", "leaf", "status", "target_met"):
        np.testing.assert_array_equal(np.asarray(getattr(after, name))[40:], np.asarray(getattr(alone, name)))


@pytest.mark.parametrize("case", ["change", "change_immutable", "band_output_bounds"])
def test_nearest_first_bound_never_exceeds_a_leafs_optimum(case):
    """The nearest-first order's bound (box distance plus the shortfall at the box's
    nearest point at the leaf's lowest price) is a lower bound on every leaf's exact
    optimum, +inf only where the optimum is, and tight enough that each state's 4 nearest
    leaves by it mostly hold its best leaf."""
    from lmtcfe_jax.problem import Weights, feasible_box_offsets, input_boxes, within_support
    n = 1 if case == "band_output_bounds" else 3
    tree = _tree(8, n, 120, 21)
    states = np.random.default_rng(21).uniform(-1, 1, (300, 8)).astype(np.float32)
    kwargs = dict(mode="change", min_change=0.3 * np.asarray(tree.output_scale))
    if case == "change_immutable":
        kwargs["immutable"] = [2, 5]
    if case == "band_output_bounds":
        y = np.asarray(tree.predict(states[::-1]))[:, 0]
        kwargs = dict(mode="target", target_band=True, target=y[:, None], target_tolerance=0.3,
                      output_bounds=(np.quantile(y, 0.2), np.inf))
    (tree, x, target, cons, feature_scale, output_scale, weights, sparsity), options = _checked(
        tree, states, support="data", **kwargs)
    wts = Weights.of_scales(feature_scale, output_scale, weights, sparsity)
    tree = within_support(tree, options.support_margin * feature_scale, options.min_support)
    x = jnp.asarray(x)
    r = tree.predict(x) if options.mode == "change" else jnp.asarray(target)
    bound = np.asarray(branch_and_bound._reach_costs(tree, x, r, *input_boxes(tree, cons), cons, wts, options))
    d_lower, d_upper, feasible = feasible_box_offsets(tree, x, cons)
    optima = np.asarray(branch_and_bound._leaf_optima(x, r, d_lower, d_upper, tree.coef, tree.intercept, feasible,
                                                      cons, wts, options))
    assert np.isfinite(optima).mean() > 0.2
    assert np.all(np.isfinite(bound) | ~np.isfinite(optima))
    assert np.all(bound <= optima)
    near = np.clip(0.0, np.asarray(d_lower), np.asarray(d_upper))
    distance = np.where(np.asarray(feasible), np.einsum("j,jsl->sl", np.asarray(wts.feature), np.abs(near)), np.inf)
    solvable = np.isfinite(optima.min(axis=1))
    best = np.argmin(optima, axis=1)
    held = lambda order: np.mean(np.any(np.argsort(order, axis=1, kind="stable")[solvable, :4] == best[solvable, None],
                                        axis=1))
    assert held(bound) >= max(0.75, min(held(distance) + 0.1, 1.0))



def test_a_step_with_few_open_pairs_solves_them_in_few_lanes(monkeypatch):
    """A branch-and-bound step whose open pairs fit in 1/FEW_SLOTS_SHARE of its slots
    solves only that many lanes: the same explanations, bit for bit, as every slot solved
    (a batch large enough to have such steps, the band in one piece)."""
    tree = _tree(4, 3, 40, 23)
    states = np.random.default_rng(23).uniform(-1, 1, (1200, 4)).astype(np.float32)
    band = dict(mode="target", target_band=True, target=np.asarray(tree.predict(states[:1]))[0] + 0.2,
                support="data", solver=SolverOptions(native=False))   # the pure-JAX search's steps
    options = _checked(tree, states, **band)[1]
    assert options.state_chunk * options.leaf_chunk // branch_and_bound.FEW_SLOTS_SHARE >= \
        branch_and_bound.FEW_LANES_MIN
    few = explain(tree, states, **band)
    monkeypatch.setattr(branch_and_bound, "FEW_LANES_MIN", 10 ** 9)
    jax.clear_caches()   # compiled again, with the constant
    every = explain(tree, states, **band)
    jax.clear_caches()
    assert np.asarray(few.status).tolist() == np.asarray(every.status).tolist()
    assert np.mean(np.asarray(few.valid)) > 0.5
    for name in ("x_cf", "objective", "leaf"):
        np.testing.assert_array_equal(np.asarray(getattr(few, name)), np.asarray(getattr(every, name)))

def _checked(tree, states, **kwargs):
    """explain()'s checked inputs and options for these arguments (its defaults elsewhere)."""
    import inspect

    from lmtcfe_jax.validation import checked_inputs
    defaults = {k: v.default for k, v in inspect.signature(explain).parameters.items()
                if v.default is not inspect.Parameter.empty}
    defaults.update(kwargs)
    defaults.pop("devices", None)
    return checked_inputs(tree, states, **defaults)


def test_the_band_without_l0_explains_its_states_in_one_piece():
    """state_chunk="auto": the hard band without L0 runs unlooped (XLA ran it 1.3-1.8x
    slower in the chunk loop), as the exact-bound modes do; with L0 it keeps its chunks."""
    from lmtcfe_jax.options import UNLOOPED_STATES, auto_state_chunk
    tree = _tree(4, 2, 30, 22)
    states = np.random.default_rng(22).uniform(-1, 1, (3000, 4)).astype(np.float32)
    band = dict(mode="target", target_band=True, target=np.asarray(tree.predict(states[:1]))[0])
    assert _checked(tree, states, **band)[1].state_chunk == min(3000, UNLOOPED_STATES)
    assert _checked(tree, states, sparsity=0.1, **band)[1].state_chunk == auto_state_chunk(tree.num_leaves, 4)
    assert _checked(tree, states, mode="target", target=band["target"])[1].state_chunk == auto_state_chunk(
        tree.num_leaves, 4)


@pytest.mark.parametrize("m", [1, 3, 8])
def test_knapsack_costs_equal_the_cost_of_the_knapsacks_moves(m):
    """knapsack_costs (prices sorted by a network of min/max pairs) equals D of the moves
    interval_move makes (the m² price comparisons), infeasible where they are, on boxes
    open on a side, zero coefficients and weights, one-sided and empty intervals."""
    from lmtcfe_jax.minimal_change import interval_move, knapsack_costs
    from lmtcfe_jax.problem import Weights
    rng = np.random.default_rng(m)
    B = 4000
    d_lower = rng.uniform(-2, 1, (B, m)).astype(np.float32)
    d_upper = d_lower + rng.uniform(0, 2, (B, m)).astype(np.float32)
    d_upper[: B // 10] = np.inf
    coef = rng.normal(size=(B, m)).astype(np.float32)
    coef[rng.uniform(size=(B, m)) < 0.2] = 0.0
    e0, lo = rng.normal(size=B).astype(np.float32), rng.normal(size=B).astype(np.float32)
    hi = lo + rng.uniform(-0.2, 3, B).astype(np.float32)
    hi[B // 10: B // 5], lo[B // 5: 3 * B // 10] = np.inf, -np.inf
    weight = rng.uniform(0.1, 2, m).astype(np.float32)
    if m > 1:
        weight[0] = 0.0
    wts = Weights(feature=jnp.asarray(weight), output=jnp.ones(1), change_tol=jnp.full(m, 1e-6), quadratic=0.0,
                  sparsity=0.0)
    costs = np.asarray(knapsack_costs(d_lower.T, d_upper.T, coef.T, e0, lo, hi, jnp.asarray(weight)))
    _, moved = jax.vmap(lambda a, b, c, e, l, h: interval_move(a, b, c, e, l, h, wts, False))(
        d_lower, d_upper, coef, e0, lo, hi)
    moved = np.asarray(moved)
    assert np.array_equal(np.isfinite(costs), np.isfinite(moved))
    assert 0.2 < np.isfinite(costs).mean() < 1.0
    np.testing.assert_allclose(costs[np.isfinite(costs)], moved[np.isfinite(moved)], rtol=1e-5, atol=1e-6)


def test_the_sorting_network_sorts_every_order():
    """Batcher's network for m items sorts every 0-1 sequence (so, every sequence)."""
    import itertools

    from lmtcfe_jax.compilation import sorting_network
    for m in range(1, 11):
        for bits in itertools.product([0, 1], repeat=m):
            values = list(bits)
            for a, b in sorting_network(m):
                values[a], values[b] = min(values[a], values[b]), max(values[a], values[b])
            assert values == sorted(bits), m
