"""`lmtcfe explain`: the pendulum main job (both views, both modes), the synthetic job,
config files and command-line overrides, and clear errors for bad settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lmtcfe_jax import apps
from lmtcfe_jax.cli import load_config, main as cli_main

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- synthetic
@pytest.mark.slow
def test_cli_main_job_runs_and_writes_results(tmp_path, capsys):
    out = tmp_path / "out"
    cfg = tmp_path / "small.yaml"
    cfg.write_text("leaves: 16\nfit_rounds: 0\nfit_samples: 3000\nstates: 64\nexamples: 2\n")
    assert cli_main(["explain", "synthetic", "--config", str(cfg), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "states/s" in printed and "had " in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["states"] == 64 and sum(summary["status"].values()) == 64
    assert summary["application"] == "synthetic" and "states_per_s" in summary
    # states/s are the median timed call's
    assert len(summary["timed_calls_s"]) == 3 and "explain (median of 3 timed calls)" in printed
    assert summary["seconds"] == pytest.approx(float(np.median(summary["timed_calls_s"])), abs=1e-4)
    with np.load(out / "results.npz", allow_pickle=False) as arrays:
        assert arrays["x_cf"].shape == (64, 1, 4)


def test_cli_rejects_unknown_config_keys(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("leavez: 16\n")
    with pytest.raises(SystemExit, match="unknown keys"):
        cli_main(["explain", "synthetic", "--config", str(cfg)])


# ------------------------------------------------------------------------------ pendulum
@pytest.mark.slow
def test_pendulum_is_the_default_application_theta_change_mode(tmp_path, capsys):
    """The default job: change mode in the theta view with data support; the summary's
    quality fields agree with the arrays written."""
    out = tmp_path / "default"
    assert cli_main(["explain", "--states", "64", "--examples", "2", "--out", str(out),
                     "--no-progress", "--set", "figure_states=3"]) == 0
    printed = capsys.readouterr().out
    assert "view theta" in printed and "change mode" in printed and "states/s" in printed
    assert "the torque would have been" in printed and "N·m" in printed
    assert "shows the change" in printed and "distinct counterfactuals" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["application"] == "pendulum" and summary["view"] == "theta" and summary["mode"] == "change"
    assert summary["states"] == 64 and sum(summary["status"].values()) == 64
    assert summary["feasible_share"] == 1.0
    assert summary["settings"]["support"] == "data" and summary["settings"]["min_change"] == 0.5
    for key in ("first_call_s", "states_per_s", "share_not_ok", "median_fidelity_gap", "change_met_share",
                "valid_by_black_box_share", "in_support_share", "median_features_changed",
                "median_l1_feature_scales", "distinct_counterfactuals", "distinct_states", "fidelity"):
        assert key in summary, key
    with np.load(out / "results.npz", allow_pickle=False) as arrays:
        valid = arrays["valid"][:, 0]
        assert arrays["x_cf"].shape == (64, 1, 2) and arrays["states"].shape == (64, 2)
        assert summary["change_met_share"] == round(float(arrays["change_met"][:, 0][valid].mean()), 4)
        assert summary["in_support_share"] == round(float(arrays["in_support"][:, 0][valid].mean()), 4)
        assert summary["median_features_changed"] == float(np.median(arrays["changed"][:, 0][valid].sum(1)))
        gap = np.median(arrays["fidelity_gap"][:, 0, 0][valid])
        assert summary["median_fidelity_gap"][0] == pytest.approx(gap, abs=1e-5)
        # the asked change of the torque (0.5 N·m), under the policy, where it is confirmed
        moved = np.abs(arrays["y_cf_black_box"][:, 0, 0] - arrays["reference_output"][:, 0])
        assert np.all(moved[arrays["change_met"][:, 0]] >= 0.5 - 1e-5)
        assert summary["distinct_counterfactuals"] <= summary["distinct_states"] <= int(valid.sum())
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_pendulum_paper_objective_xy_view(tmp_path, capsys):
    """The paper's objective is one setting away (--mode contrast), here in the xy view on
    the unit circle."""
    out = tmp_path / "xy"
    assert cli_main(["explain", "--states", "64", "--examples", "2", "--out", str(out), "--view", "xy",
                     "--mode", "contrast", "--no-progress", "--set", "figure_states=0"]) == 0
    printed = capsys.readouterr().out
    assert "view xy" in printed and "contrast mode" in printed and "feasible" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["view"] == "xy" and summary["feasibility"] == "circle" and summary["feasible_share"] == 1.0
    assert set(summary["mean_abs_dx_by_feature"]) == {"cos_theta", "sin_theta", "theta_dot"}
    assert summary["feature_units"] == ["", "", "rad/s"] and summary["output_units"] == ["N·m"]
    assert "same_direction_share" in summary and "mean_fidelity_gap" in summary
    with np.load(out / "results.npz", allow_pickle=False) as arrays:
        assert arrays["x_cf"].shape == (64, 1, 3) and arrays["states"].shape == (64, 3)
        res = arrays["feasibility_residual"][:, 0][arrays["valid"][:, 0]]
        assert np.all(res <= 1e-3)
        # on-policy states lie on the unit circle
        assert np.allclose((arrays["states"][:, :2] ** 2).sum(1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_pendulum_theta_target_mode(tmp_path, capsys):
    out = tmp_path / "theta"
    assert cli_main(["explain", "pendulum", "--view", "theta", "--mode", "target",
                     "--states", "64", "--out", str(out), "--set", "figure_states=0"]) == 0
    printed = capsys.readouterr().out
    assert "target met" in printed and "had theta" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "target" and summary["view"] == "theta"
    assert summary["feasibility"] == "none" and summary["feasible_share"] == 1.0
    assert 0.0 <= summary["target_met_share"] <= 1.0
    with np.load(out / "results.npz", allow_pickle=False) as arrays:
        assert arrays["x_cf"].shape == (64, 1, 2) and arrays["target"].shape == (64, 1)
        assert arrays["observations"].shape == (64, 3)
    assert not (out / "figure.png").exists()


@pytest.mark.slow
def test_pendulum_config_file_then_options(tmp_path, capsys):
    """Options override --set, which overrides the file; xy without the projection
    reports the share of counterfactuals off the circle; a fixed target is used as given."""
    cfg = tmp_path / "p.yaml"
    cfg.write_text("explain:\n  states: 48\n  feasibility: circle\n  mode: target\n  target: 0.0\n"
                   "ppo: {num_timesteps: 10}\n")
    assert cli_main(["explain", "--config", str(cfg), "--set", "states=40", "--states", "32",
                     "--feasibility", "none", "--out", "none", "--examples", "0"]) == 0
    printed = capsys.readouterr().out
    assert "32 states" in printed and "feasibility none" in printed and "target [0.0]" in printed
    assert "wrote" not in printed


def test_pendulum_feasibility_residual_counts_off_circle_points():
    view, *_ = apps.load_pendulum("xy")
    x = np.array([[[1.0, 0.0, 0.0]], [[0.6, 0.6, 1.0]], [[np.nan] * 3]], np.float32)
    res = apps.circle_residual(view, x)
    assert res.shape == (3, 1) and res[0, 0] < 1e-6 and abs(res[1, 0] - 0.28) < 1e-5
    assert np.isnan(res[2, 0])
    theta_view, *_ = apps.load_pendulum("theta")
    assert np.all(apps.circle_residual(theta_view, np.array([[2.5, 3.0], [-3.1, 0.0]], np.float32)) < 1e-6)


def test_pendulum_targets_stay_within_the_torque_limit():
    y = np.array([[0.0], [1.8], [-1.9]], np.float32)
    assert np.allclose(apps.pendulum_targets(y, 0.5), [[0.5], [1.3], [-1.4]])


def test_on_policy_states_are_deterministic():
    view, policy, *_ = apps.load_pendulum("theta")
    a = apps.on_policy_states(policy, view, 50, seed=3)
    b = apps.on_policy_states(policy, view, 50, seed=3)
    assert a.shape == (50, 2) and np.array_equal(a, b)
    assert np.all(np.abs(a[:, 0]) <= np.pi) and np.all(np.abs(a[:, 1]) <= 8.0)


# ------------------------------------------------------------------------ config errors
def test_shipped_config_explain_section_is_the_embedded_default():
    cfg = yaml.safe_load((ROOT / "configs" / "pendulum.yaml").read_text())
    assert cfg["explain"] == apps.PENDULUM_DEFAULTS
    assert "ppo" in cfg and "num_timesteps" in cfg["ppo"]   # scripts/train_pendulum.py's section
    app = apps.get("pendulum")
    assert load_config(str(ROOT / "configs" / "pendulum.yaml"), app.defaults,
                       app.file_sections) == apps.PENDULUM_DEFAULTS
    syn = yaml.safe_load((ROOT / "configs" / "synthetic.yaml").read_text())
    assert syn == apps.SYNTHETIC_DEFAULTS


@pytest.mark.parametrize("text, message", [
    ("explain:\n  statez: 3\n", "unknown keys \\['statez'\\]"),
    ("explain: {states: 3}\npoo: 1\n", "unknown top-level keys \\['poo'\\]"),
    ("explain: [1, 2]\n", "explain section .* must be a mapping"),
    ("states: [unclosed\n", "not valid YAML"),
    ("- 1\n- 2\n", "must hold a mapping"),
    ("states: many\n", "states: expected an integer"),
    ("states: 0\n", "states: expected an integer >= 1"),
    ("mode: why\n", "mode: expected one of"),
    ("view: polar\n", "view: expected one of"),
    ("target: [1, 2]\n", "target: expected 1 number"),
    ("target: abc\n", "target: expected null or 1 number"),
    ("view: theta\nfeasibility: circle\n", "circle' needs the xy view"),
    ("output_bounds: [2, -2]\n", "output_bounds: lower 2.0 exceeds upper"),
    ("alpha: -1\n", "alpha: expected a number >= 0"),
    ("mode: contrast\ntarget_rounds: 16\n", "target_rounds moves counterfactuals .* set mode=target or mode=change"),
    ("mode: target\ntarget_rounds: -1\n", "target_rounds: expected an integer >= 0"),
])
def test_pendulum_bad_config_gives_a_clear_error(tmp_path, text, message):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    with pytest.raises(SystemExit, match=message):
        cli_main(["explain", "pendulum", "--config", str(cfg), "--out", "none"])


def test_missing_config_file_and_bad_overrides(tmp_path):
    with pytest.raises(SystemExit, match="cannot read config"):
        cli_main(["explain", "--config", str(tmp_path / "nope.yaml")])
    with pytest.raises(SystemExit, match="unknown key 'statez' in --set"):
        cli_main(["explain", "--set", "statez=3"])
    with pytest.raises(SystemExit, match="--set expects KEY=VALUE"):
        cli_main(["explain", "--set", "states"])
    with pytest.raises(SystemExit, match="--view is not a setting of synthetic"):
        cli_main(["explain", "synthetic", "--view", "xy"])
