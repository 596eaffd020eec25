"""The native CPU kernel of the search (``lmtcfe_jax/csrc/target_search.c``, built by
``pip install`` as ``lmtcfe_jax._native``), called from the compiled program as an XLA
FFI custom call (:func:`jax.ffi.ffi_call`: the kernel reads and writes XLA's own buffers,
no Python on the way).

It answers the same problem as :func:`lmtcfe_jax.branch_and_bound.branch_and_bound`,
every leaf a candidate, without L0 or a feasibility projection: target mode with the
paper's objective (no output bounds) or the hard band, and minimal-change contrast
(within any output bounds). Per state, bounds on blocks of leaves, then on their leaves,
tightened lazily and lowest first, then exact leaf solves (float64: an active-set method,
the band's dual simplex, minimal change's knapsacks) until no bound is below the k-th
best J. It runs where the program runs on the CPU, unless ``SolverOptions(native=False)``;
where the kernel was not built (no C compiler at install) explain() runs the pure-JAX
search, which stays the reference of the tests.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os

import jax
import jax.numpy as jnp

from lmtcfe_jax.minimal_change import (BAND_LP_PIVOT_TOLERANCE, BAND_LP_PIVOTS_PER_VARIABLE, BAND_LP_TOLERANCE,
                                       change_intervals)
from lmtcfe_jax.options import ExplainOptions
from lmtcfe_jax.problem import Constraints, Weights, input_boxes
from lmtcfe_jax.tree import FlatTree

# Active-set steps per leaf: each pins or releases one coordinate, and an exact solve from
# the box point nearest x needs about as many as the coordinates it moves.
MAX_STEPS_PER_FEATURE = 8
TARGET_NAME = "lmtcfe_target_search"


def _cpu_has_avx2_fma() -> bool:
    try:
        with open("/proc/cpuinfo") as info:
            flags = next((line.split(":", 1)[1].split() for line in info if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx2" in flags and "fma" in flags


def _register_kernel():
    """Registers the AVX2 build where the CPU runs it, else the plain one, as the CPU
    target :data:`TARGET_NAME`: the loaded library, or None where neither was built."""
    names = (["lmtcfe_jax._native_avx2"] if _cpu_has_avx2_fma() else []) + ["lmtcfe_jax._native"]
    for name in names:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.origin:
            continue
        try:   # a build left from an older version lacks the handler: the next one, or none
            library = ctypes.CDLL(spec.origin)
            handler = library.lmtcfe_target_search_ffi
        except (OSError, AttributeError):
            continue
        jax.ffi.register_ffi_target(TARGET_NAME, jax.ffi.pycapsule(handler), platform="cpu")
        return library
    return None


_LIBRARY = _register_kernel()   # kept loaded: XLA calls into it


def available() -> bool:
    """Whether the kernel was built and loads."""
    return _LIBRARY is not None


# The kernel's limits (lmtcfe_jax/csrc/target_search.c: MAX_M, MAX_N, the k best it keeps).
MAX_FEATURES = MAX_OUTPUTS = 32
MAX_EXPLANATIONS = 64
# Its requirements (the C enum): the paper's objective, the hard band, minimal change.
NONE, BAND, CHANGE = 0, 1, 2


def applies(options: ExplainOptions, tree: FlatTree) -> bool:
    """Whether explain() runs its search in the native kernel with these options."""
    return (available() and options.solver.native and jax.default_backend() == "cpu"
            and not options.sparse and options.feasibility is None
            and (options.mode == "change"
                 or options.mode == "target" and (options.target_band or not options.output_bounded))
            and options.num_candidates == tree.num_leaves and options.num_explanations <= MAX_EXPLANATIONS
            and tree.num_features <= MAX_FEATURES and tree.num_outputs <= MAX_OUTPUTS)


def requirement_of(options: ExplainOptions) -> int:
    """The kernel's requirement for these options: :data:`NONE`, :data:`BAND` or :data:`CHANGE`."""
    return CHANGE if options.mode == "change" else BAND if options.target_band else NONE


def target_search(tree: FlatTree, x, r, cons: Constraints, wts: Weights, num_explanations: int, *,
                  requirement: int = NONE, bounds_only: bool = False, bounds_twice: bool = False):
    """The exact search of S states x (S, m) with references r (S, n) (the targets, or
    in change mode the reference outputs): with the paper's objective (``requirement``
    :data:`NONE`), the hard band (:data:`BAND`: ``cons.band`` within the output bounds) or
    minimal change (:data:`CHANGE`: ``cons.change_up``, ``cons.change_down`` within the
    output bounds), J the distance alone with a requirement: x_cf
    (S, k, m), leaf (S, k) int32, J (S, k) float32 (+inf and leaf -1 in slots without an
    explanation), whether any leaf's box is feasible (S,) bool, and per state (S, 4) int32
    the leaves bounded (those in the blocks of leaves opened), the leaves whose bound was
    refined at the box point nearest x, those refined again after coordinate descent, and
    those solved. ``bounds_only``: bound every leaf and stop (no explanations);
    ``bounds_twice``: the same search with each bound computed twice (the difference in
    time is what the search's bounds cost). benchmarks/breakdown.py times the bounds so.
    Traceable: the kernel runs as an XLA FFI custom call."""
    S, m = x.shape
    n, k = r.shape[1], num_explanations
    lower, upper = input_boxes(tree, cons)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = max(1, cores // jax.local_device_count())
    # The requirement as bounds on each state's output error (unread without one).
    e_lower, e_upper = cons.output_lower - r, cons.output_upper - r
    if requirement == BAND:
        e_lower, e_upper = jnp.maximum(e_lower, -cons.band), jnp.minimum(e_upper, cons.band)
    elif requirement == CHANGE:
        e_lower, e_upper = change_intervals(cons.change_up, cons.change_down, e_lower, e_upper)
    bounds = 1 if bounds_only else 2 if bounds_twice else 0   # the C enum: EVERY_LEAF, TWICE, SEARCH
    params = jnp.array([k, MAX_STEPS_PER_FEATURE * m, threads, bounds, requirement,
                        BAND_LP_PIVOTS_PER_VARIABLE * (n + m)], jnp.int32)
    reals = jnp.stack([jnp.asarray(wts.quadratic, jnp.float32), jnp.float32(BAND_LP_TOLERANCE),
                       jnp.float32(BAND_LP_PIVOT_TOLERANCE)])
    results = (jax.ShapeDtypeStruct((S, k, m), jnp.float32), jax.ShapeDtypeStruct((S, k), jnp.int32),
               jax.ShapeDtypeStruct((S, k), jnp.float32), jax.ShapeDtypeStruct((S,), jnp.uint8),
               jax.ShapeDtypeStruct((S, 4), jnp.int32))
    byte = lambda a: a.astype(jnp.uint8)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    x_cf, leaf, objective, feasible, counts = jax.ffi.ffi_call(TARGET_NAME, results, vmap_method="sequential")(
        f32(x), f32(r), f32(e_lower), f32(e_upper), f32(lower), f32(upper), byte(tree.leaf_mask), f32(tree.coef),
        f32(tree.intercept), f32(wts.feature), f32(wts.output), f32(wts.change_tol), byte(cons.immutable), reals,
        params)
    return x_cf, leaf, objective, feasible != 0, counts
