"""explain() at the edges of its inputs (issue 18, items 3 and 7): values that overflow
float32 are a named error before any work or, for one state's values, Status.OUT_OF_RANGE
for that state with the other states explained; invalid scales and bounds traced under
jax.jit flag every state INVALID_INPUT; numpy scalars, ``immutable=[]``, ``devices=[]``
and a black box returning a tuple."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax import Status, explain
from lmtcfe_jax.synthetic import fit_tree, make_function

M, N = 3, 2


@functools.lru_cache(maxsize=None)
def _setup():
    f = make_function(M, N, 0)
    tree = fit_tree(f, M, 12, num_samples=2000)
    states = np.random.default_rng(0).uniform(-0.9, 0.9, (6, M)).astype(np.float32)
    return f, tree, states


@pytest.mark.parametrize("kwargs, message", [
    (dict(alpha=1e39), r"alpha=1e\+39 is beyond float32's largest finite value 3.4e\+38"),
    (dict(mode="target", target=np.zeros(N), beta=np.float64(1e39)), r"beta=1e\+39 is beyond float32"),
    (dict(alpha=1e36), r"output_scale: the output term of J, alpha \* .* reaches .* beyond the 1e\+30 .*lower alpha"),
    (dict(output_scale=np.full(N, 1e-19)), r"output_scale: the output term of J, sum .* reaches 4.*e\+39"),
    (dict(feature_scale=np.full(M, 1e-38)), r"feature_scale: the distance term of J, sum .* beyond the 1e\+30 float32"),
    (dict(feature_scale=np.full(M, 1e39)), r"feature_scale: 1e\+39 is beyond float32's largest finite value"),
    (dict(input_bounds=(np.full(M, -1e39), np.ones(M))), r"input_bounds: -1e\+39 is beyond float32"),
    (dict(mode="change", min_change=1e39), r"min_change to be positive, finite and within float32"),
])
def test_problem_wide_values_beyond_float32_are_named_errors(kwargs, message):
    _, tree, states = _setup()
    with pytest.raises(ValueError, match=message):
        explain(tree, states, **kwargs)


def test_a_states_values_beyond_float32_give_it_out_of_range_and_leave_the_others():
    """A target of 1e20 (squared, 1e40 overflows float32), one beyond float32 itself, a
    state at 1e30: those states OUT_OF_RANGE (never INFEASIBLE), the others as alone."""
    f, tree, states = _setup()
    target = np.asarray(f(states), np.float64) + 0.1
    target[1] = 1e20
    target[2, 0] = -1e39
    batch = states.copy()
    batch[4] = 1e30
    e = explain(tree, batch, mode="target", target=target)
    status = np.asarray(e.status)
    assert status.tolist() == [Status.OK, Status.OUT_OF_RANGE, Status.OUT_OF_RANGE, Status.OK,
                               Status.OUT_OF_RANGE, Status.OK]
    assert not np.asarray(e.valid)[[1, 2, 4]].any()
    keep = [0, 3, 5]
    alone = explain(tree, states[keep], mode="target", target=target[keep].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(e.leaf)[keep], np.asarray(alone.leaf))
    np.testing.assert_allclose(np.asarray(e.x_cf)[keep], np.asarray(alone.x_cf), rtol=1e-6, atol=1e-6)


def test_a_black_box_output_beyond_range_flags_its_state_only():
    f, tree, states = _setup()

    def huge_where_first_feature_high(x):
        return jnp.where(x[:, :1] > 0.5, 1e30, f(x))

    high = states[:, 0] > 0.5
    assert high.any() and not high.all()
    e = explain(tree, states, mode="target", target=np.asarray(f(states)) + 0.1,
                black_box=huge_where_first_feature_high)
    status = np.asarray(e.status)
    assert np.all(status[high] == Status.OUT_OF_RANGE)
    assert np.all(status[~high] == Status.OK)
    everywhere = explain(tree, states, black_box=lambda x: jnp.full((x.shape[0], N), 1e30))
    assert np.all(np.asarray(everywhere.status) == Status.OUT_OF_RANGE)


def test_values_traced_under_jit_are_checked_per_state():
    """Under jax.jit the scales, bounds and tree are not values: a negative feature scale,
    a zero output scale or crossed input bounds flag every state INVALID_INPUT, a traced
    tree whose J would overflow every state OUT_OF_RANGE, never OK or INFEASIBLE."""
    _, tree, states = _setup()

    def statuses(e):
        return set(np.asarray(e.status).tolist())

    assert statuses(jax.jit(lambda s: explain(tree, states, feature_scale=s))(-jnp.ones(M))) == {Status.INVALID_INPUT}
    assert statuses(jax.jit(lambda s: explain(tree, states, output_scale=s))(jnp.zeros(N))) == {Status.INVALID_INPUT}
    crossed = jax.jit(lambda lo, hi: explain(tree, states, input_bounds=(lo, hi)))(jnp.ones(M), -jnp.ones(M))
    assert statuses(crossed) == {Status.INVALID_INPUT}
    assert statuses(jax.jit(lambda t: explain(t, states, alpha=1e36))(tree)) == {Status.OUT_OF_RANGE}


def test_numpy_scalars_and_an_empty_immutable_list_are_accepted():
    _, tree, states = _setup()
    kw = dict(mode="target", target=np.zeros(N, np.float32))
    plain = explain(tree, states, beta=1, sparsity=0.0, **kw)
    for numpy_kw in (dict(beta=np.int64(1), sparsity=np.float32(0)), dict(beta=np.float64(1.0), immutable=[])):
        e = explain(tree, states, **numpy_kw, **kw)
        np.testing.assert_array_equal(np.asarray(e.x_cf), np.asarray(plain.x_cf))   # the same program and inputs
    explain(tree, states, alpha=np.int64(1), support_margin=np.int32(0), target_tolerance=np.float32(0.1))


@pytest.mark.parametrize("devices, error, message", [
    ([], ValueError, "expected devices to be a non-empty sequence of jax devices"),
    (["cpu"], TypeError, "expected devices to be jax devices"),
    (3, TypeError, "expected devices to be a sequence of jax devices"),
])
def test_devices_must_be_some_jax_devices(devices, error, message):
    _, tree, states = _setup()
    with pytest.raises(error, match=message):
        explain(tree, states, devices=devices)


def test_a_black_box_returning_a_tuple_is_a_clear_type_error():
    f, tree, states = _setup()
    with pytest.raises(TypeError, match=r"black_box to return one array of shape \(\.\.\., 2\) .* got a tuple"):
        explain(tree, states, black_box=lambda x: (f(x)[:, 0], f(x)[:, 1]))
