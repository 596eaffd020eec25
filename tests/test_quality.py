"""benchmarks/quality.py: every method asked the change-mode question on the same states,
every figure measured with the policy (a handful of states here)."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import quality  # noqa: E402

STATES = 8
ROW_FIELDS = {"app", "method", "label", "features", "states", "found", "valid", "valid_feasible", "feasible",
              "in_support", "support_distance", "changed", "l1", "l1_common", "l1_common_paired", "distinct_counterfactuals",
              "distinct_states", "states_per_s", "seconds"}


@pytest.mark.slow
def test_quality_table_and_validity_by_the_policy(tmp_path, monkeypatch):
    """The pendulum, the library's default job and Wachter: the table's fields, and the
    library's validity recomputed from the policy: half its counterfactuals are swapped for
    the states themselves (no change of the torque) while its own verdict still says
    "confirmed"; the table must count those as not valid."""
    real = quality.run_library
    seen = {}

    def tampered(space, repeats=3):
        x_cf, seconds, extra = real(space, repeats)
        x_cf = x_cf.copy()
        x_cf[::2] = space.states[::2]                       # the policy's torque does not move there
        extra["library_met"] = np.ones(len(x_cf), bool)     # ... but the library's verdict says so
        y, y_cf = space.policy(space.states), space.policy(x_cf)
        seen["valid"] = np.any(np.abs(y_cf - y) >= 0.5, axis=1)
        return x_cf, seconds, extra

    monkeypatch.setattr(quality, "run_library", tampered)
    rows = quality.main(["--states", str(STATES), "--apps", "pendulum", "--methods", "lmtcfe,wachter",
                         "--train-samples", "2000", "--heldout-samples", "200", "--repeats", "1",
                         "--out", str(tmp_path), "--save-counterfactuals", str(tmp_path / "cf.npz")])
    out = json.loads((tmp_path / "quality.json").read_text())
    assert out["rows"] == json.loads(json.dumps(rows))
    by = {r["method"]: r for r in out["rows"]}
    assert set(by) == {"lmtcfe", "wachter"}
    for r in by.values():
        assert ROW_FIELDS <= set(r), ROW_FIELDS - set(r)
        assert r["app"] == "pendulum" and r["states"] == STATES and r["found"] == 1.0
        for key in ("valid", "valid_feasible", "feasible", "in_support"):
            assert 0.0 <= r[key] <= 1.0
        assert r["valid_feasible"] <= r["valid"]
        assert 1 <= r["distinct_counterfactuals"] <= STATES and 1 <= r["distinct_states"] <= STATES
    lib = by["lmtcfe"]
    assert lib["features"] == "theta" and by["wachter"]["features"] == "xy"
    # Validity is the policy's, not the library's own verdict.
    assert not seen["valid"][::2].any()
    assert lib["valid"] == round(float(seen["valid"].mean()), 4) <= 0.5
    assert lib["library_confirmed"] == 1.0
    assert lib["library_policy_disagree"] == int(np.sum(~seen["valid"])) >= STATES // 2
    # The theta view is feasible by construction; the gap is reported for the LMT method only.
    assert lib["feasible"] == 1.0 and len(lib["gap"]) == 1 and "gap" not in by["wachter"]
    assert lib["l1_common"] == lib["l1"]                    # theta is the common space
    assert by["wachter"]["valid"] > 0.0 and len(by["wachter"]["asked"]) == 2
    spaces = out["meta"]["apps"]["pendulum"]["states_in_support"]
    assert set(spaces) == {"theta", "xy"} and all(0.0 <= v <= 1.0 for v in spaces.values())
    assert out["bar"]["feasible_on_every_application"][:1] == ["lmtcfe"]
    md = (tmp_path / "quality.md").read_text()
    assert "| lmtcfe (defaults) | theta |" in md and "| wachter | xy |" in md and "Bar:" in md
    assert (tmp_path / "quality.png").stat().st_size > 0
    saved = np.load(tmp_path / "cf.npz")
    assert saved["pendulum/lmtcfe/x_cf"].shape == (STATES, 2) and saved["pendulum/wachter/x_cf"].shape == (STATES, 3)


def test_support_index_is_the_held_out_quantile():
    rng = np.random.default_rng(0)
    train, heldout = rng.normal(size=(500, 2)), rng.normal(size=(200, 2))
    index = quality.SupportIndex(train, heldout, np.array([1.0, 2.0]))
    assert abs(np.mean(index.contains(heldout)) - quality.SUPPORT_QUANTILE) < 0.01
    assert not index.contains(np.array([[10.0, 0.0], [np.nan, 0.0]])).any()
    assert index.contains(train[:5]).all()
