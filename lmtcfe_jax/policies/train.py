"""Training, export and evaluation of the shipped PPO policies (scripts/train_pendulum.py,
scripts/train_docking.py).

Nothing here runs at import time; brax's PPO is imported only when training.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from lmtcfe_jax import envs
from lmtcfe_jax.policies import io

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def network_factory(network_cfg: dict[str, Any]):
    """brax ``make_ppo_networks`` with the configured layer sizes and activation."""
    from brax.training.agents.ppo import networks as ppo_networks

    from lmtcfe_jax.policies.networks import ACTIVATIONS
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(network_cfg["policy_hidden_layer_sizes"]),
        value_hidden_layer_sizes=tuple(network_cfg["value_hidden_layer_sizes"]),
        activation=ACTIVATIONS[network_cfg.get("activation", "swish")])


def make_env(cfg: dict[str, Any]):
    """The config's environment: ``envs.make(cfg["env"])``, with ``harbour=cfg["harbour"]``
    when the config has a harbour section (docking)."""
    kwargs = {"harbour": cfg["harbour"]} if "harbour" in cfg else {}
    return envs.make(cfg["env"], **kwargs)


def train_ppo(cfg: dict[str, Any], progress: Callable[[str], None] = print,
              on_params: Callable[[int, Any], None] | None = None, history: list | None = None):
    """Run ``brax.training.agents.ppo.train`` with ``cfg["ppo"]``.

    Returns (make_policy, params, metrics, seconds, history); params are brax's
    (normalizer, policy, value) parameters. The env's own metrics (e.g. the docking env's
    ``success`` and ``collision``, per eval episode) are recorded and printed too.
    ``on_params(step, params)``, when given, is called with the parameters at every
    evaluation (e.g. to export the latest policy while a long run goes on), before that
    evaluation's ``progress``; ``history``, when given, is the list the evaluation rows are
    appended to (so that a caller stopping the run from ``progress`` keeps them).

    Needs the training stack, ``pip install 'lmtcfe-jax[train]'`` (brax 0.14.2 on jax 0.9.2);
    without it (brax absent, or a jax whose API brax's PPO no longer finds) this raises an
    ImportError saying so before anything runs."""
    import contextlib
    import io as _io

    install = ("install the training stack: pip install 'lmtcfe-jax[train]' (from a checkout: "
               "pip install -e '.[train]'), i.e. brax 0.14.2, jax 0.9.2, jaxlib 0.9.2, "
               "flax 0.12.6, e.g. in a virtual environment of its own")
    try:
        with contextlib.redirect_stdout(_io.StringIO()):  # mujoco's "Failed to import warp" lines
            from brax.training.agents.ppo import train as ppo
    except ImportError as err:
        raise ImportError(f"PPO training needs brax ({err}); {install}") from err
    if not hasattr(jax, "device_put_replicated"):  # removed in jax 0.10
        raise ImportError(f"brax's PPO calls jax.device_put_replicated, which jax {jax.__version__} "
                          f"no longer has (removed in jax 0.10); {install}")

    env = make_env(cfg)
    history = [] if history is None else history
    start = time.perf_counter()

    def progress_fn(step, metrics):
        row = {"step": int(step), "seconds": round(time.perf_counter() - start, 1)}
        for k in ("eval/episode_reward", "eval/episode_reward_std"):
            if k in metrics:
                row[k.split("/")[-1]] = float(metrics[k])
        extra = ""
        for k in sorted(metrics):
            name = k.removeprefix("eval/episode_")
            if k.startswith("eval/episode_") and not k.endswith("_std") and name != "reward":
                row[name] = float(metrics[k])
                extra += f"  {name} {row[name]:.3f}"
        history.append(row)
        progress(f"step {row['step']:>9,d}  {row['seconds']:7.1f} s  "
                 f"eval return {row.get('episode_reward', float('nan')):8.2f} "
                 f"± {row.get('episode_reward_std', float('nan')):.2f}{extra}")

    make_policy, params, metrics = ppo.train(
        environment=env, episode_length=int(cfg["episode_length"]), seed=int(cfg["seed"]),
        network_factory=network_factory(cfg["network"]), progress_fn=progress_fn,
        **({"policy_params_fn": lambda step, _, params: on_params(int(step), params)}
           if on_params is not None else {}),
        **cfg["ppo"])
    return make_policy, params, metrics, time.perf_counter() - start, history


def export_policy(path, params, cfg: dict[str, Any], extra: dict[str, Any] | None = None) -> None:
    """Write brax PPO params (normalizer, policy, value) as a policy file (io.save_policy)."""
    env = make_env(cfg)
    normalizer = params[0]
    norm = None
    if cfg["ppo"].get("normalize_observations", False):
        norm = (np.asarray(normalizer.mean), np.asarray(normalizer.std))
    if hasattr(env, "action_scale"):  # one scale per action (docking: N, N, rad, N, rad)
        scale, units = [float(a) for a in env.action_scale], list(env.action_units)
    else:  # the pendulum: one torque scale
        scale, units = env.max_torque, "N·m"
    desc = {
        "env": cfg["env"], "obs_size": env.observation_size, "action_size": env.action_size,
        "action_scale": scale, "action_units": units,
        "hidden_layer_sizes": list(cfg["network"]["policy_hidden_layer_sizes"]),
        "activation": cfg["network"].get("activation", "swish"),
        "distribution": "tanh_normal",
        "deterministic_action": "action_scale * tanh(mean), mean = first action_size outputs "
                                "of the MLP on (obs - normalizer/mean) / normalizer/std",
        "observation_names": list(getattr(env, "observation_names",
                                          ["cos_theta", "sin_theta", "theta_dot"])),
        **(extra or {}),
    }
    io.save_policy(path, desc, jax.device_get(params[1]), norm)


def rollout_returns(policy: Callable, key: jax.Array, episodes: int, name: str = "pendulum",
                    episode_length: int | None = None):
    """Undiscounted returns of ``episodes`` episodes of the deterministic ``policy``
    (obs (B, 3) -> torque (B, 1) N·m) from the reset distribution, in the JAX env.

    Returns (returns (episodes,), initial states (episodes, 2) θ, θ̇)."""
    env = envs.make(name)
    T = envs.EPISODE_LENGTHS[name] if episode_length is None else episode_length

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))
        init = jnp.stack([state.pipeline_state.theta, state.pipeline_state.theta_dot], -1)

        def body(state, _):
            torque = policy(state.obs)
            state = jax.vmap(env.step_torque)(state, torque)
            return state, state.reward

        _, rewards = jax.lax.scan(body, state, None, length=T)
        return rewards.sum(0), init

    returns, init = run(key)
    return np.asarray(returns, np.float64), np.asarray(init, np.float64)


def gymnasium_returns(policy: Callable, initial_states, episode_length: int = 200):
    """Returns of ``policy`` in gymnasium's Pendulum-v1 (through its TimeLimit) from the given
    (θ, θ̇) initial states, set directly in ``env.unwrapped.state``."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    f = jax.jit(policy)
    out = []
    for i, (th, thdot) in enumerate(np.asarray(initial_states, np.float64)):
        env.reset(seed=i)
        env.unwrapped.state = np.array([th, thdot])
        obs = np.array([np.cos(th), np.sin(th), thdot], np.float32)
        total, steps = 0.0, 0
        while True:
            torque = np.asarray(f(obs[None]), np.float32)[0]
            obs, reward, terminated, truncated, _ = env.step(torque)
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
        assert steps == episode_length, steps
        out.append(total)
    env.close()
    return np.asarray(out)


def script_arguments(name: str, description: str) -> argparse.ArgumentParser:
    """The options the training scripts share: --config (configs/<name>.yaml), --out (the
    shipped policy's folder), --timesteps, --evaluate-only."""
    from lmtcfe_jax import policies

    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(CONFIG_DIR / f"{name}.yaml"))
    p.add_argument("--out", default=str(policies.DATA_DIR / name),
                   help="directory for policy.npz, training.json, evaluation.json")
    p.add_argument("--timesteps", type=int, default=None, help="override ppo.num_timesteps")
    p.add_argument("--evaluate-only", action="store_true")
    return p


def script_config(args: argparse.Namespace) -> tuple[dict[str, Any], Path]:
    """The config file with ``--timesteps`` applied, and the output folder (created)."""
    with open(args.config) as fh:
        cfg = yaml.safe_load(fh)
    if args.timesteps is not None:
        cfg["ppo"]["num_timesteps"] = args.timesteps
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return cfg, out


def save_trained(out: Path, params, cfg: dict[str, Any], settings: dict[str, Any], seconds: float,
                 history: list) -> None:
    """policy.npz (with the settings) and training.json (settings, time, history, machine)."""
    export_policy(out / "policy.npz", params, cfg, extra={"training": settings})
    with open(out / "training.json", "w") as fh:
        json.dump({**settings, "train_seconds": round(seconds, 1), "history": history,
                   "machine": f"{platform.machine()}, {jax.device_count()} {jax.default_backend()} device(s)",
                   "versions": {"jax": jax.__version__}}, fh, indent=1)
