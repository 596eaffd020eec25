"""Splitting an explain() batch across local devices (``jax.shard_map`` over a 1-D mesh)
and across processes (``jax.distributed``). Rows are explained independently, so a split
batch gives the result of one device."""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.batching import pad_rows
from lmtcfe_jax.compilation import jit
from lmtcfe_jax.options import ExplainOptions


def on_devices(program: Callable, args: tuple, options: ExplainOptions, devices: tuple, devices_default: bool):
    """``program(*args, options=options)`` with the batch (``args[1]`` states, ``args[2]``
    targets or None) split across ``devices``. With the default devices, batches of fewer
    than ``state_chunk`` states per device stay on one device, where splitting costs more
    than it saves. The batch is padded to a multiple of the device count, then cut back."""
    states, target = args[1], args[2]
    B = states.shape[0]
    if len(devices) == 1 or (devices_default and B < len(devices) * options.state_chunk):
        return program(*args, options=options)
    pad = -B % len(devices)
    run = _sharded_program(program, devices, target is not None, options)
    result = run(args[0], pad_rows(states, pad), None if target is None else pad_rows(target, pad), *args[3:])
    return jax.tree_util.tree_map(lambda a: a[:B], result)


def across_processes(program: Callable, args: tuple, options: ExplainOptions, devices: tuple):
    """With jax.distributed initialised: each process explains its contiguous share of the
    batch (which every process passes whole) on its local devices, and the shares are
    gathered, so every process returns the whole result."""
    from jax.experimental import multihost_utils

    states, target = args[1], args[2]
    B, count, index = states.shape[0], jax.process_count(), jax.process_index()
    share = -(-B // count)
    pad = share * count - B

    def mine(a):
        return None if a is None else pad_rows(a, pad)[index * share:(index + 1) * share]

    local = on_devices(program, (args[0], mine(states), mine(target)) + args[3:], options, devices, True)
    gathered = multihost_utils.process_allgather(local, tiled=True)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a[:B]), gathered)


@functools.lru_cache(maxsize=32)
def _sharded_program(program: Callable, devices: tuple, has_target: bool, options: ExplainOptions):
    """``program`` over a 1-D mesh of ``devices``, compiled once per options and devices:
    the tree and the constraints replicated, states and targets split by rows."""
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    rows, whole = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
    specs = (whole, rows, rows if has_target else None) + (whole,) * 5
    # check_vma off: the solver's loops start from constants that are not per-shard typed.
    return jit(jax.shard_map(functools.partial(program, options=options), mesh=mesh,
                             in_specs=specs, out_specs=rows, check_vma=False))
