"""Hostile FlatTree files, made from a shipped tree: every tampering and damage is refused with
a FlatTreeFormatError naming the array, never another exception; writes are atomic."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings

import jax
import numpy as np
import pytest

from lmtcfe_jax import policies
from lmtcfe_jax.files import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text
from lmtcfe_jax.tree import FlatTree, FlatTreeFormatError, FlatTreeFormatWarning

SHIPPED = policies.surrogate_path("pendulum")  # format 1, 220 leaves, 3 features


def _load_quietly(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlatTreeFormatWarning)
        return FlatTree.load(path)


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """(tree, metadata, path of the tree saved in the current format, its arrays)."""
    tree = _load_quietly(SHIPPED)
    metadata = FlatTree.load_metadata(SHIPPED)
    path = tmp_path_factory.mktemp("shipped") / "tree.npz"
    tree.save(path, metadata=metadata)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return tree, metadata, path, arrays


def _same_tree(a, b) -> bool:
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return a.max_depth == b.max_depth and all(
        x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(leaves_a, leaves_b))


def _branch(a, k=0):
    """The k-th branch node, counted from the root."""
    return int(np.flatnonzero(a["left"] != np.arange(len(a["left"])))[k])


def _set(name, index, value):
    def tamper(a):
        a[name] = a[name].copy()
        a[name][index] = value
    return tamper


def _replace(name, value):
    def tamper(a):
        a[name] = value(a) if callable(value) else value
    return tamper


def _cycle(a):
    a["left"] = a["left"].copy()
    a["left"][_branch(a, 5)] = 0  # back to the root


def _shared_child(a):
    a["right"] = a["right"].copy()
    node = _branch(a, 3)
    a["right"][node] = a["left"][node]


def _depth_too_small(a):
    a["max_depth"] = np.array(int(a["max_depth"]) - 1)
    a["leaf_path"] = a["leaf_path"][:, :-1]


def _swap_bounds(a):
    a["data_lower"], a["data_upper"] = a["data_upper"], a["data_lower"]


def _move_threshold(a):
    a["threshold"] = a["threshold"].copy()
    a["threshold"][_branch(a, 2)] += 0.25


def _unmask_last(a):
    a["leaf_mask"] = a["leaf_mask"].copy()
    a["leaf_mask"][-1] = False


def _support_below_box(a):
    a["support_lower"] = a["support_lower"].copy()
    a["support_lower"][4] = a["data_lower"] - 1.0


def _support_inverted(a):
    lower, upper = a["support_lower"].copy(), a["support_upper"].copy()
    lower[7], upper[7] = upper[7].copy(), lower[7].copy()
    a["support_lower"], a["support_upper"] = lower, upper


def _metadata(value):
    return _replace("metadata_json", np.array(value))


TAMPERINGS = {
    # name: (tampering of the arrays dict, the array the message must name, or a pattern)
    "split feature 7 of 3": (lambda a: _set("feature", _branch(a), 7)(a), "feature"),
    "negative split feature": (lambda a: _set("feature", _branch(a), -1)(a), "feature"),
    "node_leaf past the leaf count": (lambda a: _set("node_leaf", a["leaf_node"][17], 10219)(a), "node_leaf"),
    "node_leaf of another leaf": (lambda a: _set("node_leaf", a["leaf_node"][17], 18)(a), "node_leaf"),
    "leaf_node out of range": (_set("leaf_node", 3, 5000), "leaf_node"),
    "leaf_node of another leaf": (lambda a: _set("leaf_node", 3, a["leaf_node"][4])(a), "leaf_node"),
    "child out of range": (lambda a: _set("left", _branch(a), 10_000)(a), "left"),
    "cycle back to the root": (_cycle, "left"),
    "shared child": (_shared_child, "left"),
    "one child pointing to itself": (lambda a: _set("right", _branch(a, 4), _branch(a, 4))(a), "left"),
    "max_depth too small": (_depth_too_small, "max_depth"),
    "max_depth unlike leaf_path": (_replace("max_depth", lambda a: np.array(int(a["max_depth"]) - 3)), "leaf_path"),
    "negative max_depth": (_replace("max_depth", np.array(-1)), "max_depth"),
    "leaf box unlike the splits": (_set("leaf_lower", (5, 0), 0.125), "leaf_lower"),
    "open leaf box closed": (lambda a: _set("leaf_upper", (int(np.argmax(np.isinf(a["leaf_upper"][:, 2]))), 2), 1e9)(a), "leaf_upper"),
    "threshold moved, boxes not": (_move_threshold, "leaf_(lower|upper)"),
    "leaf_path unlike the walk": (_set("leaf_path", (9, 1), 2), "leaf_path"),
    "leaf_depth unlike the walk": (_set("leaf_depth", 9, 1), "leaf_depth"),
    "leaf threshold not 0": (lambda a: _set("threshold", a["leaf_node"][0], 0.5)(a), "threshold"),
    "real leaf masked out": (_unmask_last, "leaf_mask"),
    "negative feature_scale": (_set("feature_scale", 1, -2.0), "feature_scale"),
    "zero feature_scale": (_set("feature_scale", 0, 0.0), "feature_scale"),
    "zero output_scale": (_set("output_scale", 0, 0.0), "output_scale"),
    "infinite output_scale": (_set("output_scale", 0, np.inf), "output_scale"),
    "swapped data bounds": (_swap_bounds, "data_lower"),
    "NaN data bound": (_set("data_upper", 1, np.nan), "data_upper"),
    "NaN coefficient": (_set("coef", (11, 0, 2), np.nan), "coef"),
    "infinite intercept": (_set("intercept", (11, 0), -np.inf), "intercept"),
    "NaN threshold": (lambda a: _set("threshold", _branch(a, 1), np.nan)(a), "threshold"),
    "NaN leaf bound": (_set("leaf_upper", (2, 1), np.nan), "leaf_upper"),
    "int64 features": (_replace("feature", lambda a: a["feature"].astype(np.int64)), "feature"),
    "float64 thresholds": (_replace("threshold", lambda a: a["threshold"].astype(np.float64)), "threshold"),
    "int8 leaf_mask": (_replace("leaf_mask", lambda a: a["leaf_mask"].astype(np.int8)), "leaf_mask"),
    "float coefficients of another width": (_replace("coef", lambda a: a["coef"].astype(np.float16)), "coef"),
    "2-d output_scale": (_replace("output_scale", lambda a: a["output_scale"][None]), "output_scale"),
    "truncated coef": (_replace("coef", lambda a: a["coef"][:-1]), "coef"),
    "support count below -1": (_set("support_count", 3, -2), "support_count"),
    "support outside the data": (_support_below_box, "support_lower"),
    "support inverted": (_support_inverted, "support_(lower|upper)"),
    "support NaN": (_set("support_upper", (1, 0), np.nan), "support_upper"),
    "support int64 counts": (_replace("support_count", lambda a: a["support_count"].astype(np.int64)), "support_count"),
    "format_version 'abc'": (_replace("format_version", np.array("abc")), "format_version"),
    "format_version 99": (_replace("format_version", np.array(99)), "version 99"),
    "format_name a number": (_replace("format_name", np.array(3)), "format_name"),
    "max_depth a string": (_replace("max_depth", np.array("deep")), "max_depth"),
    "metadata a number": (_metadata(5), "metadata_json"),
    "metadata a list": (_metadata('["a", "b"]'), "metadata_json"),
    "metadata a string of JSON": (_metadata('"hello"'), "metadata_json"),
    "metadata not JSON": (_metadata("{not json"), "metadata_json"),
    "metadata nested too deep": (_metadata("[" * 100_000 + "]" * 100_000), "metadata_json"),
    "metadata two strings": (_replace("metadata_json", np.array(["{}", "{}"])), "metadata_json"),
    "missing leaf_path": (lambda a: a.pop("leaf_path"), "missing arrays"),
    "missing support": (lambda a: a.pop("support_count"), "missing arrays"),
}


@pytest.mark.parametrize("name", list(TAMPERINGS))
def test_tampered_file_is_refused_naming_the_array(tmp_path, shipped, name):
    tamper, array = TAMPERINGS[name]
    arrays = {k: v.copy() for k, v in shipped[3].items()}
    tamper(arrays)
    path = tmp_path / "tampered.npz"
    np.savez(path, **arrays)
    pattern = array if " " in array else rf"array {array}: "
    with pytest.raises(FlatTreeFormatError, match=pattern) as info:
        FlatTree.load(path)
    assert str(path) in str(info.value)


def test_untampered_copy_loads(tmp_path, shipped):
    tree, metadata, _, arrays = shipped
    path = tmp_path / "copy.npz"
    np.savez(path, **arrays)
    assert _same_tree(FlatTree.load(path), tree)
    assert FlatTree.load_metadata(path) == metadata


@pytest.mark.parametrize("source", ["shipped format 1", "current format"])
def test_byte_flips_load_the_same_tree_or_raise_the_format_error(tmp_path, shipped, source):
    tree, metadata, saved, _ = shipped
    raw = (SHIPPED if source == "shipped format 1" else saved).read_bytes()
    positions = np.random.default_rng(0).choice(len(raw), 200, replace=False)
    path = tmp_path / "flipped.npz"
    outcomes = {"same": 0, "refused": 0}
    for p in positions:
        damaged = bytearray(raw)
        damaged[p] ^= 0xFF
        path.write_bytes(bytes(damaged))
        try:
            loaded = _load_quietly(path)
            loaded_metadata = FlatTree.load_metadata(path)
        except FlatTreeFormatError:
            outcomes["refused"] += 1
            continue
        # A flip the zip checksums cannot see (file dates, spare header bytes) changes nothing.
        assert _same_tree(loaded, tree), f"byte {p} flipped loads another tree"
        assert loaded_metadata == metadata
        outcomes["same"] += 1
    assert outcomes["refused"] > 100


def test_plain_npy_foreign_and_empty_files_are_refused(tmp_path, shipped):
    npy = tmp_path / "tree.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(FlatTreeFormatError, match="single .npy"):
        FlatTree.load(npy)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(FlatTreeFormatError, match="not a readable FlatTree"):
        FlatTree.load(empty)
    policy = policies.policy_path("pendulum")
    with pytest.raises(FlatTreeFormatError, match="not a FlatTree file"):
        FlatTree.load(policy)
    with pytest.raises(FileNotFoundError):
        FlatTree.load(tmp_path / "absent.npz")
    with pytest.raises(IsADirectoryError):
        FlatTree.load(tmp_path)


def test_save_refuses_metadata_that_is_not_a_dict(tmp_path, shipped):
    tree = shipped[0]
    with pytest.raises(TypeError, match="metadata must be a dict"):
        tree.save(tmp_path / "t.npz", metadata=["a", "b"])
    with pytest.raises(TypeError):
        tree.save(tmp_path / "t.npz", metadata={"x": object()})
    assert not list(tmp_path.iterdir())


def test_save_refuses_an_invalid_tree(tmp_path, shipped):
    tree = shipped[0]
    bad = tree.replace(feature_scale=-tree.feature_scale)
    with pytest.raises(FlatTreeFormatError, match="feature_scale"):
        bad.save(tmp_path / "t.npz")
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ atomic writes
def _failing_savez(monkeypatch):
    """np.savez_compressed that writes part of a file, then fails."""
    def savez(file, *args, **kwargs):
        file.write(b"PK\x03\x04 half a zip")
        raise RuntimeError("disk went away")
    monkeypatch.setattr(np, "savez_compressed", savez)


def test_failing_save_leaves_the_previous_file(tmp_path, shipped, monkeypatch):
    tree = shipped[0]
    path = tmp_path / "tree.npz"
    tree.save(path, metadata={"version": "good"})
    good = path.read_bytes()
    _failing_savez(monkeypatch)
    with pytest.raises(RuntimeError, match="disk went away"):
        tree.save(path, metadata={"version": "new"})
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tree.npz"]  # no temporary file left
    assert FlatTree.load_metadata(path) == {"version": "good"}


def test_failing_save_policy_leaves_the_previous_file(tmp_path, monkeypatch):
    desc, params, normalizer = policies.read_policy(policies.policy_path("pendulum"))
    path = tmp_path / "policy.npz"
    policies.save_policy(path, desc, params, normalizer)
    good = path.read_bytes()
    _failing_savez(monkeypatch)
    with pytest.raises(RuntimeError, match="disk went away"):
        policies.save_policy(path, {**desc, "env": "other"}, params, normalizer)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.npz"]


_FULL_DISK_SCRIPT = textwrap.dedent("""
    import errno, os, secrets, sys, warnings
    from pathlib import Path
    from lmtcfe_jax.tree import FlatTree, FlatTreeFormatWarning
    warnings.simplefilter("ignore", FlatTreeFormatWarning)
    folder, source = Path(sys.argv[1]), sys.argv[2]
    tree = FlatTree.load(source)
    path = folder / "tree.npz"
    tree.save(path, metadata={"version": "good"})
    good = path.read_bytes()
    with open(folder / "filler", "wb", buffering=0) as fh:  # fill the disk
        for size in (65536, 4096, 1):
            try:
                while True:
                    fh.write(b"\\0" * size)
            except OSError as err:
                assert err.errno == errno.ENOSPC, err
    try:  # a larger file than the one it replaces: a write in place would run out of room too
        tree.save(path, metadata={"version": "new", "noise": secrets.token_hex(20000)})
    except OSError as err:
        assert err.errno == errno.ENOSPC, err
    else:
        raise AssertionError("the save onto a full disk did not fail")
    assert path.read_bytes() == good, "the previous file was damaged"
    assert FlatTree.load_metadata(path) == {"version": "good"}
    assert sorted(os.listdir(folder)) == ["filler", "tree.npz"], os.listdir(folder)
    print("FULL DISK OK")
""")


def test_save_onto_a_full_disk_leaves_the_previous_file(tmp_path):
    """On a 64 KiB tmpfs (mounted in a private mount namespace, so nothing leaks)."""
    unshare = shutil.which("unshare")
    if sys.platform != "linux" or unshare is None:
        pytest.skip("needs Linux and util-linux's unshare to mount a small tmpfs")
    folder = tmp_path / "small"
    folder.mkdir()
    script = tmp_path / "full_disk.py"
    script.write_text(_FULL_DISK_SCRIPT)
    command = (f"mount -t tmpfs -o size=64k tmpfs '{folder}' || exit 77; "
               f"exec '{sys.executable}' '{script}' '{folder}' '{SHIPPED}'")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(policies.DATA_DIR.parents[1]), os.environ.get("PYTHONPATH", "")]), "JAX_PLATFORMS": "cpu"}
    try:
        run = subprocess.run([unshare, "--mount", "--propagation", "private", "sh", "-c", command],
                             capture_output=True, text=True, env=env, timeout=300)
    except OSError as err:
        pytest.skip(f"cannot run unshare ({err})")
    if run.returncode == 77 or (run.returncode != 0 and "unshare failed" in run.stderr):
        pytest.skip(f"mounting a tmpfs is not permitted here: {run.stderr.strip()[:200]}")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "FULL DISK OK" in run.stdout


def test_atomic_path_keeps_the_suffix_and_replaces_at_the_end(tmp_path):
    target = tmp_path / "arrays.npz"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npz" and tmp != target
        np.savez(tmp, a=np.arange(3))  # by name: np.savez adds no second suffix
        assert target.read_bytes() == b"old"  # untouched until the block ends
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arrays.npz"]
    with np.load(target) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert os.stat(target).st_mode & 0o777 == 0o640  # the replaced file's permissions


def test_atomic_path_removes_the_temporary_file_on_error(tmp_path):
    target = tmp_path / "figure.png"
    target.write_bytes(b"old")
    with pytest.raises(ValueError, match="half way"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise ValueError("half way")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figure.png"]
    # A block that removes the temporary file itself: the rename fails, the target stays.
    with pytest.raises(FileNotFoundError):
        with atomic_path(target) as tmp:
            tmp.unlink()
    assert target.read_bytes() == b"old"


def test_atomic_writers(tmp_path):
    atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01")
    atomic_write_text(tmp_path / "b.json", json.dumps({"x": "θ"}))
    with atomic_open(tmp_path / "noext") as fh:
        fh.write(b"data")
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01"
    assert json.loads((tmp_path / "b.json").read_text(encoding="utf-8")) == {"x": "θ"}
    assert (tmp_path / "noext").read_bytes() == b"data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.json", "noext"]
    with pytest.raises(ValueError, match="mode"):
        with atomic_open(tmp_path / "c", "ab"):
            pass
    with pytest.raises(FileNotFoundError):
        atomic_write_bytes(tmp_path / "no" / "such" / "folder", b"")

