"""Installing and importing: a quiet ``import lmtcfe_jax`` with lazy subpackages, envs that
stand without brax, and the training stack's error where brax's PPO cannot run.

The import checks run in a fresh interpreter (subprocess), as a user's program would."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAZY = ("apps", "envs", "feasibility", "policies", "views")
# Not imported by ``import lmtcfe_jax`` itself: these pull in the envs (and brax, where
# installed) or the applications.
HEAVY = ("apps", "envs", "policies")


def _run(code: str, timeout: float = 300) -> tuple[dict, subprocess.CompletedProcess]:
    """Run ``code`` in a fresh interpreter from the checkout; it prints one ``RESULT {json}``
    line last. Returns (that JSON, the completed process)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-4000:]
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("RESULT "), proc.stdout[-2000:]
    return json.loads(last[len("RESULT "):]), proc


def test_import_is_quiet_and_subpackages_resolve_lazily():
    result, proc = _run(f"""
        import json, sys
        import lmtcfe_jax
        lazy = {LAZY!r}
        eager = sorted(n for n in lazy if "lmtcfe_jax." + n in sys.modules)
        mods = {{n: getattr(lmtcfe_jax, n) for n in lazy}}
        env = lmtcfe_jax.envs.make("pendulum")
        try:
            lmtcfe_jax.no_such_module
            missing = "no error"
        except AttributeError as err:
            missing = str(err)
        print("RESULT " + json.dumps({{
            "eager": eager,
            "same": all(mods[n] is sys.modules["lmtcfe_jax." + n] for n in lazy),
            "names": [mods[n].__name__ for n in lazy],
            "in_dir": all(n in dir(lmtcfe_jax) for n in lazy),
            "missing": missing, "env": type(env).__name__,
            "brax_imported": "brax" in sys.modules}}))
    """)
    # mujoco (under brax) prints "Failed to import warp" lines where warp is absent
    assert "warp" not in proc.stdout.lower() and "warp" not in proc.stderr.lower(), (proc.stdout, proc.stderr)
    assert len(proc.stdout.strip().splitlines()) == 1, proc.stdout  # nothing but our line
    assert not set(result["eager"]) & set(HEAVY), result["eager"]
    assert result["same"] and result["in_dir"]
    assert result["names"] == [f"lmtcfe_jax.{n}" for n in LAZY]
    assert "no_such_module" in result["missing"]
    assert result["env"] == "PendulumEnv"


def test_envs_policies_and_explain_stand_without_brax():
    """brax blocked (as if not installed): the envs step and reset, the shipped policy loads
    and acts, and a FlatTree explains, with no brax module imported."""
    result, proc = _run("""
        import json, sys
        sys.modules["brax"] = None  # import brax -> ModuleNotFoundError; find_spec -> None
        import jax, jax.numpy as jnp, numpy as np
        import lmtcfe_jax
        from lmtcfe_jax import envs, policies
        from lmtcfe_jax.envs.base import PureJaxEnv, State
        out = {}
        for name, act in (("pendulum", 1), ("docking", 5)):
            env = envs.make(name)
            s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 4))
            s = jax.jit(jax.vmap(env.step))(s, jnp.full((4, act), 0.3))
            out[name] = [isinstance(env, PureJaxEnv), isinstance(s, State), list(s.obs.shape)]
        policy = policies.load("pendulum")
        out["policy"] = list(np.asarray(policy(jnp.zeros((2, 3)))).shape)
        tree, _ = policies.load_surrogate("pendulum", "xy")
        out["tree_leaves"] = int(tree.num_leaves)
        out["brax_modules"] = sorted(m for m, v in sys.modules.items()
                                     if m.split(".")[0] == "brax" and v is not None)
        print("RESULT " + json.dumps(out))
    """)
    assert result["pendulum"] == [True, True, [4, 3]]
    assert result["docking"] == [True, True, [4, 8]]
    assert result["policy"] == [2, 1]
    assert result["tree_leaves"] > 1
    assert result["brax_modules"] == []
    assert "warp" not in proc.stdout.lower() + proc.stderr.lower()


def _brax_ppo_runs() -> str | None:
    """None where brax's PPO can run here, else why not."""
    import jax
    try:
        import brax.training.agents.ppo.train  # noqa: F401
    except ImportError as err:
        return f"brax's PPO is not installed ({err}): the [train] extra"
    if not hasattr(jax, "device_put_replicated"):
        return f"brax's PPO needs jax < 0.10 (jax.device_put_replicated), this is jax {jax.__version__}"
    return None


def _tiny_cfg():
    import yaml
    with open(ROOT / "configs" / "pendulum.yaml") as fh:
        cfg = yaml.safe_load(fh)
    cfg["ppo"].update(num_timesteps=2 * 8 * 16 * 10, num_evals=2, num_eval_envs=8, num_envs=16,
                      batch_size=16, num_minibatches=2, unroll_length=10,
                      num_updates_per_batch=1)
    cfg["episode_length"] = 20
    return cfg


def test_train_ppo_without_the_training_stack_says_what_to_install():
    why = _brax_ppo_runs()
    if why is None:
        pytest.skip("the training stack is installed here (brax's PPO runs): "
                    "test_train_ppo_smoke covers it")
    from lmtcfe_jax.policies import train
    with pytest.raises(ImportError, match=r"lmtcfe-jax\[train\]"):
        train.train_ppo(_tiny_cfg())


def test_train_ppo_smoke(tmp_path):
    """A few PPO iterations on the pendulum with the training stack ([train]), and the export."""
    why = _brax_ppo_runs()
    if why is not None:
        pytest.skip(why)
    from lmtcfe_jax import policies
    from lmtcfe_jax.policies import train
    cfg = _tiny_cfg()
    rows = []
    _, params, _, seconds, history = train.train_ppo(cfg, progress=rows.append)
    assert history and len(rows) == len(history) and seconds > 0
    train.export_policy(tmp_path / "policy.npz", params, cfg)
    policy = policies.load(path=tmp_path / "policy.npz")
    import jax.numpy as jnp
    import numpy as np
    out = np.asarray(policy(jnp.zeros((3, 3))))
    assert out.shape == (3, 1) and np.all(np.abs(out) <= 2.0)
