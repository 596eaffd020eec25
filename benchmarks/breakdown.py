"""Where the library's time goes, per application, on the comparison's states and targets.

    python benchmarks/breakdown.py [--states 1000] [--apps pendulum,docking] [--beta 10] [--repeats 7]

For each application, on the same on-policy states and targets as ``compare.py`` (target
mode, candidates="all"), each part timed on its own, compiled apart with the library's
compiler options (as explain is: without them jax 0.10 hands the bounds' small sums to
YNNPACK, 4.7x slower), with the tree passed as a traced argument as ``explain`` does (a
tree baked in as a constant runs faster, and would flatter the parts):

* ``explain_ms``: the whole call (median of ``--repeats``), and ``host_ms``, the time until
  it returns without waiting for the result (argument checks and dispatch);
* ``bounds_ms``: the lower bounds of every leaf for every state, in explain's state chunks;
  ``bounds_flops_per_state`` (the operations XLA's cost analysis counts in one chunk's
  bound pass, per state), ``bounds_gflops_achieved`` and its share of the CPU's nominal
  peak (``machine_peak_fp32``, :func:`benchmarks.provenance.peak_fp32_gflops`);
* ``leaves_open``: per state, the leaves whose bound is below the state's best J, which
  the branch and bound has to solve (mean and max; 1 where the bounds are exact);
* ``solve_us_per_lane``: one leaf solve per lane, over the open (state, leaf) pairs, at
  64 lanes (a docking branch-and-bound step: 32 states x 2) and at 1,024, whole and
  without the active set (``first_order``);
* with several outputs, ``leaves_open_after_refinement_mean``: the open leaves still open
  after the branch and bound's refined bound (those it solves), and ``refine_us_per_lane_256``;
* ``black_box_ms``: one call of the policy on the batch;
* ``native``: the search as explain runs it on the CPU, in the native kernel
  (:mod:`lmtcfe_jax.native`): ``search_us_per_state`` (the kernel alone, all threads),
  ``bounds_us_per_state`` (its bound pass over every leaf, all threads; with its
  operations per state and achieved G ops/s), and per state the
  leaves it bounded (those in the blocks of leaves it opened), whose bound it refined at
  the nearest box point, refined again after coordinate descent, and solved (means);
  ``explain_pure_jax_ms`` is the whole call with the
  pure-JAX search (``SolverOptions(native=False)``), whose parts the fields above time.

Prints one JSON line per application and writes them to benchmarks/results/breakdown.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.compare import application
from benchmarks.provenance import library_info, load_average, peak_fp32_gflops
from lmtcfe_jax import explain, native
from lmtcfe_jax.compilation import COMPILER_OPTIONS, jit
from lmtcfe_jax.options import auto_state_chunk
from lmtcfe_jax.problem import Constraints, Weights, feasible_box, leaf_problem, lower_bounds, refined_lower_bound
from lmtcfe_jax.solve import SolverOptions, leaf_curvature, solve_leaf

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "breakdown.json")
LANES = (64, 1024)


def median_ms(fn, repeats):
    """Median wall time of ``fn()`` (blocked on), ms, after one compiling call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def breakdown(name: str, num_states: int, beta: float, repeats: int) -> dict:
    app = application(name, num_states)
    tree, states, targets = app.tree, jnp.asarray(app.states), jnp.asarray(app.targets)
    L, n, m = tree.coef.shape
    call = functools.partial(explain, tree, app.states, mode="target", target=app.targets,
                             black_box=app.black_box, candidates="all", input_bounds=app.input_bounds,
                             beta=beta, target_tolerance=app.tolerance)
    result = call()
    explain_ms = median_ms(lambda: call().objective, repeats)
    host = []
    for _ in range(repeats):
        start = time.perf_counter()
        pending = call()
        host.append(time.perf_counter() - start)
        jax.block_until_ready(pending.objective)

    # The problem constants as explain builds them from its defaults.
    lower, upper = (jnp.asarray(b, jnp.float32) for b in app.input_bounds)
    cons = Constraints(lower, upper, jnp.full(n, -jnp.inf), jnp.full(n, jnp.inf), jnp.zeros(m, bool))
    wts = Weights.of_scales(tree.feature_scale, tree.output_scale, jnp.float32(beta), jnp.float32(0.0))
    chunk = min(auto_state_chunk(L, m), num_states)   # as explain sizes its chunks
    usable = num_states - num_states % chunk
    boxes = jax.vmap(jax.vmap(feasible_box, (None, 0, None, None)), (None, None, 0, None))

    best = jnp.asarray(result.objective[:, 0])
    below = lambda bound, j: bound < j[:, None] * (1 + 1e-6) + 1e-12   # the leaves left open

    def one_chunk(tree, xrj, count):
        x, r, j = xrj
        lo, hi, ok = boxes(tree, jnp.arange(L), x, cons)
        is_open = below(lower_bounds(x, r, lo, hi, tree.coef, tree.intercept, ok, cons, wts, False), j)
        return jnp.sum(is_open, axis=1) if count else is_open

    @jit(static_argnames="count")
    def open_leaves(tree, x, r, j, count):
        """Per state, the leaves whose bound is below its best J: (usable, L) bool, or their
        number (usable,) with ``count``, reduced inside each chunk as explain consumes the
        bounds (the timed form: a whole (chunk, L) result written out per chunk is slower
        than the bounds themselves)."""
        out = jax.lax.map(lambda xrj: one_chunk(tree, xrj, count),
                          (x[:usable].reshape(-1, chunk, m), r[:usable].reshape(-1, chunk, n),
                           j[:usable].reshape(-1, chunk)))
        return out.reshape(usable, *out.shape[2:])

    bounds_ms = median_ms(lambda: open_leaves(tree, states, targets, best, True), repeats) * num_states / usable
    # The operations XLA counts in one chunk's bound pass (a loop's body is counted once).
    chunk_program = jax.jit(functools.partial(one_chunk, count=True), compiler_options=COMPILER_OPTIONS)
    chunk_cost = chunk_program.lower(tree, (states[:chunk], targets[:chunk], best[:chunk])).compile().cost_analysis()
    chunk_cost = chunk_cost[0] if isinstance(chunk_cost, (list, tuple)) else chunk_cost
    bounds_flops_per_state = float(chunk_cost.get("flops", float("nan"))) / chunk
    peak = peak_fp32_gflops()
    bounds_gflops = bounds_flops_per_state * num_states / (bounds_ms * 1e6)
    open_count = np.asarray(open_leaves(tree, states, targets, best, True))
    is_open = np.asarray(open_leaves(tree, states, targets, best, False))

    pair_state, pair_leaf = np.nonzero(is_open)
    curvature = leaf_curvature(tree.coef, wts.output)
    solves = {}
    for lanes in LANES:
        pick = np.arange(lanes) % len(pair_state)
        s_idx, l_idx = jnp.asarray(pair_state[pick]), jnp.asarray(pair_leaf[pick])
        for label, opts in (("whole", SolverOptions()), ("first_order", SolverOptions(active_set_iterations=0))):
            @jit
            def solve(tree, x, r, opts=opts):
                sub = jax.vmap(leaf_problem, (None, 0, 0, 0, None))(tree, l_idx, x[s_idx], r[s_idx], cons)
                return jax.vmap(lambda p, c: solve_leaf(p, wts, c, opts, False, False, False))(sub, curvature[l_idx])
            solves[f"{label}_{lanes}"] = round(1e3 * median_ms(lambda: solve(tree, states, targets), repeats) / lanes, 2)
    refined = {"refine_us_per_lane_256": None, "leaves_open_after_refinement_mean": None}
    if n > 1:  # target mode with several outputs: open leaves' bounds are refined first
        sweeps = SolverOptions().refine_sweeps

        @jit
        def refine(tree, x, r, s_idx, l_idx):
            sub = jax.vmap(leaf_problem, (None, 0, 0, 0, None))(tree, l_idx, x[s_idx], r[s_idx], cons)
            return jax.vmap(refined_lower_bound, (0, None, None))(sub, wts, sweeps)
        pick = np.arange(256) % len(pair_state)
        lanes = (jnp.asarray(pair_state[pick]), jnp.asarray(pair_leaf[pick]))
        refined["refine_us_per_lane_256"] = round(1e3 * median_ms(lambda: refine(tree, states, targets, *lanes), repeats) / 256, 2)
        tighter = np.asarray(refine(tree, states, targets, jnp.asarray(pair_state), jnp.asarray(pair_leaf)))
        still_open = tighter < np.asarray(best)[pair_state] * (1 + 1e-6) + 1e-12
        refined["leaves_open_after_refinement_mean"] = round(float(still_open.sum() / usable), 2)
    kernel = native_breakdown(tree, states, targets, cons, wts, repeats) if native.available() else None
    pure_jax_ms = median_ms(lambda: call(solver=SolverOptions(native=False)).objective, repeats)
    record = {
        "benchmark": "breakdown", "application": name, "states": num_states, "beta": beta,
        "leaves": L, "features": m, "outputs": n, "state_chunk": chunk,
        "explain_ms": round(explain_ms, 2), "states_per_s": round(1e3 * num_states / explain_ms),
        "host_ms": round(1e3 * float(np.median(host)), 3),
        "bounds_ms": round(bounds_ms, 2), "bounds_us_per_state": round(1e3 * bounds_ms / num_states, 2),
        "bounds_flops_per_state": round(bounds_flops_per_state), "bounds_gflops_achieved": round(bounds_gflops, 2),
        "machine_peak_fp32": peak,
        "bounds_share_of_peak": (round(bounds_gflops / peak["peak_gflops"], 4) if peak["peak_gflops"] else None),
        "leaves_open_mean": round(float(open_count.mean()), 2), "leaves_open_max": int(open_count.max()),
        "solve_us_per_lane": solves, **refined, "native": kernel, "explain_pure_jax_ms": round(pure_jax_ms, 2),
        "black_box_ms": round(median_ms(lambda: app.black_box(states), repeats), 3),
        "load_average": load_average(), "library": library_info(),
        "device": jax.devices()[0].device_kind, "devices": jax.device_count(), "machine": platform.machine(),
    }
    return record


def native_breakdown(tree, states, targets, cons, wts, repeats) -> dict:
    """The native kernel's search alone, and its bound pass over every leaf alone (µs per
    state, and the rate of its arithmetic: per leaf 6 m operations for the distance, 2 m
    for each output's e_i at the nearest point and 16 for its interval and axis terms),
    with the leaves it bounds, refines and solves per state; and what the search's own
    bounds (blocks, and the leaves of the blocks it opens) cost: the same search with each
    bound computed twice, less the search (µs per state)."""
    S, m = states.shape
    n = targets.shape[1]
    search = jax.jit(lambda x, r: native.target_search(tree, x, r, cons, wts, 1))
    bounds = jax.jit(lambda x, r: native.target_search(tree, x, r, cons, wts, 1, bounds_only=True))
    twice = jax.jit(lambda x, r: native.target_search(tree, x, r, cons, wts, 1, bounds_twice=True))
    counts = np.asarray(search(states, targets)[4]).mean(axis=0)
    bounds_us = 1e3 * median_ms(lambda: bounds(states, targets), repeats) / S
    search_us = 1e3 * median_ms(lambda: search(states, targets), repeats) / S
    twice_us = 1e3 * median_ms(lambda: twice(states, targets), repeats) / S
    ops_per_state = tree.num_leaves * (6 * m + n * (2 * m + 16))
    return {"search_us_per_state": round(search_us, 2),
            "search_bounds_us_per_state": round(twice_us - search_us, 2),
            "bounds_us_per_state": round(bounds_us, 2), "bounds_ops_per_state": ops_per_state,
            "bounds_gops_achieved": round(ops_per_state / bounds_us / 1e3, 2),
            "leaves_bounded_mean": round(float(counts[0]), 2),
            "refined_at_nearest_point_mean": round(float(counts[1]), 2),
            "refined_after_descent_mean": round(float(counts[2]), 2), "solved_mean": round(float(counts[3]), 2)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--states", type=int, default=1000)
    p.add_argument("--apps", default="pendulum,docking")
    p.add_argument("--beta", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--out", default=RESULTS)
    args = p.parse_args(argv)
    records = []
    for name in args.apps.split(","):
        record = breakdown(name, args.states, args.beta, args.repeats)
        print(json.dumps(record), flush=True)
        records.append(record)
    with open(args.out, "w") as fh:
        json.dump(records, fh, indent=1)


if __name__ == "__main__":
    main()
