"""States explained per second on synthetic trees of the paper's sizes.

    python benchmarks/throughput.py [--states 4096] [--repeats 3] [--modes contrast,target,change,band]
                                    [--host-devices 2 --out benchmarks/results/throughput_2dev.json]

Prints one JSON line per configuration (and writes them to
benchmarks/results/throughput.json): compile time, states/s for a batch with
candidates="all", and the latency of explaining one state after compilation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from provenance import use_host_devices

if __name__ == "__main__":
    use_host_devices(sys.argv)

import jax
import numpy as np

from lmtcfe_jax import explain
from lmtcfe_jax.synthetic import fit_tree, make_function

CONFIGS = (  # the paper's trees: pendulum (220 leaves, 3 in, 1 out), docking (312, 8, 5)
    {"name": "pendulum-size", "leaves": 220, "features": 3, "outputs": 1},
    {"name": "docking-size", "leaves": 312, "features": 8, "outputs": 5},
)


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return min(times)


def run(config, mode, num_states, repeats, seed=0):
    f = make_function(config["features"], config["outputs"], seed)
    tree = fit_tree(f, config["features"], config["leaves"], seed=seed)
    rng = np.random.default_rng(seed + 1)
    states = rng.uniform(-1, 1, size=(num_states, config["features"])).astype(np.float32)
    # "change": minimal-change contrast, 0.25 output scales either way; "band": the hard
    # target band; both with data support.
    kwargs = {"mode": "target" if mode == "band" else mode, "candidates": "all"}
    if mode in ("target", "band"):
        kwargs["target"] = np.asarray(f(np.zeros((1, config["features"]))))[0] + 0.5
    if mode == "change":
        kwargs.update(min_change=0.25 * np.asarray(tree.output_scale), support="data")
    if mode == "band":
        kwargs.update(target_band=True, support="data")
    batch = lambda: explain(tree, states, **kwargs).objective
    single = lambda: explain(tree, states[:1], **kwargs).objective
    start = time.perf_counter()
    jax.block_until_ready(batch())
    compile_batch = time.perf_counter() - start
    jax.block_until_ready(single())
    batch_s = _timed(batch, repeats)
    single_s = _timed(single, max(repeats, 20))
    status = np.bincount(np.asarray(explain(tree, states, **kwargs).status), minlength=5)
    return {
        "benchmark": "throughput", "tree": config["name"], "mode": mode,
        "leaves": tree.num_leaves, "features": config["features"], "outputs": config["outputs"],
        "states": num_states, "candidates": "all", "compile_s": round(compile_batch, 3),
        "batch_s": round(batch_s, 4), "states_per_s": round(num_states / batch_s, 1),
        "single_state_latency_ms": round(single_s * 1e3, 3),
        "status_counts": {"ok": int(status[0]), "no_improvement": int(status[1]),
                          "infeasible": int(status[2]), "invalid_input": int(status[3]),
                          "unreachable": int(status[4])},
        "device": jax.devices()[0].device_kind, "devices": len(jax.local_devices()),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--modes", default="contrast,target")
    parser.add_argument("--host-devices", type=int, default=1,
                        help="split each batch across this many CPU devices (one per core)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "throughput.json"))
    args = parser.parse_args()
    rows = []
    for config in CONFIGS:
        for mode in args.modes.split(","):
            row = run(config, mode, args.states, args.repeats)
            print(json.dumps(row), flush=True)
            rows.append(row)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
