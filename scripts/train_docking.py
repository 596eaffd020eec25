#!/usr/bin/env python
"""Train the docking PPO policy with brax and ship it inside the package.

    python scripts/train_docking.py                   # train (configs/docking.yaml), export, evaluate
    python scripts/train_docking.py --timesteps 2000000 --out /tmp/dock   # a short trial
    python scripts/train_docking.py --evaluate-only   # re-evaluate the shipped weights

Training stops at ppo.num_timesteps or, at the first evaluation after max_train_minutes of
wall clock (the config's; --max-minutes), with the weights of that evaluation.

Writes lmtcfe_jax/policies/docking/policy.npz (flat arrays + JSON description, no pickle),
training.json (settings, time, eval history) and evaluation.json (success rate, collision
rate, final distance of the deterministic policy over ``evaluation.episodes`` episodes from
the start distribution, next to a random policy's from the same starts; and whether the
policy stays docked when docking does not end the episode).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lmtcfe_jax import policies  # noqa: E402
from lmtcfe_jax.envs import docking  # noqa: E402
from lmtcfe_jax.policies import train  # noqa: E402


class TimeUp(Exception):
    """The wall-clock cap (max_train_minutes) was reached at an evaluation."""


def summarise(r: dict) -> dict:
    n = len(r["success"])
    docked = r["success"] > 0
    return {
        "episodes": n,
        "success_rate": float(docked.mean()), "collision_rate": float((r["collision"] > 0).mean()),
        "timeout_rate": float(((r["success"] == 0) & (r["collision"] == 0)).mean()),
        "mean_final_distance_m": float(r["final_distance"].mean()),
        "median_final_distance_m": float(np.median(r["final_distance"])),
        "mean_final_heading_error_deg": float(np.degrees(r["final_heading_error"]).mean()),
        "mean_final_speed_m_s": float(r["final_speed"].mean()),
        "mean_steps_to_dock": float(r["steps"][docked].mean()) if docked.any() else None,
    }


def hold_check(env, policy, key, episodes: int, steps: int) -> dict:
    """The same starts with docking *not* ending the episode: does the policy stay docked?
    Runs ``steps`` steps regardless of docking or collision."""
    @jax.jit
    def run(key):
        s = jax.vmap(env.reset)(jax.random.split(key, episodes))

        def body(c, _):
            s, hit = c
            n = jax.vmap(env.step_command)(s, policy(s.obs))
            docked, col = jax.vmap(env.status)(n.pipeline_state)
            return (n, jnp.maximum(hit, col)), docked

        (s, hit), docked = jax.lax.scan(body, (s, jnp.zeros(episodes)), None, length=steps)
        d, psi, _ = jax.vmap(env.berth_error)(s.pipeline_state.eta)
        return d, psi, hit, docked, s.pipeline_state.nu

    d, psi, hit, docked, nu = map(np.asarray, run(key))
    tol = env.success_tol
    return {
        "episodes": episodes, "seconds": steps * env.dt,
        "docked_at_end_rate": float(docked[-1].mean()),
        "within_position_heading_tolerance_at_end_rate": float(
            ((d <= tol["distance"]) & (np.abs(psi) <= tol["heading"])).mean()),
        "docked_fraction_of_last_quarter": float(docked[-steps // 4:].mean()),
        "ever_collided_rate": float(hit.mean()),
        "mean_final_distance_m": float(d.mean()),
        "mean_final_speed_m_s": float(np.linalg.norm(nu[:, :2], axis=1).mean()),
    }


def evaluate(out: Path, cfg: dict) -> dict:
    env = train.make_env(cfg)
    policy = policies.load(path=out / "policy.npz")
    ev = cfg["evaluation"]
    key = jax.random.PRNGKey(int(ev["seed"]))
    t0 = time.perf_counter()
    res = docking.evaluate(env, lambda obs, k: policy(obs), key, int(ev["episodes"]),
                           cfg["episode_length"])
    seconds = time.perf_counter() - t0
    rnd = docking.evaluate(env, docking.random_command(env), key, int(ev["episodes"]),
                           cfg["episode_length"])
    assert np.allclose(res["initial_eta"], rnd["initial_eta"])  # same starts
    tol = env.success_tol
    record = {
        "env": f"docking ({cfg['episode_length']} steps of {env.dt} s)",
        "policy": "deterministic: (14, 25, pi/2, 25, pi/2) * tanh(mean) (N, N, rad, N, rad)",
        "seed": int(ev["seed"]),
        "success_definition": (f"within {tol['distance']} m and {np.degrees(tol['heading']):.0f} deg "
                               f"of the berth pose, speed <= {tol['speed']} m/s, |r| <= "
                               f"{tol['yaw_rate']} rad/s, no collision (ends the episode)"),
        "trained": summarise(res),
        "random": {"policy": "actions uniform in [-1, 1]^5 each step", **summarise(rnd)},
        "per_episode": {
            "initial_eta": res["initial_eta"].round(4).tolist(),
            "success": res["success"].astype(int).tolist(),
            "collision": res["collision"].astype(int).tolist(),
            "final_distance": res["final_distance"].round(4).tolist(),
        },
        "rollout_seconds_including_compile": round(seconds, 2),
    }
    record["hold_without_termination"] = hold_check(env, policy, key, int(ev["episodes"]),
                                                    int(cfg["episode_length"]))
    with open(out / "evaluation.json", "w") as fh:
        json.dump(record, fh, indent=1)
    for name in ("trained", "random"):
        s = record[name]
        print(f"{name:>8}: success {s['success_rate']:.1%}  collision {s['collision_rate']:.1%}  "
              f"timeout {s['timeout_rate']:.1%}  mean final distance {s['mean_final_distance_m']:.2f} m  "
              f"({s['episodes']} episodes)", flush=True)
    h = record["hold_without_termination"]
    print(f"    hold: docking not ending the episode, docked after {h['seconds']:.0f} s in "
          f"{h['docked_at_end_rate']:.1%} of the episodes (ever collided {h['ever_collided_rate']:.1%})",
          flush=True)
    return record


def main(argv=None) -> None:
    p = train.script_arguments("docking", __doc__)
    p.add_argument("--num-evals", type=int, default=None, help="override ppo.num_evals")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop at the first evaluation after this many minutes of training "
                        "(default max_train_minutes of the config) and keep those weights")
    args = p.parse_args(argv)
    cfg, out = train.script_config(args)
    if args.num_evals is not None:
        cfg["ppo"]["num_evals"] = args.num_evals
    if not args.evaluate_only:
        print(f"PPO on {cfg['env']}: {cfg['ppo']}", flush=True)
        settings = {"seed": cfg["seed"], "episode_length": cfg["episode_length"],
                    "network": cfg["network"], "ppo": cfg["ppo"], "harbour": cfg["harbour"]}

        latest, history, t0 = {}, [], time.perf_counter()
        limit = 60.0 * float(args.max_minutes if args.max_minutes is not None
                             else cfg.get("max_train_minutes", 1e9))

        def snapshot(step, params):
            latest.update(step=step, params=params)

        def progress(line):
            print(line, flush=True)
            if time.perf_counter() - t0 > limit and latest["step"] < cfg["ppo"]["num_timesteps"]:
                raise TimeUp

        try:
            _, params, _, seconds, _ = train.train_ppo(cfg, progress=progress, on_params=snapshot,
                                                       history=history)
            steps = int(cfg["ppo"]["num_timesteps"])
        except ImportError as err:  # no training stack (brax PPO on jax < 0.10): say what to install
            sys.exit(f"train_docking.py: {err}")
        except TimeUp:  # keep the weights of the last evaluation
            params, steps, seconds = latest["params"], int(latest["step"]), time.perf_counter() - t0
            print(f"stopped at the {limit / 60:.0f}-minute cap after {steps:,d} env steps", flush=True)
        print(f"trained in {seconds:.1f} s", flush=True)
        settings["env_steps_trained"] = steps
        train.save_trained(out, params, cfg, settings, seconds, history)
    evaluate(out, cfg)


if __name__ == "__main__":
    main()
