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

from lmtcfe_jax.files import atomic_open, read_arrays
from lmtcfe_jax.policies.networks import ACTIVATIONS, DeterministicPolicy

FORMAT_NAME = "lmtcfe-policy"
FORMAT_VERSION = 1
_DISTRIBUTION = "tanh_normal"  # the one the deterministic action action_scale · tanh(mean) is of


class PolicyFormatError(ValueError):
    """A policy file that cannot be read, or a description that cannot be written: not an
    npz, damaged, wrong marker or version, a description field of the wrong type, bad
    arrays. The message names the file and the field or array, and what was expected."""


def save_policy(path: str | os.PathLike, description: dict[str, Any], params: dict,
                normalizer: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Write a policy. ``params`` is the Flax ``{"params": {"hidden_i": {"kernel", "bias"}}}``
    tree of brax's policy network (or its inner dict); ``normalizer`` is (mean, std) or None.

    The description and arrays are checked as :func:`read_policy` checks them
    (PolicyFormatError) before anything is written, and the write is atomic: a failure
    leaves a previous file at ``path`` as it was. A description that is not
    JSON-serialisable raises TypeError."""
    inner = params.get("params", params)
    layers = sorted(inner, key=lambda k: int(k.split("_")[-1]))
    desc = dict(description)
    desc.update(format=FORMAT_NAME, format_version=FORMAT_VERSION,
                num_layers=len(layers), normalizer=normalizer is not None)
    try:
        text = json.dumps(desc, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{path}: the policy description is not JSON-serialisable ({err})") from err
    arrays = {"description_json": np.array(text)}
    for name in layers:
        for leaf in ("kernel", "bias"):
            arrays[f"params/{name}/{leaf}"] = np.asarray(inner[name][leaf], np.float32)
    if normalizer is not None:
        arrays["normalizer/mean"] = np.asarray(normalizer[0], np.float32)
        arrays["normalizer/std"] = np.asarray(normalizer[1], np.float32)
    _check(path, json.loads(text), arrays)  # what read_policy will see
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def read_policy(path: str | os.PathLike) -> tuple[dict[str, Any], dict, tuple | None]:
    """(description, Flax params ``{"params": {...}}``, (mean, std) or None). Never runs code.

    A missing or unopenable file raises the OSError of opening it; anything wrong with the
    file (damage, marker, version, a description field's type or value, an array's dtype,
    shape or values) raises PolicyFormatError naming the file and what was expected."""
    arrays = read_arrays(path, PolicyFormatError, "policy")
    if "description_json" not in arrays:
        raise PolicyFormatError(f"{path}: not a policy file (no description_json)")
    text = arrays["description_json"]
    if text.shape != () or text.dtype.kind != "U":
        raise PolicyFormatError(f"{path}: array description_json is {text.dtype} of shape "
                                f"{text.shape}, expected a single JSON string")
    try:
        desc = json.loads(text.item())
    except (ValueError, RecursionError) as err:
        raise PolicyFormatError(f"{path}: description is not valid JSON ({err})") from err
    if not isinstance(desc, dict) or desc.get("format") != FORMAT_NAME:
        raise PolicyFormatError(f"{path}: not a policy file (no '{FORMAT_NAME}' marker)")
    version = desc.get("format_version")
    if not _is_int(version) or version != FORMAT_VERSION:
        raise PolicyFormatError(f"{path}: policy format version {version!r}, "
                                f"this library reads version {FORMAT_VERSION}")
    _check(path, desc, arrays)
    inner = {f"hidden_{i}": {leaf: arrays[f"params/hidden_{i}/{leaf}"] for leaf in ("kernel", "bias")}
             for i in range(desc["num_layers"])}
    normalizer = ((arrays["normalizer/mean"], arrays["normalizer/std"])
                  if desc["normalizer"] else None)
    return desc, {"params": inner}, normalizer


def _is_int(value) -> bool:
    """A JSON integer: int, not bool (nor a float such as 3.0, nor a string)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check(path, desc, arrays) -> None:
    """The description's fields (types and values) and the arrays they imply."""

    def fail(what):
        raise PolicyFormatError(f"{path}: {what}")

    needed = ("hidden_layer_sizes", "activation", "obs_size", "action_size", "action_scale",
              "num_layers", "normalizer")
    missing = [k for k in needed if k not in desc]
    if missing:
        fail(f"description lacks {missing}")
    for key in ("obs_size", "action_size", "num_layers"):
        if not _is_int(desc[key]) or desc[key] < 1:
            fail(f"description field {key} is {desc[key]!r}, expected an integer >= 1")
    hidden = desc["hidden_layer_sizes"]
    if not isinstance(hidden, list) or not all(_is_int(h) and h >= 1 for h in hidden):
        fail(f"description field hidden_layer_sizes is {hidden!r}, expected a list of integers >= 1")
    activation = desc["activation"]
    if not isinstance(activation, str) or activation not in ACTIVATIONS:
        fail(f"description field activation is {activation!r}, expected one of {sorted(ACTIVATIONS)}")
    if not isinstance(desc["normalizer"], bool):
        fail(f"description field normalizer is {desc['normalizer']!r}, expected true or false")
    if desc.get("distribution", _DISTRIBUTION) != _DISTRIBUTION:
        fail(f"description field distribution is {desc['distribution']!r}, expected "
             f"{_DISTRIBUTION!r} (the deterministic action is action_scale · tanh(mean))")
    scale = desc["action_scale"]
    if isinstance(scale, list):
        if len(scale) != desc["action_size"]:
            fail(f"{len(scale)} action scales for {desc['action_size']} actions")
    elif not _is_number(scale):
        fail(f"description field action_scale is {scale!r}: action_scale must be a number or a "
             f"list of numbers")
    values = scale if isinstance(scale, list) else [scale]
    if not all(_is_number(v) and np.isfinite(v) and v > 0 for v in values):
        fail(f"description field action_scale is {scale!r}: action_scale must be finite and positive")
    sizes = [desc["obs_size"], *hidden, 2 * desc["action_size"]]
    if desc["num_layers"] != len(sizes) - 1:
        fail(f"description field num_layers is {desc['num_layers']}, the layer sizes {sizes} "
             f"(obs_size, hidden_layer_sizes, 2 · action_size) imply {len(sizes) - 1}")
    expected = {}
    for i in range(len(sizes) - 1):
        expected[f"params/hidden_{i}/kernel"] = (sizes[i], sizes[i + 1])
        expected[f"params/hidden_{i}/bias"] = (sizes[i + 1],)
    if desc["normalizer"]:
        expected["normalizer/mean"] = expected["normalizer/std"] = (sizes[0],)
    for name, shape in expected.items():
        if name not in arrays:
            fail(f"missing array {name}")
        a = arrays[name]
        if a.shape != shape or a.dtype != np.float32:
            fail(f"array {name} is {a.dtype}{a.shape}, expected float32{shape}")
        if not np.all(np.isfinite(a)):
            fail(f"array {name} has NaN or inf")
    if desc["normalizer"] and not np.all(arrays["normalizer/std"] > 0):
        fail("array normalizer/std must be positive")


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
