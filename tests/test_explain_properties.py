"""Property tests of explain() with hypothesis (derandomized, fixed shapes so that each
static configuration compiles once).

* every valid x_cf lies in its leaf (tree.apply) and inside the input bounds;
* immutable features are unchanged, bit for bit;
* output bounds hold: y_cf_tree in [lo - 1e-4 scale, hi + 1e-4 scale];
* the reported objective, y_cf_tree, valid/status are mutually consistent;
* the same input gives bit-identical output;
* a NaN/inf row gets Status.INVALID_INPUT and the other rows equal the result of
  explaining them without it;
* padding the tree changes nothing;
* a state's result does not depend on the other states of the batch or their order, in
  every mode, with correction and target rounds.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import reference as R
from conftest import explain_or_skip, random_tree

B = 8  # states per call: fixed so that jit compiles once per static configuration
M, N = 3, 2

PROPS = settings(derandomize=True, max_examples=12, deadline=None, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@functools.lru_cache(maxsize=None)
def _tree():
    return random_tree(42, m=M, n=N, num_leaves=16)[0]


def _box():
    t = _tree()
    return np.asarray(t.data_lower, np.float64), np.asarray(t.data_upper, np.float64)


@st.composite
def problems(draw, allow_output_bounds=True):
    """A batch of states and explain options on the fixed tree. Hypothesis draws the
    structure (mode, which constraints) and a seed; numpy draws the values from it, so
    every example has diverse states even when derandomized."""
    lo, hi = _box()
    span = hi - lo
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    margin = draw(st.sampled_from([0.0, 0.0, 0.1]))  # sometimes states outside the data box
    states = rng.uniform(lo - margin * span, hi + margin * span, (B, M)).astype(np.float32)
    mode = draw(st.sampled_from(["contrast", "target"]))
    kw = dict(mode=mode, sparsity=draw(st.sampled_from([0.02, 0.1])), num_explanations=2)
    if draw(st.booleans()):
        a, b = rng.uniform(0.0, 0.3, M), rng.uniform(0.7, 1.0, M)
        kw["input_bounds"] = ((lo + a * span).astype(np.float32), (lo + b * span).astype(np.float32))
    if draw(st.booleans()):
        kw["immutable"] = np.arange(M) == draw(st.integers(0, M - 1))
    y = np.asarray(_tree().predict(states), np.float64)
    scale = np.asarray(_tree().output_scale, np.float64)
    if mode == "target":
        kw["target"] = (y + rng.uniform(-1, 1, (B, N)) * scale).astype(np.float32)
    if allow_output_bounds and draw(st.booleans()):
        centre = np.median(y, axis=0)
        lo_o = centre - rng.uniform(0.05, 0.5, N) * scale
        hi_o = centre + rng.uniform(0.05, 0.5, N) * scale
        lo_o[draw(st.integers(0, N - 1))] = -np.inf   # one side open
        kw["output_bounds"] = (lo_o.astype(np.float32), hi_o.astype(np.float32))
    return states, kw


def _as_np(exp):
    out = {}
    for k in ("x_cf", "y_cf_tree", "leaf", "objective", "valid", "status", "y_cf_black_box"):
        v = getattr(exp, k)
        out[k] = None if v is None else np.asarray(v)
    return out


def _check_feasible(tree, states, kw, e):
    lm = explain_or_skip()
    valid = e["valid"]
    assert np.array_equal(valid, e["leaf"] >= 0), "valid must equal leaf >= 0"
    assert np.array_equal(e["status"] == lm.Status.OK, valid[:, 0]), (
        f"status OK iff a first explanation: status {e['status']}, valid {valid[:, 0]}")
    assert np.all(np.isinf(e["objective"][~valid])), "invalid slots must have objective +inf"
    b_idx, s_idx = np.nonzero(valid)
    x_cf = e["x_cf"][b_idx, s_idx]
    leaf = e["leaf"][b_idx, s_idx]
    assert np.all(np.isfinite(x_cf))
    applied = np.asarray(tree.apply(x_cf))
    assert np.array_equal(applied, leaf), (
        f"x_cf outside its leaf: {[(b, x.tolist(), l, a) for b, x, l, a in zip(b_idx, x_cf, leaf, applied) if l != a][:3]}")
    lo, hi = kw.get("input_bounds", (np.asarray(tree.data_lower), np.asarray(tree.data_upper)))
    out = (x_cf < lo) | (x_cf > hi)
    assert not out.any(), f"x_cf outside input bounds {lo}, {hi}: {x_cf[out.any(1)][:3]}"
    if "immutable" in kw:
        imm = kw["immutable"]
        moved = x_cf[:, imm] != states[b_idx][:, imm]
        assert not moved.any(), (
            f"immutable features {np.flatnonzero(imm)} changed: states {states[b_idx][moved.any(1)][:3]}, "
            f"x_cf {x_cf[moved.any(1)][:3]}")
    y = e["y_cf_tree"][b_idx, s_idx]
    np.testing.assert_allclose(y, np.asarray(tree.predict_leaf(x_cf, leaf)), rtol=1e-5, atol=1e-5)
    if "output_bounds" in kw:
        scale = np.asarray(tree.output_scale)
        olo, ohi = kw["output_bounds"]
        bad = (y < olo - 1e-4 * scale) | (y > ohi + 1e-4 * scale)
        assert not bad.any(), f"output bounds {olo}, {ohi} violated: y_cf_tree {y[bad.any(1)][:3]}"
    # objective is J(x_cf) (float64 recomputation)
    ref_kw = {k: kw[k] for k in ("input_bounds", "output_bounds", "immutable") if k in kw}
    prob = R.make_problem(tree, mode=kw["mode"], sparsity=kw["sparsity"], **ref_kw)
    r = (np.asarray(tree.predict(states), np.float64) if kw["mode"] == "contrast"
         else np.asarray(kw["target"], np.float64))
    J = R.objective(prob, states[b_idx].astype(np.float64), r[b_idx], x_cf.astype(np.float64), leaf)
    rep = e["objective"][b_idx, s_idx]
    np.testing.assert_allclose(rep, J, rtol=1e-4, atol=1e-4, err_msg="objective != J(x_cf)")
    if kw["mode"] == "contrast":
        assert np.all(rep < 0), f"contrast explanations must improve on x (J < 0): {rep[rep >= 0]}"
        changed = np.any(np.abs(x_cf - states[b_idx]) > 1e-6 * np.asarray(tree.feature_scale), axis=1)
        assert changed.all(), "a contrast explanation must change a feature"


@PROPS
@given(problems())
def test_valid_explanations_are_feasible_and_deterministic(problem):
    lm = explain_or_skip()
    states, kw = problem
    tree = _tree()
    e1 = _as_np(lm.explain(tree, states, **kw))
    _check_feasible(tree, states, kw, e1)
    e2 = _as_np(lm.explain(tree, states.copy(), **kw))
    for k, v in e1.items():
        if v is not None:
            assert np.array_equal(v, e2[k], equal_nan=True), f"{k} differs between identical calls"


@PROPS
@given(problems(allow_output_bounds=False), st.integers(0, B - 1),
       st.sampled_from([np.nan, np.inf, -np.inf]), st.integers(0, M - 1), st.booleans())
def test_invalid_row_is_isolated(problem, row, bad_value, col, in_target):
    lm = explain_or_skip()
    states, kw = problem
    tree = _tree()
    states = states.copy()
    kw = dict(kw)
    if in_target and kw["mode"] == "target":
        target = kw["target"].copy()
        target[row, col % N] = bad_value
        kw["target"] = target
    else:
        states[row, col] = bad_value
    e = _as_np(lm.explain(tree, states, **kw))
    assert e["status"][row] == lm.Status.INVALID_INPUT, f"status {e['status'][row]} for a non-finite row"
    assert not e["valid"][row].any() and np.all(e["leaf"][row] == -1)
    keep = np.arange(B) != row
    kw_alone = dict(kw)
    if kw["mode"] == "target":
        kw_alone["target"] = kw["target"][keep]
    alone = _as_np(lm.explain(tree, states[keep], **kw_alone))
    for k in ("leaf", "valid", "status"):
        assert np.array_equal(e[k][keep], alone[k]), f"{k} of the other rows changed: {e[k][keep]} vs {alone[k]}"
    for k in ("x_cf", "objective", "y_cf_tree"):
        np.testing.assert_allclose(e[k][keep], alone[k], rtol=1e-6, atol=1e-7, equal_nan=True,
                                   err_msg=f"{k} of the other rows changed")


def _black_box(x):
    # a smooth controller close to, but not equal to, any tree
    return jnp.stack([jnp.sin(x[:, 0]) + 0.5 * x[:, 1], x[:, 2] - 0.3 * x[:, 0] ** 2], axis=1)


@settings(PROPS, max_examples=8)
@given(problems(allow_output_bounds=False))
def test_black_box_outputs(problem):
    lm = explain_or_skip()
    states, kw = problem
    tree = _tree()
    exp = lm.explain(tree, states, black_box=_black_box, **kw)
    e = _as_np(exp)
    valid = e["valid"]
    assert e["y_cf_black_box"] is not None
    b_idx, s_idx = np.nonzero(valid)
    want = np.asarray(_black_box(jnp.asarray(e["x_cf"][b_idx, s_idx])))
    np.testing.assert_allclose(e["y_cf_black_box"][b_idx, s_idx], want, rtol=1e-5, atol=1e-5)
    assert np.all(np.isnan(e["y_cf_black_box"][~valid]))
    np.testing.assert_allclose(np.asarray(exp.reference_output), np.asarray(_black_box(jnp.asarray(states))),
                               rtol=1e-5, atol=1e-5)


@settings(PROPS, max_examples=6)
@given(problems())
def test_padding_changes_nothing(problem):
    lm = explain_or_skip()
    states, kw = problem
    tree = _tree()
    padded = _padded()
    e = _as_np(lm.explain(tree, states, **kw))
    p = _as_np(lm.explain(padded, states, **kw))
    for k in ("leaf", "valid", "status"):
        assert np.array_equal(e[k], p[k]), f"{k}: {e[k]} unpadded vs {p[k]} padded"
    for k in ("x_cf", "objective"):
        np.testing.assert_allclose(e[k], p[k], rtol=1e-5, atol=1e-6, equal_nan=True, err_msg=k)


@functools.lru_cache(maxsize=None)
def _padded():
    t = _tree()
    return t.pad(t.num_nodes + 9, t.num_leaves + 5, t.max_depth + 2)


def test_all_invalid_batch():
    lm = explain_or_skip()
    tree = _tree()
    states = np.full((B, M), np.nan, np.float32)
    e = _as_np(lm.explain(tree, states, mode="contrast", sparsity=0.1, num_explanations=2))
    assert np.all(e["status"] == lm.Status.INVALID_INPUT)
    assert not e["valid"].any()


def test_infeasible_immutable_state():
    """Immutable features outside every leaf's box within the input bounds: INFEASIBLE."""
    lm = explain_or_skip()
    tree = _tree()
    lo, hi = _box()
    states = np.tile(((lo + hi) / 2).astype(np.float32), (B, 1))
    bounds = (lo.astype(np.float32), hi.astype(np.float32))
    # feature 0 of the states is moved outside the input bounds and made immutable
    states[:, 0] = np.float32(hi[0] + 1.0)
    e = _as_np(lm.explain(tree, states, mode="target", target=np.zeros(N, np.float32),
                          input_bounds=bounds, immutable=[0], sparsity=0.1, num_explanations=2))
    assert np.all(e["status"] == lm.Status.INFEASIBLE), e["status"]
    assert not e["valid"].any()


_INDEPENDENCE_MODES = {
    "contrast": dict(mode="contrast", sparsity=0.02),
    "target": dict(mode="target", sparsity=0.02),
    "change": dict(mode="change", min_change=0.5),
    "target, correction and target rounds": dict(mode="target", black_box=_black_box, correction_rounds=1,
                                                 target_rounds=2),
    "change, correction and target rounds": dict(mode="change", min_change=0.5, black_box=_black_box,
                                                 correction_rounds=1, target_rounds=2),
}


@settings(PROPS, max_examples=5)
@given(st.sampled_from(sorted(_INDEPENDENCE_MODES)), st.integers(0, 2 ** 32 - 1), st.integers(0, B - 1))
def test_a_states_result_does_not_depend_on_the_batch(mode, seed, row):
    """A state's explanation is a function of the state, its target and the options: the
    same bits in a batch in either order (the same program: a chunk's rows are solved
    independently, padding and filler rows never write into real rows), and alone (a
    lone state is explained in a program of MIN_ROWS rows, with sums in a fixed order)."""
    lm = explain_or_skip()
    tree = _tree()
    lo, hi = _box()
    rng = np.random.default_rng(seed)
    states = rng.uniform(lo, hi, (B, M)).astype(np.float32)
    kw = dict(_INDEPENDENCE_MODES[mode])
    target = None
    if kw["mode"] == "target":
        scale = np.asarray(tree.output_scale, np.float64)
        target = (np.asarray(tree.predict(states)) + rng.uniform(-1, 1, (B, N)) * scale).astype(np.float32)
    order = np.arange(B)[::-1]
    batch = _as_np(lm.explain(tree, states, target=target, **kw))
    reversed_ = _as_np(lm.explain(tree, states[order], target=None if target is None else target[order], **kw))
    alone = _as_np(lm.explain(tree, states[row:row + 1], target=None if target is None else target[row:row + 1],
                              **kw))
    for k, v in batch.items():
        if v is None:
            continue
        np.testing.assert_array_equal(v, reversed_[k][order], err_msg=f"{mode}: {k} changes with the order")
        np.testing.assert_array_equal(v[row:row + 1], alone[k], err_msg=f"{mode}: {k} alone")


def test_a_docking_states_result_does_not_depend_on_its_place_in_the_batch():
    """On the shipped docking tree (m = 8, n = 5) the same 1,000 states in reverse order
    give the same bits. The branch and bound deals a state's leaves to solver lanes as the
    other states' open leaves fall, so this holds only because every lane is solved alike:
    on jax 0.12.1 with AVX-512, XLA left a solve batch's last 1-4 lanes to a loop epilogue
    with other multiply-adds (7 of 8,000 coordinates changed), until the solver's lanes were
    padded past it (batching.vmap_clear_of_epilogue)."""
    lm = explain_or_skip()
    from lmtcfe_jax import policies
    tree, _ = policies.load_surrogate("docking")
    lo, hi = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    rng = np.random.default_rng(0)
    states = rng.uniform(lo, hi, (1000, lo.size)).astype(np.float32)
    y = np.asarray(tree.predict(states))
    target = (y + rng.uniform(-1, 1, y.shape) * np.asarray(tree.output_scale)).astype(np.float32)
    order = np.arange(1000)[::-1]
    batch = _as_np(lm.explain(tree, states, mode="target", target=target))
    reversed_ = _as_np(lm.explain(tree, states[order], mode="target", target=target[order]))
    for k, v in batch.items():
        if v is not None:
            np.testing.assert_array_equal(v, reversed_[k][order], err_msg=f"{k} changes with the order")


@pytest.mark.parametrize("mode", ["change", "target"])
def test_a_docking_state_alone_equals_its_row_with_the_shipped_policy(mode):
    """The docking job's settings with the shipped policy as black box (correction and
    target rounds): a state explained alone gives its row's bits in a batch of 72. The
    network alone is not row-independent (a one-row product gives other last bits, as does
    a tanh in a vectorised loop's tail); explain calls it on whole blocks of MIN_ROWS rows."""
    lm = explain_or_skip()
    from lmtcfe_jax.apps.docking import DOCKING_DEFAULTS, prepare_docking
    job = prepare_docking({**DOCKING_DEFAULTS, "states": 72, "mode": mode})
    kw = dict(job.explain_kwargs)
    target = kw.pop("target", None)
    batch = _as_np(lm.explain(job.tree, job.states, target=target, **kw))
    for row in (0, 31, 71):
        alone = _as_np(lm.explain(job.tree, job.states[row:row + 1],
                                  target=None if target is None else target[row:row + 1], **kw))
        for k, v in batch.items():
            if v is not None:
                np.testing.assert_array_equal(v[row:row + 1], alone[k], err_msg=f"{mode}: {k} of row {row} alone")


def test_issue_18s_pendulum_state_keeps_its_explanation_after_unmeetable_targets():
    """Issue 18's case: a pendulum state (xy view) with target 0 N·m and the shipped policy
    (correction and target rounds) once got itself back (nothing changed, status OK,
    target met) when it came after 40 states whose 10 N·m target cannot be met: it sat as
    filler in their target rounds' chunk. Now it gets the bits it gets alone."""
    lm = explain_or_skip()
    from lmtcfe_jax import policies
    tree, _ = policies.load_surrogate("pendulum", "xy")
    x = np.array([[-0.7024719, 0.94525766, 5.54807]], np.float32)
    rng = np.random.default_rng(0)
    theta = rng.uniform(-np.pi, np.pi, 40)
    speed = rng.uniform(np.asarray(tree.data_lower)[2], np.asarray(tree.data_upper)[2], 40)
    states = np.concatenate([np.stack([np.cos(theta), np.sin(theta), speed], 1).astype(np.float32), x])
    target = np.concatenate([np.full((40, 1), 10.0, np.float32), np.zeros((1, 1), np.float32)])
    kw = dict(mode="target", black_box=policies.load("pendulum"), correction_rounds=2, target_rounds=2)
    alone, after = lm.explain(tree, x, target=target[40:], **kw), lm.explain(tree, states, target=target, **kw)
    fields = ("x_cf", "y_cf_tree", "y_cf_black_box", "leaf", "objective", "objective_black_box", "valid", "status",
              "changed", "target_met")
    alone, after = ({k: np.asarray(getattr(e, k)) for k in fields} for e in (alone, after))
    assert alone["status"][0] == lm.Status.OK and alone["changed"][0].any() and alone["target_met"][0, 0]
    assert not after["target_met"][:40].any()
    for k in fields:
        np.testing.assert_array_equal(after[k][40:], alone[k], err_msg=f"{k} changes after the other states")
