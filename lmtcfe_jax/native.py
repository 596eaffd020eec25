"""The native CPU kernel of target mode's search (``lmtcfe_jax/csrc/target_search.c``,
built by ``pip install`` as ``lmtcfe_jax._native``), called from the compiled program
through :func:`jax.pure_callback`.

It answers the same problem as :func:`lmtcfe_jax.branch_and_bound.branch_and_bound` for
target mode with the paper's objective (no hard band, L0, output bounds or feasibility
projection), every leaf a candidate: per state, every leaf's lower bound, then exact leaf
solves (a float64 active-set method) nearest bound first until no bound is below the k-th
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
import numpy as np

from lmtcfe_jax.options import ExplainOptions
from lmtcfe_jax.problem import Constraints, Weights, input_boxes
from lmtcfe_jax.tree import FlatTree

# Active-set steps per leaf: each pins or releases one coordinate, and an exact solve from
# the box point nearest x needs about as many as the coordinates it moves.
MAX_STEPS_PER_FEATURE = 8
_FLOAT, _INT32, _BYTE = (np.ctypeslib.ndpointer(t, flags="C_CONTIGUOUS") for t in (np.float32, np.int32, np.uint8))


def _cpu_has_avx2_fma() -> bool:
    try:
        with open("/proc/cpuinfo") as info:
            flags = next((line.split(":", 1)[1].split() for line in info if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx2" in flags and "fma" in flags


def _load_kernel():
    """The AVX2 build where the CPU runs it, else the plain one, else None."""
    names = (["lmtcfe_jax._native_avx2"] if _cpu_has_avx2_fma() else []) + ["lmtcfe_jax._native"]
    for name in names:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.origin:
            kernel = ctypes.CDLL(spec.origin).lmtcfe_target_search
            kernel.restype = ctypes.c_int
            kernel.argtypes = ([ctypes.c_int] * 8 + [_FLOAT] * 4 + [_BYTE] + [_FLOAT] * 5 + [_BYTE, ctypes.c_float]
                               + [_FLOAT, _INT32, _FLOAT, _BYTE, _INT32])
            return kernel
    return None


_KERNEL = _load_kernel()


def available() -> bool:
    """Whether the kernel was built and loads."""
    return _KERNEL is not None


# The kernel's limits (lmtcfe_jax/csrc/target_search.c: MAX_M, MAX_N, the k best it keeps).
MAX_FEATURES = MAX_OUTPUTS = 32
MAX_EXPLANATIONS = 64


def applies(options: ExplainOptions, tree: FlatTree) -> bool:
    """Whether explain() runs its search in the native kernel with these options."""
    return (available() and options.solver.native and jax.default_backend() == "cpu"
            and options.mode == "target" and not options.target_band and not options.sparse
            and not options.output_bounded and options.feasibility is None
            and options.num_candidates == tree.num_leaves and options.num_explanations <= MAX_EXPLANATIONS
            and tree.num_features <= MAX_FEATURES and tree.num_outputs <= MAX_OUTPUTS)


def target_search(tree: FlatTree, x, r, cons: Constraints, wts: Weights, num_explanations: int, *,
                  bounds_only: bool = False):
    """The exact target-mode search of S states x (S, m) with targets r (S, n): x_cf
    (S, k, m), leaf (S, k) int32, J (S, k) float32 (+inf and leaf -1 in slots without an
    explanation), whether any leaf's box is feasible (S,) bool, and per state (S, 3) int32
    the leaves whose bound was refined at the box point nearest x, those refined again
    after coordinate descent, and those solved. ``bounds_only``: stop after every leaf's
    interval bound (no explanations; benchmarks/breakdown.py times the bound pass so).
    Traceable: the kernel runs as a host callback."""
    S, m = x.shape
    n, k = r.shape[1], num_explanations
    lower, upper = input_boxes(tree, cons)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = max(1, cores // jax.local_device_count())
    host = lambda *a: _run(*a, k=k, threads=threads, bounds_only=bounds_only)
    # One int32 array back (each array a callback returns costs a device_put: ~0.3 ms).
    packed = jax.pure_callback(host, jax.ShapeDtypeStruct((S, k * m + 2 * k + 4), jnp.int32), x, r, lower, upper,
                               tree.leaf_mask, tree.coef, tree.intercept, wts.feature, wts.output, wts.change_tol,
                               cons.immutable, wts.quadratic, vmap_method="sequential")
    as_float = lambda a: jax.lax.bitcast_convert_type(a, jnp.float32)
    x_cf = as_float(packed[:, :k * m]).reshape(S, k, m)
    leaf, objective = packed[:, k * m:k * m + k], as_float(packed[:, k * m + k:k * m + 2 * k])
    return x_cf, leaf, objective, packed[:, k * m + 2 * k] != 0, packed[:, k * m + 2 * k + 1:]


def _run(x, r, lower, upper, leaf_mask, coef, intercept, w, v, change_tol, immutable, beta, *, k, threads,
         bounds_only):
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    byte = lambda a: np.ascontiguousarray(a, np.uint8)
    S, m = x.shape
    L, n = coef.shape[0], coef.shape[1]
    x_cf = np.empty((S, k, m), np.float32)
    leaf = np.empty((S, k), np.int32)
    objective = np.empty((S, k), np.float32)
    feasible = np.empty(S, np.uint8)
    counts = np.empty((S, 3), np.int32)
    status = _KERNEL(S, m, n, L, k, MAX_STEPS_PER_FEATURE * m, threads, int(bounds_only), f32(x), f32(r), f32(lower),
                     f32(upper), byte(leaf_mask), f32(coef), f32(intercept), f32(w), f32(v), f32(change_tol),
                     byte(immutable), float(beta), x_cf, leaf, objective, feasible, counts)
    if status:
        raise RuntimeError(f"lmtcfe_jax native target search failed (status {status}: "
                           + (f"sizes out of range: m, n <= {MAX_FEATURES}, k <= {MAX_EXPLANATIONS}" if status == 1
                              else "out of memory") + ")")
    return np.concatenate([x_cf.reshape(S, -1).view(np.int32), leaf, objective.view(np.int32),
                           feasible[:, None].astype(np.int32), counts], axis=1)
