"""Policy weights in one ``.npz`` file: flat float32 arrays and a JSON description, no pickle.

File layout (``np.savez_compressed``, read with ``allow_pickle=False``):

* ``description_json``: a JSON string ``{"format": "lmtcfe-policy", "format_version": 1,
  "env": ..., "hidden_layer_sizes": [...], "activation": "swish", "obs_size": ...,
  "action_size": ..., "action_scale": ... (a number, or one per action), "distribution": "tanh_normal",
  "normalizer": true|false, ...}`` (extra keys such as training settings are kept);
* ``params/hidden_<i>/kernel`` (in, out) and ``params/hidden_<i>/bias`` (out,) for every
  layer, the last being the ``2 * action_size`` output layer;
* ``normalizer/mean`` and ``normalizer/std`` (obs_size,) when ``normalizer`` is true.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable

import jax
import numpy as np

from lmtcfe_jax.files import read_arrays
from lmtcfe_jax.policies.networks import ACTIVATIONS, DeterministicPolicy

FORMAT_NAME = "lmtcfe-policy"
FORMAT_VERSION = 1


class PolicyFormatError(ValueError):
    """A policy file that cannot be read: not an npz, wrong marker or version, bad arrays."""


def save_policy(path: str | os.PathLike, description: dict[str, Any], params: dict,
                normalizer: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Write a policy. ``params`` is the Flax ``{"params": {"hidden_i": {"kernel", "bias"}}}``
    tree of brax's policy network (or its inner dict); ``normalizer`` is (mean, std) or None."""
    inner = params.get("params", params)
    layers = sorted(inner, key=lambda k: int(k.split("_")[-1]))
    desc = dict(description)
    desc.update(format=FORMAT_NAME, format_version=FORMAT_VERSION,
                num_layers=len(layers), normalizer=normalizer is not None)
    arrays = {"description_json": np.array(json.dumps(desc, sort_keys=True))}
    for name in layers:
        for leaf in ("kernel", "bias"):
            arrays[f"params/{name}/{leaf}"] = np.asarray(inner[name][leaf], np.float32)
    if normalizer is not None:
        arrays["normalizer/mean"] = np.asarray(normalizer[0], np.float32)
        arrays["normalizer/std"] = np.asarray(normalizer[1], np.float32)
    _check(path, desc, arrays)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def read_policy(path: str | os.PathLike) -> tuple[dict[str, Any], dict, tuple | None]:
    """(description, Flax params ``{"params": {...}}``, (mean, std) or None). Never runs code."""
    arrays = read_arrays(path, PolicyFormatError, "policy")
    if "description_json" not in arrays:
        raise PolicyFormatError(f"{path}: not a policy file (no description_json)")
    try:
        desc = json.loads(arrays["description_json"].item())
    except (json.JSONDecodeError, ValueError) as err:
        raise PolicyFormatError(f"{path}: description is not valid JSON ({err})") from err
    if not isinstance(desc, dict) or desc.get("format") != FORMAT_NAME:
        raise PolicyFormatError(f"{path}: not a policy file (no '{FORMAT_NAME}' marker)")
    if desc.get("format_version") != FORMAT_VERSION:
        raise PolicyFormatError(f"{path}: policy format version {desc.get('format_version')}, "
                                f"this library reads version {FORMAT_VERSION}")
    _check(path, desc, arrays)
    inner = {f"hidden_{i}": {leaf: arrays[f"params/hidden_{i}/{leaf}"] for leaf in ("kernel", "bias")}
             for i in range(desc["num_layers"])}
    normalizer = ((arrays["normalizer/mean"], arrays["normalizer/std"])
                  if desc["normalizer"] else None)
    return desc, {"params": inner}, normalizer


def _check(path, desc, arrays) -> None:
    needed = ("hidden_layer_sizes", "activation", "obs_size", "action_size", "action_scale",
              "num_layers", "normalizer")
    missing = [k for k in needed if k not in desc]
    if missing:
        raise PolicyFormatError(f"{path}: description lacks {missing}")
    if desc["activation"] not in ACTIVATIONS:
        raise PolicyFormatError(f"{path}: unknown activation {desc['activation']!r}")
    sizes = [int(desc["obs_size"]), *map(int, desc["hidden_layer_sizes"]), 2 * int(desc["action_size"])]
    if desc["num_layers"] != len(sizes) - 1:
        raise PolicyFormatError(f"{path}: {desc['num_layers']} layers, the description implies "
                                f"{len(sizes) - 1}")
    expected = {}
    for i in range(len(sizes) - 1):
        expected[f"params/hidden_{i}/kernel"] = (sizes[i], sizes[i + 1])
        expected[f"params/hidden_{i}/bias"] = (sizes[i + 1],)
    if desc["normalizer"]:
        expected["normalizer/mean"] = expected["normalizer/std"] = (sizes[0],)
    for name, shape in expected.items():
        if name not in arrays:
            raise PolicyFormatError(f"{path}: missing array {name}")
        a = arrays[name]
        if a.shape != shape or a.dtype.kind != "f":
            raise PolicyFormatError(f"{path}: array {name} is {a.dtype}{a.shape}, expected float{shape}")
        if not np.all(np.isfinite(a)):
            raise PolicyFormatError(f"{path}: array {name} has NaN or inf")
    scale = desc["action_scale"]
    if isinstance(scale, list):
        if len(scale) != int(desc["action_size"]):
            raise PolicyFormatError(f"{path}: {len(scale)} action scales for {desc['action_size']} actions")
    elif isinstance(scale, bool) or not isinstance(scale, (int, float)):
        raise PolicyFormatError(f"{path}: action_scale must be a number or a list of numbers")
    values = scale if isinstance(scale, list) else [scale]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0
               for v in values):
        raise PolicyFormatError(f"{path}: action_scale must be finite and positive")
    if desc["normalizer"] and not np.all(arrays["normalizer/std"] > 0):
        raise PolicyFormatError(f"{path}: normalizer/std must be positive")


def policy_from_file(path: str | os.PathLike) -> tuple[Callable[[jax.Array], jax.Array], dict]:
    """(policy, description): ``policy(obs (B, obs_size)) -> (B, action_size)`` actions
    ``action_scale · tanh(mean)``, jit-able, with the normaliser inside. ``action_scale`` is
    one number (the pendulum's 2 N·m) or one per action (the docking vessel's N and rad)."""
    desc, params, normalizer = read_policy(path)
    scale = desc["action_scale"]
    per_action = isinstance(scale, list)
    module = DeterministicPolicy(
        hidden_layer_sizes=tuple(int(s) for s in desc["hidden_layer_sizes"]),
        action_size=int(desc["action_size"]), activation=desc["activation"],
        action_scale=1.0 if per_action else float(scale),
        obs_mean=None if normalizer is None else tuple(map(float, normalizer[0])),
        obs_std=None if normalizer is None else tuple(map(float, normalizer[1])))
    params = jax.tree.map(jax.numpy.asarray, params)
    scales = np.asarray(scale, np.float32) if per_action else None

    def policy(obs):
        out = module.apply(params, obs)
        return out * scales if per_action else out

    return policy, desc
