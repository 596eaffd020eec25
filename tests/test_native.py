"""The native kernel of the search (lmtcfe_jax.native) against the pure-JAX search it
replaces on the CPU: built and used where it applies, the same optima (target mode's J
never above the pure-JAX search's, which the exactness tests hold to float64 references;
the hard band's and minimal change's D equal to it), the same statuses, and a state's
result independent of its batch and of the threads."""

from __future__ import annotations

import inspect

import jax
import numpy as np
import pytest

from lmtcfe_jax import explain, native, policies
from lmtcfe_jax.solve import SolverOptions
from lmtcfe_jax.validation import checked_inputs

from conftest import random_states, random_tree

PURE_JAX = SolverOptions(native=False)


def _docking_problem(count, seed=0):
    tree, _ = policies.load_surrogate("docking")
    states = random_states(tree, count, seed)
    rng = np.random.default_rng(seed)
    y = np.asarray(tree.predict(states))
    target = (y + rng.normal(size=y.shape) * np.asarray(tree.output_scale)).astype(np.float32)
    return tree, states, target


def test_the_kernel_is_built_and_runs_the_searches_it_applies_to():
    assert native.available(), "lmtcfe_jax._native was not built: `pip install -e .` needs a C compiler"
    tree = random_tree(0, m=3, n=2, num_leaves=16)[0]
    states = random_states(tree, 4, 1)
    for kwargs, used in [(dict(mode="target", target=np.zeros(2)), True),
                         (dict(mode="target", target=np.zeros(2), solver=PURE_JAX), False),
                         (dict(mode="target", target=np.zeros(2), sparsity=0.1), False),
                         (dict(mode="target", target=np.zeros(2), candidates=4), False),
                         (dict(mode="target", target=np.zeros(2), output_bounds=(-1.0, 1.0)), False),
                         (dict(mode="target", target=np.zeros(2), target_band=True), True),
                         (dict(mode="target", target=np.zeros(2), target_band=True, output_bounds=(-1.0, 1.0)), True),
                         (dict(mode="target", target=np.zeros(2), target_band=True, sparsity=0.1), False),
                         (dict(mode="change", min_change=0.5), True),
                         (dict(mode="change", min_change=0.5, support="data", change_direction="up"), True),
                         (dict(mode="change", min_change=0.5, sparsity=0.1), False),
                         (dict(mode="change", min_change=0.5, candidates=4), False),
                         (dict(mode="contrast"), False)]:
        _, options = checked_inputs(tree, states, **{**_defaults(), **kwargs})
        assert native.applies(options, tree) == used, kwargs


def _defaults():
    """explain()'s defaults of the arguments checked_inputs takes."""
    accepted = inspect.signature(checked_inputs).parameters
    return {k: p.default for k, p in inspect.signature(explain).parameters.items()
            if k in accepted and p.default is not inspect.Parameter.empty}


@pytest.mark.parametrize("beta, immutable, k", [(10.0, None, 1), (1.0, [2, 5], 3)])
def test_the_kernel_finds_the_pure_jax_searchs_optimum_on_the_docking_tree(beta, immutable, k):
    tree, states, target = _docking_problem(512)
    kwargs = dict(mode="target", target=target, beta=beta, immutable=immutable, num_explanations=k)
    fast, reference = explain(tree, states, **kwargs), explain(tree, states, solver=PURE_JAX, **kwargs)
    np.testing.assert_array_equal(np.asarray(fast.status), np.asarray(reference.status))
    j_fast, j_ref = _objective64(tree, states, target, fast, beta), _objective64(tree, states, target, reference, beta)
    finite = np.isfinite(j_ref)
    np.testing.assert_array_equal(np.isfinite(j_fast), finite)
    # float64 leaf solves: never above the float32 search's J (in float64) beyond its
    # rounding, and equal to it almost everywhere; the reported J is J at x_cf.
    assert np.all(j_fast[finite] <= j_ref[finite] + 1e-6 * (1 + np.abs(j_ref[finite])))
    assert np.mean(np.abs(j_fast - j_ref)[finite] <= 1e-5 * (1 + np.abs(j_ref[finite]))) >= 0.99
    np.testing.assert_allclose(np.asarray(fast.objective)[finite], j_fast[finite], rtol=1e-6)
    x_cf, leaf = np.asarray(fast.x_cf), np.asarray(fast.leaf)
    valid = np.asarray(fast.valid)
    np.testing.assert_array_equal(np.asarray(tree.apply(x_cf[valid])), leaf[valid])
    if immutable is not None:
        np.testing.assert_array_equal(x_cf[valid][:, immutable],
                                      np.broadcast_to(states[:, None], x_cf.shape)[valid][:, immutable])
    if k > 1:   # best first, in distinct leaves
        assert np.all(np.diff(np.where(np.isfinite(j_fast), j_fast, np.inf), axis=1) >= 0)
        assert all(len(set(row[row >= 0])) == (row >= 0).sum() for row in leaf)


@pytest.mark.parametrize("immutable, k, bounded", [(None, 1, False), ([2, 5], 3, True)])
def test_the_kernels_band_finds_the_pure_jax_searchs_optimum_on_the_docking_tree(immutable, k, bounded):
    """The hard band (within output bounds where given): the same statuses, D equal to
    the pure-JAX search's to its float32 rounding, x' in its leaf, within the band, with
    the immutables unchanged; k best in distinct leaves, best first."""
    tree, states, target = _docking_problem(512, seed=7)
    kwargs = dict(mode="target", target=target, target_band=True, target_tolerance=0.2, immutable=immutable,
                  num_explanations=k)
    if bounded:   # the first output (the bow thruster's force) above its 20th percentile
        y = np.asarray(tree.predict(states))
        kwargs["output_bounds"] = (np.where(np.arange(y.shape[1]) == 0, np.quantile(y[:, 0], 0.2), -np.inf), np.inf)
    fast, reference = explain(tree, states, **kwargs), explain(tree, states, solver=PURE_JAX, **kwargs)
    _assert_same_distances(fast, reference)   # the kernel's LP in float64, the pure-JAX one in float32
    x_cf, leaf, valid = np.asarray(fast.x_cf), np.asarray(fast.leaf), np.asarray(fast.valid)
    assert valid[:, 0].mean() > 0.15
    np.testing.assert_array_equal(np.asarray(tree.apply(x_cf[valid])), leaf[valid])
    assert np.all(np.asarray(fast.margin_tree)[valid] >= -1e-5)
    if immutable is not None:
        np.testing.assert_array_equal(x_cf[valid][:, immutable],
                                      np.broadcast_to(states[:, None], x_cf.shape)[valid][:, immutable])
    if k > 1:
        d = np.asarray(fast.objective, np.float64)
        assert np.all(np.diff(np.where(np.isfinite(d), d, 1e30), axis=1) >= 0)   # (empty slots last)
        assert all(len(set(row[row >= 0])) == (row >= 0).sum() for row in leaf)


@pytest.mark.parametrize("kwargs", [dict(support="data"),
                                    dict(immutable=[2, 5], num_explanations=3, change_outputs=[0, 2],
                                         change_direction=["up", "either", "down", "either", "either"])])
def test_the_kernels_minimal_change_finds_the_pure_jax_searchs_optimum_on_the_docking_tree(kwargs):
    """Minimal change: the same statuses and leaves, D equal to the pure-JAX search's to
    its float32 rounding, the asked change met under the tree in the asked outputs and
    directions, x' in its leaf, the immutables unchanged; k best in distinct leaves."""
    tree, states, _ = _docking_problem(512, seed=11)
    args = dict(mode="change", min_change=0.3 * np.asarray(tree.output_scale), **kwargs)
    fast, reference = explain(tree, states, **args), explain(tree, states, solver=PURE_JAX, **args)
    _assert_same_distances(fast, reference)
    x_cf, leaf, valid = np.asarray(fast.x_cf), np.asarray(fast.leaf), np.asarray(fast.valid)
    assert valid[:, 0].mean() > 0.9
    np.testing.assert_array_equal(np.asarray(tree.apply(x_cf[valid])), leaf[valid])
    assert np.all(np.asarray(fast.margin_tree)[valid] >= -1e-5)
    change = np.asarray(fast.y_cf_tree) - np.asarray(fast.reference_output)[:, None]
    if "change_outputs" in kwargs:   # output 0 up, output 2 down
        output = np.asarray(fast.margin_output)[valid]
        assert set(np.unique(output)) <= {0, 2}
        assert np.all(change[valid][output == 0, 0] > 0) and np.all(change[valid][output == 2, 2] < 0)
        immutable = kwargs["immutable"]
        np.testing.assert_array_equal(x_cf[valid][:, immutable],
                                      np.broadcast_to(states[:, None], x_cf.shape)[valid][:, immutable])
        d = np.asarray(fast.objective, np.float64)
        assert np.all(np.diff(np.where(np.isfinite(d), d, 1e30), axis=1) >= 0)
        assert all(len(set(row[row >= 0])) == (row >= 0).sum() for row in leaf)
    else:
        assert np.mean(np.asarray(fast.in_support)[valid]) == 1.0


def test_the_kernels_minimal_change_within_an_output_bound_on_the_pendulum_tree():
    """One output, its change asked within an output bound: the same optima as the pure-JAX
    search, and the bound held."""
    tree, _ = policies.load_surrogate("pendulum")
    states = random_states(tree, 512, 13)
    bound = float(np.quantile(np.asarray(tree.predict(states))[:, 0], 0.3))
    args = dict(mode="change", min_change=0.5, output_bounds=(bound, np.inf), support="data")
    fast, reference = explain(tree, states, **args), explain(tree, states, solver=PURE_JAX, **args)
    _assert_same_distances(fast, reference)
    valid = np.asarray(fast.valid)
    assert valid.mean() > 0.5
    assert np.all(np.asarray(fast.y_cf_tree)[valid] >= bound - 1e-5 * float(tree.output_scale[0]))


def _assert_same_distances(fast, reference):
    """The same statuses and explained slots; D (float64 solves) never above the pure-JAX
    search's (float32) beyond its rounding, and equal to it almost everywhere."""
    np.testing.assert_array_equal(np.asarray(fast.status), np.asarray(reference.status))
    d_fast, d_ref = np.asarray(fast.objective, np.float64), np.asarray(reference.objective, np.float64)
    finite = np.isfinite(d_ref)
    np.testing.assert_array_equal(np.isfinite(d_fast), finite)
    assert np.all(d_fast[finite] <= d_ref[finite] * (1 + 1e-5) + 1e-7)
    assert np.mean(np.abs(d_fast[finite] - d_ref[finite]) <= 1e-5 * d_ref[finite] + 1e-7) >= 0.98


def _objective64(tree, states, target, result, beta):
    """J of each explanation at its x_cf in its leaf, in float64: (B, k), +inf in empty slots."""
    x_cf, leaf = np.asarray(result.x_cf, np.float64), np.maximum(np.asarray(result.leaf), 0)
    coef, intercept = np.asarray(tree.coef, np.float64)[leaf], np.asarray(tree.intercept, np.float64)[leaf]
    e = np.einsum("bknm,bkm->bkn", coef, x_cf) + intercept - np.asarray(target, np.float64)[:, None]
    w, v = 1 / np.asarray(tree.feature_scale, np.float64), 1 / np.asarray(tree.output_scale, np.float64) ** 2
    j = np.sum(w * np.abs(x_cf - np.asarray(states, np.float64)[:, None]), axis=-1) + beta * np.sum(v * e * e, axis=-1)
    return np.where(np.asarray(result.valid), j, np.inf)


def test_a_states_result_depends_on_nothing_but_the_state():
    tree, states, target = _docking_problem(600, seed=3)
    whole = explain(tree, states, mode="target", target=target)
    part = explain(tree, states[100:137], mode="target", target=target[100:137])
    for field in ("x_cf", "objective", "leaf", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(part, field)), np.asarray(getattr(whole, field))[100:137])
    again = jax.jit(lambda s, t: explain(tree, s, mode="target", target=t))(states, target)
    np.testing.assert_array_equal(np.asarray(again.x_cf), np.asarray(whole.x_cf))


def test_bounds_computed_twice_change_nothing_but_the_time():
    """breakdown.py's timing of the search's own bounds (the search with each computed
    twice) runs the same search: the same results and counts."""
    from lmtcfe_jax.problem import Constraints, Weights

    tree, states, target = _docking_problem(64, seed=9)
    m, n = states.shape[1], target.shape[1]
    cons = Constraints(np.full(m, -np.inf, np.float32), np.full(m, np.inf, np.float32), np.full(n, -np.inf, np.float32),
                       np.full(n, np.inf, np.float32), np.zeros(m, bool))
    wts = Weights.of_scales(tree.feature_scale, tree.output_scale, np.float32(1.0), np.float32(0.0))
    once = native.target_search(tree, states, target, cons, wts, 2)
    twice = native.target_search(tree, states, target, cons, wts, 2, bounds_twice=True)
    for a, b in zip(once, twice):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_open_input_bounds_and_vmap():
    tree, states, target = _docking_problem(64, seed=5)
    m = states.shape[1]
    kwargs = dict(mode="target", target=target, input_bounds=(np.full(m, -np.inf), np.full(m, np.inf)))
    fast, reference = explain(tree, states, **kwargs), explain(tree, states, solver=PURE_JAX, **kwargs)
    j_fast, j_ref = (_objective64(tree, states, target, e, 1.0)[:, 0] for e in (fast, reference))
    assert np.all(np.isfinite(j_fast))
    assert np.all(j_fast <= j_ref + 1e-6 * (1 + np.abs(j_ref)))
    bounds = kwargs["input_bounds"]
    halves = jax.vmap(lambda s, t: explain(tree, s, mode="target", target=t, input_bounds=bounds).objective)(
        states.reshape(2, 32, m), target.reshape(2, 32, -1))
    np.testing.assert_array_equal(np.asarray(halves).reshape(64, -1), np.asarray(fast.objective))
