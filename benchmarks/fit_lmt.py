"""Fit-speed benchmark: LinearModelTreeRegressor against linear-tree on the same data at
the same leaf count. Prints one JSON line and writes benchmarks/results/fit_lmt.json.

Data (until the pendulum and docking policy data exist): smooth synthetic multi-output
functions, 100,000 training and 20,000 held-out samples, uniform on [-1, 1]^m:
  "3x1": 3 inputs, 1 output;  "8x5": 8 inputs, 5 outputs.
linear-tree grows depth-first to max_depth, so it is fitted first and ours is then given
max_leaves equal to its leaf count (for 8x5 linear-tree runs at max_depth=8: 256 leaves,
as max_depth=9 takes too long; ours is also reported at 312 leaves). Our
wall time excludes compilation: a first fit on the same data compiles, the reported wall
time is the minimum over --repeats further fits (the 2 cores are shared: the load average
is recorded), and compile_s = first fit - that minimum.

  python benchmarks/fit_lmt.py                    # everything, linear-tree included
  python benchmarks/fit_lmt.py --skip-linear-tree # reuse linear-tree figures from the JSON
  python benchmarks/fit_lmt.py --linear-tree-cases 3x1  # rerun linear-tree on 3x1 only
  python benchmarks/fit_lmt.py --linear-tree-only # measure and record linear-tree only
"""

import argparse
import json
import os
import time

import jax
import numpy as np
from sklearn.metrics import r2_score

from lmtcfe_jax.fit import LinearModelTreeRegressor

RESULTS = os.path.join(os.path.dirname(__file__), "results", "fit_lmt.json")
NUM_TRAIN, NUM_TEST = 100_000, 20_000


def synthetic(name, num, seed):
    """Smooth nonlinear maps of [-1, 1]^m: (num, m) states, (num, n) outputs."""
    rng = np.random.default_rng(seed)
    if name == "3x1":
        X = rng.uniform(-1, 1, size=(num, 3))
        Y = np.sin(2 * X[:, 0]) * np.cos(1.5 * X[:, 1]) + 0.5 * X[:, 2] ** 2 - 0.3 * X[:, 0] * X[:, 2]
        return X, Y[:, None]
    X = rng.uniform(-1, 1, size=(num, 8))
    W = np.random.default_rng(123).normal(size=(8, 5)) / np.sqrt(8)
    H = X @ W
    Y = np.tanh(2 * H) + 0.3 * np.sin(3 * X[:, :5]) * X[:, 3:8] + 0.2 * X[:, [1, 2, 3, 4, 0]] ** 2
    return X, Y


def fit_linear_tree(X, Y, Xt, Yt, max_depth, min_samples_leaf):
    from lineartree import LinearTreeRegressor
    from sklearn.linear_model import LinearRegression
    model = LinearTreeRegressor(LinearRegression(), max_depth=max_depth,
                                min_samples_leaf=min_samples_leaf)
    t = time.perf_counter()
    model.fit(X, Y if Y.shape[1] > 1 else Y[:, 0])
    wall = time.perf_counter() - t
    pred = model.predict(Xt).reshape(len(Xt), -1)
    return {"wall_s": wall, "leaves": len(model._leaves), "r2": r2_score(Yt, pred),
            "load_avg_1min_at_end": os.getloadavg()[0], "rerun": True,
            "settings": {"base_estimator": "LinearRegression()", "max_depth": max_depth,
                         "min_samples_leaf": min_samples_leaf, "max_bins": model.max_bins}}


def fit_ours(X, Y, Xt, Yt, leaves, repeats, **params):
    model = LinearModelTreeRegressor(max_leaves=leaves, **params)
    jax.clear_caches()  # so that the first fit compiles, as in a fresh process
    t = time.perf_counter()
    model.fit(X, Y)  # compiles
    first = time.perf_counter() - t
    load = os.getloadavg()[0]
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        model.fit(X, Y)
        walls.append(time.perf_counter() - t)
    wall = min(walls)
    return {"wall_s": wall, "wall_s_all": walls, "compile_s": max(first - wall, 0.0),
            "leaves": model.n_leaves_, "depth": model.depth_, "r2": r2_score(Yt, model.predict(Xt)),
            "load_avg_1min": [load, os.getloadavg()[0]],
            "settings": {"max_leaves": leaves, **model.get_params()}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--linear-tree-cases", nargs="*", default=None,
                        help="rerun linear-tree on these cases only, reuse the rest from " + RESULTS)
    parser.add_argument("--skip-linear-tree", action="store_true",
                        help="reuse the linear-tree figures recorded in " + RESULTS)
    parser.add_argument("--linear-tree-only", action="store_true",
                        help="measure linear-tree only and record it (it takes minutes)")
    parser.add_argument("--repeats", type=int, default=5, help="timed fits of ours (min reported)")
    args = parser.parse_args()
    previous = {}
    if args.skip_linear_tree:
        args.linear_tree_cases = []
    from importlib.util import find_spec
    if args.linear_tree_cases != [] and find_spec("lineartree") is None:
        parser.error("linear-tree is not installed (it needs scikit-learn < 1.6): "
                     "pip install -e '.[peers]' (or '.[bench]'), or --skip-linear-tree to reuse "
                     "the linear-tree figures recorded in " + RESULTS)
    if args.linear_tree_cases is not None:
        with open(RESULTS) as fh:
            previous = json.load(fh)
    cases = {"3x1": dict(max_depth=8, min_samples_leaf=20),
             "8x5": dict(max_depth=8, min_samples_leaf=20)}
    result = {"train_samples": NUM_TRAIN, "test_samples": NUM_TEST, "cpus": os.cpu_count(),
              "cases": {}}
    for name, lt_settings in cases.items():
        X, Y = synthetic(name, NUM_TRAIN, 0)
        Xt, Yt = synthetic(name, NUM_TEST, 1)
        if args.linear_tree_cases is not None and name not in args.linear_tree_cases:
            lt = {**previous["cases"][name]["linear_tree"], "rerun": False}
        else:
            lt = fit_linear_tree(X, Y, Xt, Yt, **lt_settings)
        if args.linear_tree_only:
            result["cases"][name] = {"inputs": X.shape[1], "outputs": Y.shape[1], "linear_tree": lt}
            print(name, json.dumps(lt, default=float), flush=True)
            continue
        case = {"inputs": X.shape[1], "outputs": Y.shape[1], "linear_tree": lt}
        if "leaves" in lt:  # else linear-tree was stopped unfinished: wall_s is a lower bound
            ours = fit_ours(X, Y, Xt, Yt, lt["leaves"], args.repeats, min_samples_leaf=20,
                            n_thresholds=64)
            case.update(ours=ours, speedup=lt["wall_s"] / ours["wall_s"],
                        r2_difference=ours["r2"] - lt["r2"])
        if name == "8x5":
            case["ours_312_leaves"] = fit_ours(X, Y, Xt, Yt, 312, args.repeats, min_samples_leaf=20,
                                               n_thresholds=64)
        result["cases"][name] = case
    with open(RESULTS, "w") as fh:
        json.dump(result, fh, indent=1, default=float)
    print(json.dumps(result, default=float))


if __name__ == "__main__":
    main()
