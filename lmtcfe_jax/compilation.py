"""How the library's programs are compiled: :func:`jit` is ``jax.jit`` with
:data:`COMPILER_OPTIONS` where the call is a program of its own.

jax 0.10 to 0.12 on CPU hand small reductions (a leaf's output over its 6 or 8 features,
for 312 leaves of each state) to YNNPACK fusions, which run them far slower than XLA's own
fused loops: the docking job ran 4-7x slower on jax 0.10.2 than on 0.9.2, and one such sum
over (4,096 states, 312 leaves, 6 features) took 12.6 ms against 1.7 ms (docs/performance.md,
"YNNPACK"). The library's programs keep those fusions off. jax accepts compiler options on
a top-level program only, so a call traced inside another program (your ``jax.jit`` around
:func:`lmtcfe_jax.explain`) compiles with that program's options: pass
``compiler_options=lmtcfe_jax.COMPILER_OPTIONS`` to your ``jax.jit`` for the same speed.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax._src.core import trace_state_clean   # jax's own test for "outside any trace" (not exported)

# An empty list of YNNPACK fusion types: none (the option exists on every jax the package
# allows, 0.9.2 to 0.12).
COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)``, compiled with :data:`COMPILER_OPTIONS` when called
    outside any trace; without ``fun``, a decorator."""
    if fun is None:
        return lambda f: jit(f, **kwargs)
    own_program = jax.jit(fun, compiler_options=COMPILER_OPTIONS, **kwargs)
    traced = jax.jit(fun, **kwargs)

    @functools.wraps(fun)
    def call(*args, **kw):
        return (own_program if trace_state_clean() else traced)(*args, **kw)

    return call


def ordered_sum(a: jax.Array, axis: int = -1) -> jax.Array:
    """The sum over a small axis as a chain of adds, first to last. XLA on CPU splits a
    reduction (or a dot) into partial sums as the array's shape suggests, so the bits of
    one state's sum would depend on how many states share the array."""
    return sum_in_order(jnp.moveaxis(a, axis, 0))


def sum_in_order(terms):
    """The sum of ``terms`` in order (0.0 for none)."""
    total = 0.0
    for t in terms:
        total = total + t
    return total
