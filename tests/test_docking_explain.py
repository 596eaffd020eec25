"""`lmtcfe explain docking`: the shipped surrogate's fidelity, the CLI job (tables, figure,
results), the on-policy sampler, the pose reconstruction and the physical feasibility check
(lmtcfe_jax.envs.docking_geometry)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax import apps, envs, policies
from lmtcfe_jax.cli import main as cli_main
from lmtcfe_jax.envs import docking_geometry as geometry
from lmtcfe_jax.envs.docking import VesselState
from lmtcfe_jax.fidelity import FidelityReport
from lmtcfe_jax.rollout import rollout_program

R2_MIN = 0.95   # the shipped tree's R² per output: lmtcfe_jax/policies/docking/surrogate.txt


@pytest.fixture(scope="module")
def env():
    return envs.make("docking")


@pytest.fixture(scope="module")
def sampler(env):
    return apps.docking_sampler(policies.load("docking"), env)   # one compiled rollout


def test_shipped_surrogate_loads_with_its_fidelity():
    tree, meta = policies.load_surrogate("docking")
    assert tree.num_features == 8 and tree.num_outputs == 5
    assert 250 <= tree.num_leaves <= 312
    fid = meta["fidelity"]
    assert min(fid["r2"]) > R2_MIN, fid["r2"]
    assert meta["output_names"] == ["F_bow", "F_port", "alpha_port", "F_stbd", "alpha_stbd"]
    assert meta["feature_names"][3] == "d_obs" and "fidelity_uniform" in meta
    uniform = FidelityReport.from_dict(meta["fidelity_uniform"])
    assert uniform.states == "uniform in the data box" and "uniform in the data box" in str(uniform)


def test_pose_reconstruction_round_trips(env):
    rng = np.random.default_rng(0)
    eta = np.stack([rng.uniform(5, 35, 50), rng.uniform(5, 25, 50), rng.uniform(-3, 3, 50)], -1)
    rel = np.asarray(jax.vmap(lambda e: jnp.concatenate(
        [env.berth_error(e)[2], env.berth_error(e)[1][None]]))(jnp.asarray(eta, jnp.float32)))
    back = geometry.docking_pose(env.berth, rel[:, 0], rel[:, 1], rel[:, 2])
    np.testing.assert_allclose(back[:, :2], eta[:, :2], atol=1e-4)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back[:, 2] - eta[:, 2]))), 0, atol=1e-5)


def test_feasibility_true_for_real_states(env, sampler):
    obs = sampler(jax.random.PRNGKey(1), 256)
    feasible, pose, err = geometry.docking_pose_feasibility(env, obs)
    assert feasible.shape == (256,) and pose.shape == (256, 3)
    assert feasible.mean() == 1.0, err[~feasible]
    # the env's observation of the reconstructed pose is the state itself
    obs_again = np.asarray(jax.vmap(lambda e, nu: env.observe(VesselState(eta=e, nu=nu)))(
        jnp.asarray(pose, jnp.float32), jnp.asarray(obs[:, 5:])))
    np.testing.assert_allclose(obs_again[:, [0, 1, 3, 5, 6, 7]], obs[:, [0, 1, 3, 5, 6, 7]], atol=2e-3)


def test_feasibility_false_for_an_inconsistent_obstacle_observation(env, sampler):
    obs = sampler(jax.random.PRNGKey(2), 16)
    moved = obs.copy()
    moved[:, 3] += 1.0                       # d_obs 1 m off what the pose gives
    assert not geometry.docking_pose_feasibility(env, moved)[0].any()
    nan = obs.copy()
    nan[0] = np.nan
    assert not geometry.docking_pose_feasibility(env, nan)[0][0]


def test_pose_projection_makes_obstacle_observations_follow_the_pose(env, sampler):
    pose = geometry.DockingPose(env)
    obs = jnp.asarray(sampler(jax.random.PRNGKey(3), 8))
    assert float(jnp.max(pose.residual(obs))) < 1e-4        # real states are consistent
    lower, upper = jnp.full(8, -jnp.inf).at[3].set(0.0), jnp.full(8, jnp.inf)
    moved = obs.at[:, 0].add(0.7).at[:, 3].add(2.0)          # x̃ moved, d_obs made up
    projected = jax.vmap(pose.project, (0, None, None))(moved, lower, upper)
    np.testing.assert_array_equal(np.asarray(projected[:, [0, 1, 2, 5, 6, 7]]),
                                  np.asarray(moved[:, [0, 1, 2, 5, 6, 7]]))
    assert geometry.docking_pose_feasibility(env, np.asarray(projected))[0].all()
    # Where the pose's d_obs lies outside the box there is no consistent point: NaN.
    tight = lower.at[3].set(100.0)
    assert np.isnan(np.asarray(pose.project(moved[0], tight, upper))).all()


@pytest.mark.slow
def test_cli_docking_with_the_pose_projection_is_pose_consistent(tmp_path):
    out = tmp_path / "dock_pose"
    assert cli_main(["explain", "docking", "--states", "16", "--mode", "target", "--out", str(out),
                     "--no-progress", "--set", "view=obs", "--set", "feasibility=pose", "--set", "figure_states=0",
                     "--examples", "0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pose_projection"] is True and summary["status"]["ok"] == 16
    assert summary["feasible_share"] == 1.0


def test_samplers_for_the_same_policy_and_env_share_one_rollout_program(env, sampler):
    policy = policies.load("docking")
    steps = apps.DOCKING_ROLLOUT_STEPS
    program = rollout_program(policy, env, env.step_command, steps)
    assert rollout_program(policy, env, env.step_command, steps) is program
    first, again = apps.docking_sampler(policy, env), apps.docking_sampler(policy, env)
    states = first(jax.random.PRNGKey(4), 64)
    np.testing.assert_array_equal(again(jax.random.PRNGKey(4), 64), states)
    np.testing.assert_array_equal(sampler(jax.random.PRNGKey(4), 64), states)   # same file


def test_apps_reexports_the_docking_geometry():
    assert apps.DockingPose is geometry.DockingPose
    assert apps.docking_pose_feasibility is geometry.docking_pose_feasibility
    assert apps.DOCKING_POSE_TOLERANCE == geometry.DOCKING_POSE_TOLERANCE
    with pytest.raises(AttributeError, match="no attribute 'docking_posture'"):
        apps.docking_posture  # noqa: B018


def test_targets_shift_one_thruster():
    y = np.array([[0.0, 20.0, 0.1, 5.0, 0.0], [1.0, -3.0, 0.0, 0.0, 0.0]], np.float32)
    t = apps.docking_targets(y, 1, 10.0)
    np.testing.assert_allclose(t[:, 1], [10.0, 7.0])        # 30 N would exceed 25 N
    np.testing.assert_allclose(np.delete(t, 1, 1), np.delete(y, 1, 1))


@pytest.mark.slow
def test_cli_docking_runs_and_writes_its_files(tmp_path, capsys):
    """The default job: change mode in the pose view with data support; every
    counterfactual a consistent pose, the summary's shares those of the arrays written."""
    out = tmp_path / "dock"
    assert cli_main(["explain", "docking", "--states", "64", "--out", str(out), "--no-progress",
                     "--examples", "2", "--set", "figure_states=2"]) == 0
    printed = capsys.readouterr().out
    assert "states/s" in printed and "pose-consistent" in printed and "F_port" in printed
    assert "view pose" in printed and "change mode" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["application"] == "docking" and summary["states"] == 64 and summary["view"] == "pose"
    assert sum(summary["status"].values()) == 64 and "feasible_share" in summary
    for key in ("first_call_s", "states_per_s", "share_not_ok", "median_fidelity_gap", "change_met_share",
                "fidelity", "mean_abs_dx_by_feature", "in_support_share", "pose_consistent_share",
                "collision_free_share", "median_features_changed", "median_l1_feature_scales",
                "distinct_counterfactuals", "distinct_states"):
        assert key in summary, key
    assert summary["pose_consistent_share"] == 1.0
    with np.load(out / "results.npz", allow_pickle=False) as arrays:
        valid = arrays["valid"][:, 0]
        assert arrays["x_cf"].shape == (64, 1, 6) and arrays["cf_pose"].shape == (64, 1, 3)
        assert arrays["pose_feasible"].shape == (64, 1) and arrays["state_pose"].shape == (64, 3)
        assert arrays["observations"].shape == (64, 8)
        assert summary["collision_free_share"] == round(float(arrays["collision_free"][:, 0][valid].mean()), 4)
        assert summary["change_met_share"] == round(float(arrays["change_met"][:, 0][valid].mean()), 4)
    csv = (out / "explanations.csv").read_text().splitlines()
    assert csv[0].startswith("state,x_berth (m),x_berth_cf (m),d_x_berth (m)")
    assert len(csv) == 1 + int(np.sum(summary["explained_share"] * 64).round())
    assert "| action | F_port | N |" in (out / "explanations.md").read_text()
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_cli_docking_target_mode_immutable_obstacle(tmp_path):
    out = tmp_path / "dock_t"
    assert cli_main(["explain", "docking", "--states", "32", "--mode", "target", "--set", "view=obs",
                     "--immutable-obstacle", "--out", str(out), "--no-progress",
                     "--set", "figure_states=0", "--examples", "0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["immutable_obstacle"] is True and "target_met_share" in summary
    with np.load(out / "results.npz", allow_pickle=False) as a:
        ok = a["valid"][:, 0]
        np.testing.assert_array_equal(a["x_cf"][ok, 0][:, 3:5], a["states"][ok][:, 3:5])
    assert not (out / "figure.png").exists()


def test_docking_config_explain_section_matches_defaults():
    import yaml
    from pathlib import Path
    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "docking.yaml").read_text())
    assert set(cfg) <= set(apps.DOCKING_FILE_SECTIONS)
    assert cfg["explain"] == apps.DOCKING_DEFAULTS


def test_docking_figure_without_pyplot(env, sampler, tmp_path):
    from lmtcfe_jax.explain import explain
    from lmtcfe_jax.viz.docking import plot_explanations
    tree, _ = policies.load_surrogate("docking")
    policy = policies.load("docking")
    states = sampler(jax.random.PRNGKey(3), 8)
    result = explain(tree, states, mode="contrast", black_box=jax.jit(policy), immutable=[3, 4])
    fig = plot_explanations(result, env, num=2, path=tmp_path / "f.png")
    assert fig.canvas.manager is None                     # not a pyplot figure
    assert len(fig.axes) == 4 and (tmp_path / "f.png").stat().st_size > 10000   # harbour and close-up per state
    ax = fig.axes[0]
    assert len(ax.patches) >= 2 + len(env.harbour["obstacles"])   # obstacles, berth, hulls


def test_obstacle_settings_of_the_obs_view_are_refused_in_the_pose_view():
    config = {**apps.DOCKING_DEFAULTS, "states": 4, "immutable_obstacle": True}
    with pytest.raises(apps.ConfigError, match="set view: obs"):
        apps.prepare_docking(config)
