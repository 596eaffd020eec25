#!/usr/bin/env python
"""Fit the shipped linear model tree surrogates of the pendulum policy, one per feature view.

    python scripts/fit_pendulum_surrogate.py             # both views of configs/pendulum.yaml
    python scripts/fit_pendulum_surrogate.py --view theta

For each view the black box is ``policy ∘ view.to_observation`` and the states are
on-policy: every state visited by the deterministic policy in episodes from the reset
distribution, in the view's coordinates. Writes lmtcfe_jax/policies/pendulum/
surrogate_<view>.npz (FlatTree.save with the fidelity report and names as metadata) and
surrogate_<view>.txt (the printed report).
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
from lmtcfe_jax.apps import pendulum_sampler  # noqa: E402
from lmtcfe_jax.fidelity import FidelityReport  # noqa: E402
from lmtcfe_jax.sampling import label  # noqa: E402


def fit_view(view_name: str, cfg: dict, out: Path) -> dict:
    s = cfg["surrogate"]
    policy = policies.load(path=out / "policy.npz")
    view = views.get(cfg["env"], view_name)
    black_box = view.black_box(policy)
    sampler = pendulum_sampler(policy, view, cfg["episode_length"])
    estimator = LinearModelTreeRegressor(max_leaves=int(s["max_leaves"]),
                                         **s.get("estimator", {}))
    t0 = time.perf_counter()
    tree, report = fit_surrogate(black_box, sampler, key=jax.random.PRNGKey(int(s["seed"])),
                                 rounds=int(s["rounds"]), samples_per_round=int(s["samples_per_round"]),
                                 holdout=int(s["holdout"]), estimator=estimator,
                                 output_names=["torque"])
    seconds = time.perf_counter() - t0
    # Off-policy: uniform states in the tree's data box (counterfactuals leave the policy's
    # states). In the xy view the uniform box holds points off the unit circle (cos² + sin²
    # != 1) that no real state maps to, so draw θ uniform there and take the box in θ̇.
    lo, hi = np.asarray(tree.data_lower), np.asarray(tree.data_upper)
    rng = np.random.default_rng(int(s["seed"]))
    if view_name == "xy":
        th = rng.uniform(-np.pi, np.pi, int(s["holdout"]))
        X_u = np.stack([np.cos(th), np.sin(th), rng.uniform(lo[2], hi[2], len(th))], -1)
        X_u = np.clip(X_u, lo, hi).astype(np.float32)
    else:
        X_u = rng.uniform(lo, hi, (int(s["holdout"]), len(lo))).astype(np.float32)
    uniform = FidelityReport.compute(tree, X_u, label(black_box, X_u), report.leaf_counts,
                                     num_train=report.num_train, output_names=["torque"])
    metadata = {
        "fidelity": report.to_dict(),
        "fidelity_uniform": {**uniform.to_dict(), "states": "uniform in the data box "
                             "(xy: θ uniform on the circle, θ̇ uniform in the box)"}, "feature_names": list(view.feature_names),
        "feature_units": list(view.feature_units), "output_names": ["torque"],
        "output_units": ["N·m"], "view": view_name, "env": cfg["env"],
        "black_box": f"policies.load('{cfg['env']}') ∘ views.get('{cfg['env']}', '{view_name}').to_observation",
        "sampler": "on-policy states of the deterministic policy, episodes from the reset distribution",
        "fit": {**{k: v for k, v in s.items() if k != "views"}, "seconds": round(seconds, 1)},
    }
    tree.save(out / f"surrogate_{view_name}.npz", metadata=metadata)
    text = (f"surrogate of the {cfg['env']} policy in view {view_name!r} "
            f"({', '.join(view.feature_names)}), fitted in {seconds:.1f} s\n"
            f"on-policy held-out states:\n{report}\n"
            f"off-policy, uniform states in the data box:\n{uniform}\n")
    (out / f"surrogate_{view_name}.txt").write_text(text)
    print(text, flush=True)
    return metadata


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(ROOT / "configs" / "pendulum.yaml"))
    p.add_argument("--out", default=str(policies.DATA_DIR / "pendulum"),
                   help="directory holding policy.npz; the surrogates are written there")
    p.add_argument("--view", action="append", help="views to fit (default: the config's)")
    args = p.parse_args(argv)
    with open(args.config) as fh:
        cfg = yaml.safe_load(fh)
    for name in args.view or cfg["surrogate"]["views"]:
        fit_view(name, cfg, Path(args.out))


if __name__ == "__main__":
    main()
