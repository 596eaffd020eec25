#!/usr/bin/env python
"""Fit the shipped linear model tree surrogate of the docking policy.

    python scripts/fit_docking_surrogate.py          # settings: configs/docking.yaml, surrogate:

The black box is ``policies.load("docking") ∘ views.get("docking").to_observation`` (the 8
observations -> the 5 thruster commands in N, N, rad, N, rad); the states are on-policy:
observations visited by the deterministic policy in episodes from the start distribution,
up to docking or collision (:func:`lmtcfe_jax.apps.docking_sampler`). The tree splits on
feature groups (berth pose [x̃, ỹ, ψ̃], obstacle [d_obs, ψ̃_obs], velocities [u, v, r]).
Writes lmtcfe_jax/policies/docking/surrogate.npz (FlatTree.save with the fidelity report
and names as metadata) and surrogate.txt (the printed report).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lmtcfe_jax import LinearModelTreeRegressor, fit_surrogate, policies, views  # noqa: E402
from lmtcfe_jax.apps import docking_sampler  # noqa: E402
from lmtcfe_jax.envs.vessel import ACTION_NAMES, ACTION_UNITS  # noqa: E402
from lmtcfe_jax.fidelity import FidelityReport  # noqa: E402
from lmtcfe_jax.sampling import label  # noqa: E402

DEFAULTS = {"max_leaves": 312, "seed": 0, "rounds": 2, "samples_per_round": 40000,
            "holdout": 20000, "estimator": {"feature_groups": [[0, 1, 2], [3, 4], [5, 6, 7]],
                                            "min_samples_leaf": 50}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(ROOT / "configs" / "docking.yaml"))
    p.add_argument("--out", default=str(policies.DATA_DIR / "docking"),
                   help="directory holding policy.npz; the surrogate is written there")
    args = p.parse_args(argv)
    with open(args.config) as fh:
        cfg = yaml.safe_load(fh)
    s = {**DEFAULTS, **(cfg.get("surrogate") or {})}
    out = Path(args.out)
    policy = policies.load("docking", path=out / "policy.npz")
    view = views.get("docking")
    black_box = view.black_box(policy)
    sampler = docking_sampler(policy)
    estimator = LinearModelTreeRegressor(max_leaves=int(s["max_leaves"]), **s["estimator"])
    names, units = list(ACTION_NAMES), list(ACTION_UNITS)
    t0 = time.perf_counter()
    tree, report = fit_surrogate(black_box, sampler, key=jax.random.PRNGKey(int(s["seed"])),
                                 rounds=int(s["rounds"]), samples_per_round=int(s["samples_per_round"]),
                                 holdout=int(s["holdout"]), estimator=estimator, output_names=names)
    seconds = time.perf_counter() - t0
    # Off-policy: uniform states in the tree's data box (counterfactuals leave the policy's
    # states; most such boxes' points are no real pose, see envs.docking_geometry.docking_pose_feasibility).
    lo, hi = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    rng = np.random.default_rng(int(s["seed"]))
    X_u = rng.uniform(lo, hi, (int(s["holdout"]), len(lo))).astype(np.float32)
    uniform = FidelityReport.compute(tree, X_u, label(black_box, X_u), report.leaf_counts,
                                     num_train=report.num_train, output_names=names)
    metadata = {
        "fidelity": report.to_dict(),
        "fidelity_uniform": {**uniform.to_dict(), "states": "uniform in the data box"},
        "feature_names": list(view.feature_names), "feature_units": list(view.feature_units),
        "output_names": names, "output_units": units, "view": view.name, "env": "docking",
        "black_box": "policies.load('docking') ∘ views.get('docking').to_observation",
        "sampler": "on-policy observations of the deterministic policy, episodes from the start "
                   "distribution up to docking or collision (apps.docking_sampler)",
        "fit": {**s, "seconds": round(seconds, 1)},
    }
    tree.save(out / "surrogate.npz", metadata=metadata)
    text = (f"surrogate of the docking policy (8 observations -> 5 commands), {tree.num_leaves} "
            f"leaves, fitted in {seconds:.1f} s on {report.num_train} states\n"
            f"on-policy held-out states:\n{report}\n"
            f"off-policy, uniform states in the data box:\n{uniform}\n")
    (out / "surrogate.txt").write_text(text)
    print(text, flush=True)


if __name__ == "__main__":
    main()
