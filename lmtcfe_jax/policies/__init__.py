"""Trained controllers shipped with the package and their surrogate trees.

``load("pendulum")`` is the deterministic PPO policy of ``scripts/train_pendulum.py``:
a jit-able function from observations (B, 3) = (cos θ, sin θ, θ̇) to torques (B, 1) in N·m
(``2 · tanh(mean)``; the observation normaliser and the [−1, 1] scaling are inside).
``load("docking")`` is the deterministic PPO policy of ``scripts/train_docking.py``: a
jit-able function from the docking env's 8 observations (B, 8) = (x̃, ỹ, ψ̃, d_obs, ψ̃_obs,
u, v, r) to the 5 thruster commands (B, 5) = (F_bow N, F_port N, α_port rad, F_stbd N,
α_stbd rad), ``(14, 25, π/2, 25, π/2) · tanh(mean)``.
``load_surrogate("pendulum", view)`` is the linear model tree of
``scripts/fit_pendulum_surrogate.py`` in feature view ``view`` (see :mod:`lmtcfe_jax.views`)
and its metadata (fidelity report, feature names, ...); ``load_surrogate("docking", view)``
the 312-leaf tree of ``scripts/fit_docking_surrogate.py`` in view ``obs`` (the default: the 8
observations -> 5 commands) or ``pose`` (x̃, ỹ, ψ̃, u, v, r -> 5 commands).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable

import jax

from lmtcfe_jax.policies.io import PolicyFormatError, policy_from_file, read_policy, save_policy

DATA_DIR = Path(__file__).resolve().parent
_NAMES = ("pendulum", "docking")


def _dir(name: str) -> Path:
    if name not in _NAMES:
        raise ValueError(f"no shipped policy {name!r}; known: {list(_NAMES)}")
    return DATA_DIR / name


def policy_path(name: str) -> Path:
    return _dir(name) / "policy.npz"


# Envs whose default-view surrogate is surrogate.npz, unsuffixed (docking's first surrogate
# was its only one; its other views are surrogate_<view>.npz).
_UNSUFFIXED_VIEW = {"docking": "obs"}


def surrogate_path(name: str, view: str | None = None) -> Path:
    """``surrogate_<view>.npz`` (pendulum, default view xy; docking's view pose), or
    ``surrogate.npz`` for docking's default view ``obs``."""
    if name in _UNSUFFIXED_VIEW and view in (None, _UNSUFFIXED_VIEW[name]):
        return _dir(name) / "surrogate.npz"
    return _dir(name) / f"surrogate_{'xy' if view is None else view}.npz"


def load(name: str = "pendulum", path: str | os.PathLike | None = None) -> Callable[[jax.Array], jax.Array]:
    """The shipped deterministic policy ``name`` (or the policy file at ``path``):
    jit-able ``policy(obs (B, obs_size)) -> (B, action_size)`` actions in physical units."""
    policy, _ = policy_from_file(policy_path(name) if path is None else path)
    return policy


def load_description(name: str = "pendulum") -> dict[str, Any]:
    """The JSON description stored with the shipped policy (architecture, training settings)."""
    return read_policy(policy_path(name))[0]


def load_evaluation(name: str = "pendulum") -> dict[str, Any]:
    """The evaluation record written by the training script (mean return over episodes...)."""
    with open(_dir(name) / "evaluation.json") as fh:
        return json.load(fh)


def load_surrogate(name: str = "pendulum", view: str | None = None):
    """(FlatTree, metadata) of the shipped surrogate of policy ``name`` in feature view
    ``view`` (default: pendulum ``xy``, docking ``obs``)."""
    from lmtcfe_jax.tree import FlatTree
    path = surrogate_path(name, view)
    if not path.exists():
        known = sorted(p.stem.removeprefix("surrogate_") for p in _dir(name).glob("surrogate_*.npz"))
        if name in _UNSUFFIXED_VIEW and (_dir(name) / "surrogate.npz").exists():
            known = sorted(known + [_UNSUFFIXED_VIEW[name]])
        raise ValueError(f"no shipped surrogate of {name!r} in view {view!r}; shipped views: {known}")
    return FlatTree.load(path), FlatTree.load_metadata(path)


__all__ = ["DATA_DIR", "PolicyFormatError", "load", "load_description", "load_evaluation",
           "load_surrogate", "policy_from_file", "policy_path", "read_policy", "save_policy",
           "surrogate_path"]
