"""How the library's programs are compiled: :func:`jit` is ``jax.jit`` with
:data:`COMPILER_OPTIONS` where the call is a program of its own; and the elementwise
building blocks (sums in a fixed order, sorting networks) that XLA on CPU vectorises over
a batch without making a state's bits depend on it.

jax 0.10 to 0.12 on CPU hand small reductions (a leaf's output over its 6 or 8 features,
for 312 leaves of each state) to YNNPACK fusions, which run them far slower than XLA's own
fused loops: the docking job ran 4-7x slower on jax 0.10.2 than on 0.9.2, and one such sum
over (4,096 states, 312 leaves, 6 features) took 12.6 ms against 1.7 ms (docs/performance.md,
"YNNPACK"). The library's programs keep those fusions off. jax accepts compiler options on
a top-level program only, so a call traced inside another program (your ``jax.jit`` around
:func:`lmtcfe_jax.explain`) compiles with that program's options: pass
``compiler_options=lmtcfe_jax.COMPILER_OPTIONS`` to your ``jax.jit`` for the same speed.
On jax 0.10.2 pass them for correct results too: its XLA:CPU computes some small
reductions wrongly in YNNPACK fusions (jax-ml/jax#39103; the hard band's pure-JAX search in
a plain ``jax.jit`` returned wrong optima), and a library program traced there warns so.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
from jax._src.core import trace_state_clean   # jax's own test for "outside any trace" (not exported)

# An empty list of YNNPACK fusion types: none (the option exists on every jax the package
# allows, 0.9.2 to 0.12).
COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
MISCOMPILING_JAX = "0.10.2"   # jax-ml/jax#39103: wrong reductions in YNNPACK fusions (0.10.1, 0.12 compute them right)


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)``, compiled with :data:`COMPILER_OPTIONS` when called
    outside any trace; without ``fun``, a decorator."""
    if fun is None:
        return lambda f: jit(f, **kwargs)
    own_program = jax.jit(fun, compiler_options=COMPILER_OPTIONS, **kwargs)
    traced = jax.jit(fun, **kwargs)

    @functools.wraps(fun)
    def call(*args, **kw):
        if trace_state_clean():
            return own_program(*args, **kw)
        if jax.__version__ == MISCOMPILING_JAX and jax.default_backend() == "cpu":
            warnings.warn(f"jax {MISCOMPILING_JAX} on CPU computes some reductions wrongly in programs compiled with "
                          "YNNPACK fusions (jax-ml/jax#39103), which lmtcfe_jax's programs turn off only when called "
                          "on their own: give your jax.jit compiler_options=lmtcfe_jax.COMPILER_OPTIONS (under vmap "
                          "or grad, wrap them in such a jax.jit; a traced program cannot see them: if you did, "
                          "ignore this), or use another jax", RuntimeWarning, stacklevel=2)
        return traced(*args, **kw)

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


def sorting_network(m: int):
    """Batcher's odd-even merge sort of m items as compare-exchange pairs (a, b), a < b
    (those past the last item dropped: as if padded with +inf)."""
    size = 1
    while size < m:
        size *= 2
    pairs = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return [(a, b) for a, b in pairs if b < m]


def sort_pairs(keys: list, values: list):
    """``keys`` (a list of arrays) sorted elementwise, ascending, by :func:`sorting_network`'s
    compare-exchanges (min/max and selects, which XLA on CPU vectorises over the arrays),
    each of ``values`` moved with its key: (keys, values), new lists."""
    keys, values = list(keys), list(values)
    for a, b in sorting_network(len(keys)):
        ordered = keys[a] <= keys[b]
        keys[a], keys[b] = jnp.minimum(keys[a], keys[b]), jnp.maximum(keys[a], keys[b])
        values[a], values[b] = jnp.where(ordered, values[a], values[b]), jnp.where(ordered, values[b], values[a])
    return keys, values
