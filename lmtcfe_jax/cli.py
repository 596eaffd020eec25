"""``lmtcfe``: the command line.

    lmtcfe explain [synthetic] [--states N] [--mode contrast|target] [--config FILE] ...

The synthetic application: a built-in smooth 4-input, 2-output black box, a linear model
tree fitted to it with :func:`lmtcfe_jax.fit_surrogate`, and explanations of states drawn
uniformly from its domain, every one verified by the black box.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np
import yaml

from lmtcfe_jax.explain import Status, explain
from lmtcfe_jax.report import describe, summarise
from lmtcfe_jax.fit import LinearModelTreeRegressor
from lmtcfe_jax.sampling import fit_surrogate
from lmtcfe_jax.synthetic import make_function

SYNTHETIC_DEFAULTS = {
    "features": 4, "outputs": 2, "leaves": 128, "fit_rounds": 2, "fit_samples": 20000,
    "states": 4096, "mode": "contrast", "target": None, "num_explanations": 1,
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "seed": 0,
    "examples": 3, "out": None,
}


def load_config(path: str | None, defaults: dict) -> dict:
    """Defaults updated from a YAML mapping; unknown keys are an error."""
    config = dict(defaults)
    if path is None:
        return config
    try:
        with open(path) as fh:
            loaded = yaml.safe_load(fh) or {}
    except yaml.YAMLError as err:
        raise SystemExit(f"error: {path} is not valid YAML: {err}")
    if not isinstance(loaded, dict):
        raise SystemExit(f"error: {path} must hold a mapping of settings, got {type(loaded).__name__}")
    unknown = sorted(set(loaded) - set(defaults))
    if unknown:
        raise SystemExit(f"error: unknown keys {unknown} in {path}; known keys: {sorted(defaults)}")
    config.update(loaded)
    return config


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lmtcfe", description="Counterfactual explanations through linear model trees.")
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("explain", help="explain many states of an application in one call")
    ex.add_argument("application", nargs="?", default="synthetic", choices=["synthetic"])
    ex.add_argument("--config", help="YAML file of settings (see configs/)")
    ex.add_argument("--states", type=int)
    ex.add_argument("--mode", choices=["contrast", "target"])
    ex.add_argument("--target", type=float, nargs="+", help="target outputs Y (target mode)")
    ex.add_argument("--num-explanations", type=int, dest="num_explanations")
    ex.add_argument("--candidates", help="'all' or a number of leaves")
    ex.add_argument("--sparsity", type=float)
    ex.add_argument("--seed", type=int)
    ex.add_argument("--out", help="directory for results.npz and summary.json")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    config = load_config(args.config, SYNTHETIC_DEFAULTS)
    config.update({k: v for k, v in vars(args).items()
                   if k in SYNTHETIC_DEFAULTS and v is not None})
    candidates = config["candidates"]
    candidates = candidates if candidates == "all" else int(candidates)
    m, n = int(config["features"]), int(config["outputs"])

    black_box = jax.jit(make_function(m, n, int(config["seed"])))
    sampler = lambda key, num: jax.random.uniform(key, (num, m), minval=-1.0, maxval=1.0)
    key = jax.random.PRNGKey(int(config["seed"]))
    fit_key, state_key = jax.random.split(key)
    print(f"fitting a {config['leaves']}-leaf linear model tree to the synthetic {m}-input, {n}-output black box")
    tree, report = fit_surrogate(
        black_box, sampler, key=fit_key, rounds=int(config["fit_rounds"]),
        samples_per_round=int(config["fit_samples"]),
        estimator=LinearModelTreeRegressor(max_leaves=int(config["leaves"]), min_samples_leaf=20))
    print(report)

    states = np.asarray(sampler(state_key, int(config["states"])))
    kwargs = dict(mode=config["mode"], black_box=black_box, candidates=candidates,
                  num_explanations=int(config["num_explanations"]), alpha=float(config["alpha"]),
                  beta=float(config["beta"]), sparsity=float(config["sparsity"]))
    if config["mode"] == "target":
        target = config["target"]
        kwargs["target"] = (np.asarray(target, np.float32) if target is not None
                            else np.asarray(black_box(states[:1]))[0] + 0.5 * np.asarray(tree.output_scale) / 4)
    print(f"explaining {len(states)} states ({config['mode']} mode, candidates={candidates}) ...")
    start = time.perf_counter()
    result = jax.block_until_ready(explain(tree, states, **kwargs))
    first_call = time.perf_counter() - start
    start = time.perf_counter()
    result = jax.block_until_ready(explain(tree, states, **kwargs))
    elapsed = time.perf_counter() - start
    summary = summarise(result, elapsed, first_call)
    summary["fidelity"] = report.to_dict()
    print(json.dumps({k: v for k, v in summary.items() if k != "fidelity"}, indent=1))
    for i in np.flatnonzero(np.asarray(result.status) == Status.OK)[: int(config["examples"])]:
        print(describe(result, int(i)))
    if config["out"]:
        write_results(config["out"], result, summary)
    return 0


def write_results(out_dir: str, result, summary: dict) -> None:
    """results.npz with every array of the Explanation, and summary.json."""
    os.makedirs(out_dir, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in vars(result).items() if v is not None}
    np.savez_compressed(os.path.join(out_dir, "results.npz"), **arrays)
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    print(f"wrote {out_dir}/results.npz and {out_dir}/summary.json")


if __name__ == "__main__":
    sys.exit(main())
