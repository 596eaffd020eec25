"""Hostile policy files, made from the shipped pendulum policy: every description field of the
wrong type or value, wrong arrays and damaged bytes give a PolicyFormatError naming the field
or array, never another exception."""

import json

import numpy as np
import pytest

from lmtcfe_jax import policies
from lmtcfe_jax.policies import PolicyFormatError, io

SHIPPED = policies.policy_path("pendulum")


@pytest.fixture(scope="module")
def shipped():
    with np.load(SHIPPED, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(arrays["description_json"].item())


def _write(path, arrays, desc=None):
    if desc is not None:
        arrays = {**arrays, "description_json": np.array(json.dumps(desc))}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


DESCRIPTIONS = {
    # name: (field, value (a function of the description, or a value), message pattern)
    "obs_size null": ("obs_size", None, "obs_size is None, expected an integer"),
    "obs_size a string": ("obs_size", "3", "obs_size is '3', expected an integer"),
    "obs_size 3.0": ("obs_size", 3.0, "obs_size is 3.0, expected an integer"),
    "obs_size zero": ("obs_size", 0, "obs_size is 0, expected an integer >= 1"),
    "action_size true": ("action_size", True, "action_size is True, expected an integer"),
    "num_layers 3.0": ("num_layers", 3.0, "num_layers is 3.0, expected an integer"),
    "num_layers '3'": ("num_layers", "3", "num_layers is '3', expected an integer"),
    "num_layers 4": ("num_layers", 4, r"num_layers is 4, the layer sizes \[3, 64, 64, 2\].* imply 3"),
    "activation a list": ("activation", ["swish"], r"activation is \['swish'\], expected one of"),
    "activation unknown": ("activation", "gelu", "activation is 'gelu', expected one of"),
    "activation null": ("activation", None, "activation is None"),
    "hidden sizes a string": ("hidden_layer_sizes", "64", "hidden_layer_sizes is '64', expected a list"),
    "hidden sizes of floats": ("hidden_layer_sizes", [64.0, 64.0], "hidden_layer_sizes is"),
    "hidden sizes with a string": ("hidden_layer_sizes", [64, "64"], "hidden_layer_sizes is"),
    "hidden size zero": ("hidden_layer_sizes", [64, 0], "hidden_layer_sizes is"),
    "hidden sizes a dict": ("hidden_layer_sizes", {"a": 1}, "hidden_layer_sizes is"),
    "normalizer a string": ("normalizer", "yes", "normalizer is 'yes', expected true or false"),
    "normalizer 1": ("normalizer", 1, "normalizer is 1, expected true or false"),
    "distribution normal": ("distribution", "normal", "distribution is 'normal', expected 'tanh_normal'"),
    "action_scale a string": ("action_scale", "big", "action_scale must be a number"),
    "action_scale true": ("action_scale", True, "action_scale must be a number"),
    "action_scale negative": ("action_scale", -2.0, "finite and positive"),
    "action_scale NaN": ("action_scale", float("nan"), "finite and positive"),
    "action_scales of another length": ("action_scale", [1.0, 2.0], "2 action scales for 1 actions"),
    "action_scale list of strings": ("action_scale", ["2"], "finite and positive"),
    "format_version true": ("format_version", True, "format version True"),
    "format_version '1'": ("format_version", "1", "format version '1'"),
    "format_version 1.0": ("format_version", 1.0, "format version 1.0"),
    "format_version 2": ("format_version", 2, "format version 2"),
    "format marker": ("format", "lmtcfe-tree", "no 'lmtcfe-policy' marker"),
    "missing obs_size": ("obs_size", KeyError, r"description lacks \['obs_size'\]"),
}


@pytest.mark.parametrize("name", list(DESCRIPTIONS))
def test_description_field_of_the_wrong_type_is_refused(tmp_path, shipped, name):
    field, value, match = DESCRIPTIONS[name]
    arrays, desc = shipped
    desc = dict(desc)
    if value is KeyError:
        del desc[field]
    else:
        desc[field] = value
    path = tmp_path / "policy.npz"
    _write(path, arrays, desc)
    with pytest.raises(PolicyFormatError, match=match) as info:
        policies.load(path=path)
    assert str(path) in str(info.value)


ARRAYS = {
    "float64 kernel": (lambda a: a.update({"params/hidden_0/kernel": a["params/hidden_0/kernel"].astype(np.float64)}),
                       "array params/hidden_0/kernel is float64"),
    "int bias": (lambda a: a.update({"params/hidden_2/bias": np.zeros(2, np.int32)}), "params/hidden_2/bias is int32"),
    "description a number": (lambda a: a.update({"description_json": np.array(5)}), "array description_json is int64"),
    "description two strings": (lambda a: a.update({"description_json": np.array(["{}", "{}"])}), "description_json is <U2"),
    "description a JSON list": (lambda a: a.update({"description_json": np.array("[1, 2]")}), "not a policy file"),
    "description not JSON": (lambda a: a.update({"description_json": np.array("{oops")}), "not valid JSON"),
    "description nested too deep": (lambda a: a.update({"description_json": np.array("[" * 100_000)}), "not valid JSON"),
    "negative std": (lambda a: a.update({"normalizer/std": -a["normalizer/std"]}), "normalizer/std must be positive"),
    "missing kernel": (lambda a: a.pop("params/hidden_1/kernel"), "missing array params/hidden_1/kernel"),
}


@pytest.mark.parametrize("name", list(ARRAYS))
def test_wrong_arrays_are_refused(tmp_path, shipped, name):
    tamper, match = ARRAYS[name]
    arrays = dict(shipped[0])
    tamper(arrays)
    path = tmp_path / "policy.npz"
    _write(path, arrays)
    with pytest.raises(PolicyFormatError, match=match):
        policies.load(path=path)


def test_npy_and_directory_paths(tmp_path):
    npy = tmp_path / "policy.npy"
    np.save(npy, np.zeros(4))
    with pytest.raises(PolicyFormatError, match="single .npy"):
        policies.load(path=npy)
    with pytest.raises(IsADirectoryError):
        policies.load(path=tmp_path)


def test_byte_flips_load_the_same_policy_or_raise_the_format_error(tmp_path):
    raw = SHIPPED.read_bytes()
    reference = io.read_policy(SHIPPED)
    positions = np.random.default_rng(1).choice(len(raw), 200, replace=False)
    path = tmp_path / "flipped.npz"
    refused = 0
    for p in positions:
        damaged = bytearray(raw)
        damaged[p] ^= 0xFF
        path.write_bytes(bytes(damaged))
        try:
            desc, params, normalizer = io.read_policy(path)
        except PolicyFormatError:
            refused += 1
            continue
        # A flip the zip checksums cannot see (file dates, spare header bytes) changes nothing.
        assert desc == reference[0], f"byte {p} flipped reads another description"
        for i, layer in reference[1]["params"].items():
            for leaf in ("kernel", "bias"):
                np.testing.assert_array_equal(params["params"][i][leaf], layer[leaf])
        for got, want in zip(normalizer, reference[2]):
            np.testing.assert_array_equal(got, want)
    assert refused > 100


def test_save_policy_checks_before_writing(tmp_path):
    desc, params, normalizer = io.read_policy(SHIPPED)
    path = tmp_path / "policy.npz"
    for field, value in (("activation", ["swish"]), ("obs_size", 3.0), ("hidden_layer_sizes", [64, "64"])):
        with pytest.raises(PolicyFormatError, match=field):
            io.save_policy(path, {**desc, field: value}, params, normalizer)
    with pytest.raises(TypeError, match="JSON-serialisable"):
        io.save_policy(path, {**desc, "extra": object()}, params, normalizer)
    assert not path.exists() and not list(tmp_path.iterdir())
    io.save_policy(path, desc, params, normalizer)
    again, again_params, _ = io.read_policy(path)
    assert again == desc
    np.testing.assert_array_equal(again_params["params"]["hidden_0"]["kernel"],
                                  params["params"]["hidden_0"]["kernel"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.npz"]
