"""The chunked maps of lmtcfe_jax.batching: the selected rows get fn, the others keep their
outputs; the rows are taken in the order a stable sort would give."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax.batching import _selected_first, map_selected_chunks


@pytest.mark.parametrize("rows", [1, 7, 100, 1000])
@pytest.mark.parametrize("share", [0.0, 0.1, 0.5, 1.0])
def test_selected_first_is_the_stable_sort(rows, share):
    selected = jnp.asarray(np.random.default_rng(rows).random(rows) < share)
    np.testing.assert_array_equal(_selected_first(selected), np.argsort(~np.asarray(selected), kind="stable"))


@pytest.mark.parametrize("chunk", [1, 3, 16])
def test_map_selected_chunks_runs_fn_on_the_selected_rows_only(chunk):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(37, 2)), jnp.float32)
    old = jnp.asarray(rng.normal(size=(37,)), jnp.float32)
    selected = jnp.asarray(rng.random(37) < 0.4)

    def fn(x, old):
        return (old + x[:, 0] * x[:, 1],)

    (new,) = map_selected_chunks(fn, (x,), (old,), selected, chunk)
    expected = np.where(np.asarray(selected), np.asarray(old + x[:, 0] * x[:, 1]), np.asarray(old))
    np.testing.assert_allclose(new, expected, rtol=1e-6)   # XLA may fuse the multiply-add
    np.testing.assert_array_equal(new[~np.asarray(selected)], old[~np.asarray(selected)])
    (none,) = map_selected_chunks(fn, (x,), (old,), jnp.zeros(37, bool), chunk)
    np.testing.assert_array_equal(none, old)
