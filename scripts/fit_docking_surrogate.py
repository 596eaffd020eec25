#!/usr/bin/env python
"""Fit the shipped linear model tree surrogates of the docking policy, one per feature view.

    python scripts/fit_docking_surrogate.py              # the views of configs/docking.yaml, surrogate:
    python scripts/fit_docking_surrogate.py --view pose

For each view the black box is ``policies.load("docking") ∘ view.to_observation`` (the
view's features -> the 5 thruster commands in N, N, rad, N, rad); the states are on-policy:
observations visited by the deterministic policy in episodes from the start distribution,
up to docking or collision (:func:`lmtcfe_jax.apps.docking_sampler`), in the view's
features (``view.from_observation``). The tree splits on the view's feature groups
(``surrogate.feature_groups``: obs view berth pose [x̃, ỹ, ψ̃], obstacle [d_obs, ψ̃_obs],
velocities [u, v, r]; pose view pose [x̃, ỹ, ψ̃], velocities [u, v, r]); every other
setting is shared. Writes lmtcfe_jax/policies/docking/surrogate.npz (view obs) or
surrogate_<view>.npz (FlatTree.save with the fidelity report and names as metadata;
:func:`lmtcfe_jax.policies.surrogate_path`) and the printed report next to it (.txt).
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

from lmtcfe_jax import LinearModelTreeRegressor, envs, fit_surrogate, policies, views  # noqa: E402
from lmtcfe_jax.apps import docking_sampler  # noqa: E402
from lmtcfe_jax.envs.docking_geometry import docking_pose_clearance  # noqa: E402
from lmtcfe_jax.envs.vessel import ACTION_NAMES, ACTION_UNITS  # noqa: E402
from lmtcfe_jax.fidelity import FidelityReport  # noqa: E402
from lmtcfe_jax.sampling import label  # noqa: E402

DEFAULTS = {"views": ["obs"], "max_leaves": 312, "seed": 0, "rounds": 2, "samples_per_round": 40000,
            "holdout": 20000, "estimator": {"min_samples_leaf": 50},
            "feature_groups": {"obs": [[0, 1, 2], [3, 4], [5, 6, 7]], "pose": [[0, 1, 2], [3, 4, 5]]}}


def fit_view(view_name: str, s: dict, out: Path) -> dict:
    """Fit, report and save the surrogate in view ``view_name`` with settings ``s``."""
    policy = policies.load("docking", path=out / "policy.npz")
    view = views.get("docking", view_name)
    black_box = view.black_box(policy)
    observations = docking_sampler(policy)

    def sampler(key, num):
        return np.asarray(view.from_observation(observations(key, num)), np.float32)

    estimator_kwargs = {**s["estimator"], "feature_groups": s["feature_groups"][view_name]}
    estimator = LinearModelTreeRegressor(max_leaves=int(s["max_leaves"]), **estimator_kwargs)
    names, units = list(ACTION_NAMES), list(ACTION_UNITS)
    t0 = time.perf_counter()
    tree, report = fit_surrogate(black_box, sampler, key=jax.random.PRNGKey(int(s["seed"])),
                                 rounds=int(s["rounds"]), samples_per_round=int(s["samples_per_round"]),
                                 holdout=int(s["holdout"]), estimator=estimator, output_names=names)
    seconds = time.perf_counter() - t0
    # Off-policy: uniform states in the tree's data box (counterfactuals leave the policy's
    # states). In the obs view most such points are no real pose (see
    # envs.docking_geometry.docking_pose_feasibility); in the pose view every one is, though
    # some put the hull into a wall or obstacle (counted: docking_pose_clearance).
    lo, hi = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    rng = np.random.default_rng(int(s["seed"]))
    X_u = rng.uniform(lo, hi, (int(s["holdout"]), len(lo))).astype(np.float32)
    uniform = FidelityReport.compute(tree, X_u, label(black_box, X_u), report.leaf_counts,
                                     num_train=report.num_train, output_names=names)
    if view_name == "pose":
        clear = float(np.mean(np.asarray(docking_pose_clearance(envs.make("docking"), X_u)[1])))
        states = f"uniform in the data box (real poses; {clear:.1%} with the hull clear of obstacles)"
    else:
        states = "uniform in the data box"   # most of them no real pose
    metadata = {
        "fidelity": report.to_dict(),
        "fidelity_uniform": {**uniform.to_dict(), "states": states},
        "feature_names": list(view.feature_names), "feature_units": list(view.feature_units),
        "output_names": names, "output_units": units, "view": view.name, "env": "docking",
        "black_box": f"policies.load('docking') ∘ views.get('docking', '{view.name}').to_observation",
        "sampler": "on-policy observations of the deterministic policy, episodes from the start "
                   "distribution up to docking or collision (apps.docking_sampler), "
                   "in the view's features (view.from_observation)",
        "fit": {**{k: v for k, v in s.items() if k not in ("views", "feature_groups", "estimator")},
                "estimator": estimator_kwargs, "seconds": round(seconds, 1)},
    }
    path = out / policies.surrogate_path("docking", view_name).name
    tree.save(path, metadata=metadata)
    text = (f"surrogate of the docking policy in view {view.name!r} ({view.num_features} features: "
            f"{', '.join(view.feature_names)} -> 5 commands), {tree.num_leaves} leaves, fitted in "
            f"{seconds:.1f} s on {report.num_train} states\n"
            f"on-policy held-out states:\n{report}\n"
            f"off-policy, {states}:\n{uniform}\n")
    path.with_suffix(".txt").write_text(text)
    print(text, flush=True)
    return metadata


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(ROOT / "configs" / "docking.yaml"))
    p.add_argument("--out", default=str(policies.DATA_DIR / "docking"),
                   help="directory holding policy.npz; the surrogates are written there")
    p.add_argument("--view", action="append", choices=views.names("docking"),
                   help="views to fit (repeatable; default: the config's surrogate.views)")
    args = p.parse_args(argv)
    with open(args.config) as fh:
        cfg = yaml.safe_load(fh)
    s = {**DEFAULTS, **(cfg.get("surrogate") or {})}
    for name in args.view or s["views"]:
        fit_view(name, s, Path(args.out))


if __name__ == "__main__":
    main()
