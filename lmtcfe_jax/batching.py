"""Running a per-row function over a batch in fixed-size chunks (static shapes, bounded
memory)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# The fewest rows a per-row computation is run on (padded with copies of the last row):
# XLA on CPU compiles a program of a few rows into other code (vectorised along other
# axes, multiply-adds fused otherwise, a one-row matrix product) whose last bits differ, and
# a state's result must not depend on how many states are explained with it. Twice the
# widest x86 vector of float32 (16); 32 rows sufficed on the three jax versions and both
# applications (docs/performance.md, "Batch independence").
MIN_ROWS = 32


def pad_rows(a, pad: int):
    """``a`` with its last row repeated ``pad`` times (padding rows are copies of a real
    row, so they never hold values a real row could not)."""
    return jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0) if pad else a


# XLA on CPU (jax 0.12.1, AVX-512) runs a vmapped leaf solver's loop body over groups of
# 4 lanes and leaves the last 1-4 lanes to an epilogue whose multiply-adds are fused
# otherwise, so those lanes get other last bits. Where a lane's place depends on the batch
# (the branch and bound deals leaves to slots), the lanes are padded past the epilogue.
EPILOGUE_LANES = 4


def vmap_clear_of_epilogue(fn, in_axes):
    """``jax.vmap(fn, in_axes)`` (each argument mapped along axis 0, or None), run with the
    mapped arguments padded (copies of the last lane) so that every real lane sits before
    the last EPILOGUE_LANES; the outputs cut back to the lanes."""
    return clear_of_epilogue(jax.vmap(fn, in_axes), in_axes)


def clear_of_epilogue(mapped, in_axes):
    """A function ``mapped`` of lanes along axis 0 of the arguments marked 0 in ``in_axes``,
    run as :func:`vmap_clear_of_epilogue` runs its vmap."""

    def run(*args):
        lanes = next(jax.tree_util.tree_leaves(a)[0].shape[0] for a, axis in zip(args, in_axes) if axis == 0)
        pad = -lanes % EPILOGUE_LANES + EPILOGUE_LANES
        padded = [a if axis is None else jax.tree_util.tree_map(lambda b: pad_rows(b, pad), a)
                  for a, axis in zip(args, in_axes)]
        return jax.tree_util.tree_map(lambda a: a[:lanes], mapped(*padded))
    return run


def map_chunks(fn, args, chunk: int):
    """fn over the leading axis of ``args`` in chunks of ``chunk`` rows (padded),
    sequentially; the outputs cut back to the batch."""
    B = args[0].shape[0]
    num = -(-B // chunk)
    if num == 1:   # one chunk: no loop (XLA on CPU runs loop bodies slower)
        return fn(*args)
    pad = num * chunk - B
    padded = [pad_rows(a, pad).reshape((num, chunk) + a.shape[1:]) for a in args]
    out = jax.lax.map(lambda xs: fn(*xs), tuple(padded))
    return jax.tree_util.tree_map(lambda a: a.reshape((num * chunk,) + a.shape[2:])[:B], out)


def map_selected_chunks(fn, inputs, outputs, selected, chunk: int):
    """fn(*inputs, *outputs) -> outputs on the rows where ``selected`` (B,), gathered into
    chunks of ``chunk`` rows so the work follows how many are selected; the other rows
    keep ``outputs``."""
    # Nothing selected (often so): not even the gathers.
    return jax.lax.cond(jnp.any(selected), lambda: _map_selected_chunks(fn, inputs, outputs, selected, chunk),
                        lambda: tuple(outputs))


def _map_selected_chunks(fn, inputs, outputs, selected, chunk: int):
    # Each chunk gathers its own rows and scatters its results back in place: the work
    # follows the selected rows, with no gathering of the whole batch around the loop (in
    # the docking job's late target rounds, 1-2% of the rows are selected).
    B = selected.shape[0]
    num = -(-B // chunk)
    # The rows selected first; past the batch's end, row B: gathers clip it to a real row
    # (never a value a real row could not hold), scatters drop it.
    rows = jnp.concatenate([_selected_first(selected), jnp.full(num * chunk - B, B, jnp.int32)])
    count = -(-jnp.sum(selected) // chunk)

    def body(state):
        i, outs = state
        at = jax.lax.dynamic_slice_in_dim(rows, i * chunk, chunk)
        old = [a.at[at].get(mode="clip") for a in outs]
        new = fn(*[a.at[at].get(mode="clip") for a in inputs], *old)
        # The last chunk's other rows (unselected) keep what they had.
        keep = selected.at[at].get(mode="fill", fill_value=False)
        new = [jnp.where(keep.reshape(keep.shape + (1,) * (b.ndim - 1)), b, a) for a, b in zip(old, new)]
        return i + 1, [a.at[at].set(b, mode="drop") for a, b in zip(outs, new)]

    _, outs = jax.lax.while_loop(lambda state: state[0] < count, body, (jnp.int32(0), list(outputs)))
    return tuple(outs)


def _selected_first(selected):
    """The rows (B,) in the stable order that puts the ``selected`` ones first (int32).
    Counted with cumulative sums and one scatter: XLA on CPU sorted 10,000 keys in about
    0.5 ms, and the pendulum job's rounds sorted twice each (the job 1.8x slower)."""
    count = jnp.cumsum(selected.astype(jnp.int32))
    place = jnp.where(selected, count - 1, count[-1] + jnp.arange(selected.shape[0], dtype=jnp.int32) - count)
    return jnp.zeros_like(place).at[place].set(jnp.arange(selected.shape[0], dtype=jnp.int32),
                                               unique_indices=True)
