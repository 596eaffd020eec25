"""benchmarks/paper_baseline.py implements the paper's Algorithms 1 and 2 plainly, and
benchmarks/compare.py runs every method on the same states (small sizes here)."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import compare, paper_baseline  # noqa: E402
from conftest import random_tree  # noqa: E402


@pytest.fixture(scope="module")
def small_tree():
    tree, X = random_tree(11, m=3, n=2, num_leaves=24)
    return tree, X


def test_leaf_order_is_algorithm_2(small_tree):
    tree, X = small_tree
    plain = paper_baseline.PaperTree.from_flat(tree)
    L = int(np.asarray(tree.leaf_mask).sum())
    depth = np.asarray(tree.leaf_depth)
    paths = np.asarray(tree.leaf_path)
    for x in X[:20]:
        leaf = plain.leaf_of(x)
        assert leaf == int(tree.apply(x[None])[0])
        order = plain.leaf_order(leaf)
        assert order[0] == leaf and sorted(order) == list(range(L))
        # Leaves under a nearer ancestor come first: the depth of the lowest common
        # ancestor with the state's leaf never increases along the order.
        lca = [int(np.sum((paths[leaf] == paths[l]) & (paths[leaf] >= 0))) - 1 for l in order[1:]]
        assert all(a >= b for a, b in zip(lca, lca[1:])) and max(lca) < depth[leaf]


def test_leaf_box_is_the_trees_closed_box(small_tree):
    tree, _ = small_tree
    plain = paper_baseline.PaperTree.from_flat(tree)
    for leaf in range(int(np.asarray(tree.leaf_mask).sum())):
        lower, upper = plain.leaf_box(leaf, 3)
        expected_lower = np.nextafter(np.asarray(tree.leaf_lower[leaf]), np.float32(np.inf))
        np.testing.assert_array_equal(lower.astype(np.float32), np.where(np.isinf(lower), lower, expected_lower))
        np.testing.assert_array_equal(upper.astype(np.float32), np.asarray(tree.leaf_upper[leaf]))


@pytest.mark.slow
def test_compare_runs_every_method_on_the_same_states(tmp_path):
    methods = "lmtcfe,lmtcfe+correction,lmtcfe+target,lmtcfe+correction+projection,paper,wachter"
    compare.main(["--states", "16", "--methods", methods, "--out", str(tmp_path)])
    out = json.loads((tmp_path / "compare.json").read_text())
    rows = {(r["app"], r["method"]): r for r in out["rows"]}
    assert set(rows) == {(a, m) for a in ("pendulum", "docking") for m in methods.split(",")}
    for row in rows.values():
        assert row["states"] == 16 and 0.0 <= row["validity"] <= 1.0 and row["found"] == 1.0
    for app in ("pendulum", "docking"):
        against = out["library_vs_paper"][app]
        # Exact over every leaf: never worse than the paper's first 3 leaves.
        assert against["states_compared"] == 16 and against["worse_than_paper"] == 0
        assert against["max_J_excess"] <= compare.J_TOLERANCE
        assert rows[app, "lmtcfe+correction"]["J_black_box_median"] <= rows[app, "lmtcfe"]["J_black_box_median"] + 1e-9
        assert rows[app, "lmtcfe+correction+projection"]["feasible"] == 1.0
        assert rows[app, "lmtcfe+target"]["validity"] >= rows[app, "lmtcfe+correction"]["validity"]
    assert (tmp_path / "compare.md").read_text().count("| lmtcfe |") == 2
    assert (tmp_path / "compare.png").stat().st_size > 0


@pytest.mark.slow
def test_breakdown_counts_the_leaves_the_search_must_solve(tmp_path):
    """benchmarks/breakdown.py: with one output the bounds are exact, so one leaf per state
    is open (the best); with five every state keeps at least its best leaf open."""
    from benchmarks import breakdown

    out = tmp_path / "breakdown.json"
    breakdown.main(["--states", "64", "--repeats", "1", "--out", str(out)])
    records = {r["application"]: r for r in json.loads(out.read_text())}
    assert records["pendulum"]["leaves_open_mean"] == 1.0 and records["pendulum"]["leaves_open_max"] == 1
    docking = records["docking"]
    assert 1.0 <= docking["leaves_open_after_refinement_mean"] <= docking["leaves_open_mean"]
    assert records["pendulum"]["leaves_open_after_refinement_mean"] is None   # one output: exact already
    # Docking's leaves are more, with more features and outputs: more work per state.
    assert docking["bounds_flops_per_state"] > records["pendulum"]["bounds_flops_per_state"] > 0
    for r in records.values():
        assert r["states"] == 64 and r["explain_ms"] > 0 and r["bounds_ms"] > 0 and r["bounds_gflops_achieved"] > 0
        assert set(r["solve_us_per_lane"]) == {f"{k}_{n}" for k in ("whole", "first_order") for n in (64, 1024)}
        # The native kernel: every leaf it solves was bounded and had its bound refined
        # first, twice with several outputs; with one the nearest-point bound is the
        # optimum (no descent).
        kernel = r["native"]
        assert kernel["search_us_per_state"] > 0 and kernel["bounds_us_per_state"] > 0
        assert kernel["bounds_gops_achieved"] > 0 and kernel["bounds_ops_per_state"] > r["leaves"]
        assert np.isfinite(kernel["search_bounds_us_per_state"])   # a difference of two timings: noisy at 64 states
        bounded, nearest, descent, solved = (kernel[f] for f in ("leaves_bounded_mean", "refined_at_nearest_point_mean",
                                                                  "refined_after_descent_mean", "solved_mean"))
        assert r["leaves"] >= bounded >= nearest >= solved >= 1
        assert descent == 0 if r["outputs"] == 1 else nearest >= descent >= solved
