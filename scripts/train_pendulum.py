#!/usr/bin/env python
"""Train the pendulum PPO policy with brax and ship it inside the package.

    python scripts/train_pendulum.py                   # train (configs/pendulum.yaml), export, evaluate
    python scripts/train_pendulum.py --evaluate-only   # re-evaluate the shipped weights

Writes lmtcfe_jax/policies/pendulum/policy.npz (flat arrays + JSON description, no pickle),
training.json (settings, time, eval history) and evaluation.json (mean return of the
deterministic policy over 100 episodes in the JAX env, and a gymnasium cross-check).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lmtcfe_jax import policies  # noqa: E402
from lmtcfe_jax.policies import train  # noqa: E402


def evaluate(out: Path, cfg: dict) -> dict:
    policy = policies.load(path=out / "policy.npz")
    ev = cfg["evaluation"]
    t0 = time.perf_counter()
    returns, init = train.rollout_returns(policy, jax.random.PRNGKey(ev["seed"]), ev["episodes"],
                                          cfg["env"], cfg["episode_length"])
    seconds = time.perf_counter() - t0
    k = int(ev["gymnasium_episodes"])
    gym_returns = train.gymnasium_returns(policy, init[:k], cfg["episode_length"])
    record = {
        "env": "pendulum (pure-JAX port of gymnasium Pendulum-v1, 200-step episodes)",
        "policy": "deterministic: 2 * tanh(mean) N·m",
        "episodes": int(ev["episodes"]), "seed": int(ev["seed"]),
        "mean_return": float(returns.mean()), "std_return": float(returns.std()),
        "min_return": float(returns.min()), "max_return": float(returns.max()),
        "median_return": float(np.median(returns)),
        "returns": [round(float(r), 4) for r in returns],
        "gymnasium_crosscheck": {
            "episodes": k, "initial_states_theta_thetadot": init[:k].round(6).tolist(),
            "jax_returns": [float(r) for r in returns[:k]],
            "gymnasium_returns": [float(r) for r in gym_returns],
            "max_abs_difference": float(np.abs(gym_returns - returns[:k]).max()),
        },
        "rollout_seconds_including_compile": round(seconds, 2),
    }
    with open(out / "evaluation.json", "w") as fh:
        json.dump(record, fh, indent=1)
    print(f"evaluation over {record['episodes']} episodes: mean return {record['mean_return']:.2f} "
          f"± {record['std_return']:.2f} (min {record['min_return']:.2f}, max {record['max_return']:.2f})")
    print(f"gymnasium cross-check ({k} episodes): max |Δ return| "
          f"{record['gymnasium_crosscheck']['max_abs_difference']:.3g}")
    return record


def main(argv=None) -> None:
    args = train.script_arguments("pendulum", __doc__).parse_args(argv)
    cfg, out = train.script_config(args)
    if not args.evaluate_only:
        print(f"PPO on {cfg['env']}: {cfg['ppo']}", flush=True)
        try:
            _, params, _, seconds, history = train.train_ppo(cfg, progress=lambda s: print(s, flush=True))
        except ImportError as err:  # no training stack (brax PPO on jax < 0.10): say what to install
            sys.exit(f"train_pendulum.py: {err}")
        print(f"trained in {seconds:.1f} s", flush=True)
        settings = {"seed": cfg["seed"], "episode_length": cfg["episode_length"],
                    "network": cfg["network"], "ppo": cfg["ppo"]}
        train.save_trained(out, params, cfg, settings, seconds, history)
    evaluate(out, cfg)


if __name__ == "__main__":
    main()
