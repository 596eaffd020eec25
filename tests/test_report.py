"""The summary, the words and the change tables of an Explanation say what the arrays say,
and mark the explanations the black box does not confirm."""

import csv

import numpy as np
import pytest

from lmtcfe_jax import explain
from lmtcfe_jax.report import (DISTINCT_RESOLUTION, confirmed, describe, format_summary, summarise,
                               table_title, write_change_tables)
from lmtcfe_jax.synthetic import fit_tree, make_function


@pytest.fixture(scope="module")
def change_result():
    f = make_function(3, 2, 7)
    tree = fit_tree(f, 3, 4, num_samples=3000, seed=7)   # coarse: often wrong about the change
    states = np.random.default_rng(8).uniform(tree.data_lower, tree.data_upper, (48, 3)).astype(np.float32)
    states[1] = states[0]                                  # a repeated state
    result = explain(tree, states, mode="change", min_change=0.3 * np.asarray(tree.output_scale), black_box=f)
    return tree, result


def test_summary_quality_fields_are_those_of_the_arrays(change_result):
    tree, result = change_result
    scale = np.asarray(tree.feature_scale)
    summary = summarise(result, 1.0, feature_scale=scale)
    valid = np.asarray(result.valid[:, 0])
    met = np.asarray(result.change_met[:, 0])
    assert 0 < met[valid].mean() < 1   # both kinds present
    assert summary["change_met_share"] == summary["valid_by_black_box_share"] == round(float(met[valid].mean()), 4)
    assert summary["in_support_share"] == round(float(np.asarray(result.in_support[:, 0])[valid].mean()), 4)
    assert summary["median_features_changed"] == float(np.median(np.asarray(result.changed[:, 0])[valid].sum(1)))
    dx = np.abs(np.asarray(result.x_cf[:, 0]) - np.asarray(result.states))[valid] / scale
    assert summary["median_l1_feature_scales"] == pytest.approx(np.median(dx.sum(1)), abs=1e-5)
    gap = np.median(np.asarray(result.fidelity_gap[:, 0])[valid], axis=0)
    np.testing.assert_allclose(summary["median_fidelity_gap"], gap, atol=1e-5)
    # the repeated state counts once; its counterfactual too
    assert summary["distinct_states"] == int(valid.sum()) - int(valid[0] and valid[1])
    assert summary["distinct_counterfactuals"] <= summary["distinct_states"]
    assert DISTINCT_RESOLUTION > 0
    text = format_summary(summary)
    assert "shows the change" in text and "distinct counterfactuals / distinct states" in text


def test_words_and_tables_mark_what_the_black_box_does_not_confirm(change_result, tmp_path):
    _, result = change_result
    met = np.asarray(result.change_met[:, 0])
    valid = np.asarray(result.valid[:, 0])
    yes, no = int(np.flatnonzero(valid & met)[0]), int(np.flatnonzero(valid & ~met)[0])
    assert confirmed(result, yes) is True and confirmed(result, no) is False
    assert "does not confirm" not in describe(result, yes)
    assert "does not confirm" in describe(result, no)
    assert "NOT confirmed" in table_title(result, no) and "NOT" not in table_title(result, yes)
    csv_path, md_path = write_change_tables(result, str(tmp_path), feature_names=["a", "b", "c"],
                                            feature_units=[""] * 3, output_names=["p", "q"], output_units=[""] * 2)
    with open(csv_path) as fh:
        rows = {int(r["state"]): r for r in csv.DictReader(fh)}
    assert rows[yes]["confirmed_by_black_box"] == "1" and rows[no]["confirmed_by_black_box"] == "0"
    assert "NOT confirmed by the black box" in open(md_path).read()
