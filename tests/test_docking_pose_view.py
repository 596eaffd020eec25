"""The docking pose view (x̃, ỹ, ψ̃, u, v, r): its observations are the env's, its collision
check is the env's, and its shipped surrogate loads in the current tree format."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax import envs, policies, views
from lmtcfe_jax.apps import docking_sampler
from lmtcfe_jax.envs.docking import VesselState
from lmtcfe_jax.envs.docking_geometry import docking_pose_clearance
from lmtcfe_jax.tree import FlatTree, FlatTreeFormatWarning

ENV = envs.make("docking")
VIEW = views.get("docking", "pose")
POSE_FEATURES = [0, 1, 2, 5, 6, 7]   # the observations the pose view keeps


@pytest.fixture(scope="module")
def on_policy_observations():
    return docking_sampler(policies.load("docking"), ENV)(jax.random.PRNGKey(7), 4000)


def _rollout(command_fn, key, episodes=64, steps=200):
    """(eta (N, 3), obs (N, 8), collided (N,)) of every step of ``episodes`` episodes from the
    start distribution, not stopped at a collision (so the hull goes on into walls)."""
    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(ENV.reset)(jax.random.split(k_reset, episodes))

        def body(state, k):
            state = jax.vmap(ENV.step_command)(state, command_fn(state.obs, k))
            ps = state.pipeline_state
            collided = jax.vmap(lambda e, n: ENV.status(VesselState(eta=e, nu=n))[1])(ps.eta, ps.nu)
            return state, (ps.eta, _observe(ps.eta, ps.nu), collided)

        _, out = jax.lax.scan(body, state, jax.random.split(k_act, steps))
        return out

    eta, obs, collided = (np.asarray(a).reshape((-1,) + a.shape[2:]) for a in run(key))
    return eta, obs, collided > 0


def _observe(eta, nu):
    """The env's observations of states (N, 3), (N, 3)."""
    return jax.vmap(lambda e, n: ENV.observe(VesselState(eta=e, nu=n)))(eta, nu)


def _ramming_command(obs, key):
    """Full ahead on both azimuths, a random bow thrust: into the quay, the pier, the walls."""
    bow = jax.random.uniform(key, (obs.shape[0], 1), jnp.float32, -1.0, 1.0)
    ahead = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 1.0, 0.0], jnp.float32), (obs.shape[0], 4))
    return jnp.concatenate([bow, ahead], -1) * jnp.asarray(ENV.action_scale, jnp.float32)


def _policy_command(obs, key):
    return policies.load("docking")(obs)


def _placed(x, y, psi):
    """(pose-view point (6,), the env's collided flag) of the vessel at rest at η = (x, y, ψ)."""
    ps = VesselState(eta=jnp.asarray([x, y, psi], jnp.float32), nu=jnp.zeros(3, jnp.float32))
    point = np.asarray(VIEW.from_observation(ENV.observe(ps)))
    return point, bool(ENV.status(ps)[1])


def test_the_pose_view_is_registered_beside_the_obs_view():
    assert VIEW.name == "pose" and VIEW.num_features == 6
    assert VIEW.feature_names == ("x_berth", "y_berth", "psi_berth", "u", "v", "r")
    assert VIEW.feature_units == ("m", "m", "rad", "m/s", "m/s", "rad/s")
    obs_view = views.get("docking", "obs")
    np.testing.assert_array_equal(VIEW.lower, obs_view.lower[POSE_FEATURES])
    np.testing.assert_array_equal(VIEW.upper, obs_view.upper[POSE_FEATURES])
    assert VIEW.lower.dtype == VIEW.upper.dtype == np.float32
    assert views.get("docking") is obs_view                   # still the default
    assert views.get("docking", "pose") is VIEW               # built once
    assert views.names("docking") == ["obs", "pose"]
    with pytest.raises(ValueError, match=r"known: \['obs', 'pose'\]"):
        views.get("docking", "polar")


def test_to_observation_gives_the_envs_observations_on_policy(on_policy_observations):
    obs = np.asarray(on_policy_observations)
    x = np.asarray(VIEW.from_observation(obs))
    assert x.shape == (len(obs), 6)
    np.testing.assert_array_equal(x, obs[:, POSE_FEATURES])
    back = np.asarray(jax.jit(VIEW.to_observation)(x))
    # The pose's own features pass through; d_obs, ψ̃_obs come from the reconstructed pose
    # (float32 round-off of η, a few µm at 20 m).
    np.testing.assert_array_equal(back[:, POSE_FEATURES], obs[:, POSE_FEATURES])
    np.testing.assert_allclose(back[:, 3], obs[:, 3], rtol=0, atol=1e-5)
    bearing_error = np.angle(np.exp(1j * (back[:, 4].astype(np.float64) - obs[:, 4])))   # wrapped
    assert np.max(np.abs(bearing_error)) <= 1e-5
    # Batched any way: (..., 6) -> (..., 8).
    np.testing.assert_allclose(np.asarray(VIEW.to_observation(x[:12].reshape(3, 4, 6))),
                               back[:12].reshape(3, 4, 8), rtol=0, atol=1e-5)
    policy = policies.load("docking")
    # Relative too: the network amplifies float32 round-off that XLA's fusion choices change
    # between jax versions and CPUs (2.5e-6 relative seen on jax 0.12).
    np.testing.assert_allclose(np.asarray(jax.jit(VIEW.black_box(policy))(x[:256])),
                               np.asarray(policy(back[:256])), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("command, min_collided", [(_policy_command, 0), (_ramming_command, 500)])
def test_the_clearance_check_agrees_with_the_envs_collisions(command, min_collided):
    eta, obs, collided = _rollout(command, jax.random.PRNGKey(3))
    assert collided.sum() >= min_collided
    clearance, clear = (np.asarray(a) for a in docking_pose_clearance(ENV, VIEW.from_observation(obs)))
    np.testing.assert_array_equal(clear, ~collided)
    # The hull's distance and the env's d_obs are computed along different float32 paths.
    np.testing.assert_allclose(clearance[clear], obs[clear, 3], rtol=1e-5, atol=1e-5)


def test_the_clearance_check_on_placed_poses():
    berth = ENV.berth
    cases = {   # name: (x, y, ψ), whether the env's rule sees the collision
        "at the berth": (berth[0], berth[1], berth[2]),
        "in the basin": (25.0, 15.0, 0.3),
        "across the quay": (39.5, 15.0, 0.0),          # bow 1 m past x = 40
        "across the pier": (33.5, 19.5, 0.0),
        "across the south wall": (20.0, 0.5, np.pi / 2),
        "outside the basin": (45.0, 15.0, 0.0),
    }
    points, env_collided = zip(*(_placed(*eta) for eta in cases.values()))
    clearance, clear = (np.asarray(a) for a in docking_pose_clearance(ENV, np.stack(points)))
    np.testing.assert_array_equal(clear, ~np.array(env_collided))
    np.testing.assert_array_equal(clear, [True, True, False, False, False, False])
    assert clearance[0] == pytest.approx(1.0, abs=1e-4)       # hull 1 m off the quay
    assert clearance[1] > 5.0 and np.all(clearance[2:] == 0.0)

    # The hull wholly inside the moored vessel (x 38..39.7, y 6..11), along it: the env's
    # rule (the distance to the outline) does not see it; the check does.
    point, env_says = _placed(38.85, 8.5, np.pi / 2)
    clearance, clear = (np.asarray(a) for a in docking_pose_clearance(ENV, point))
    assert not env_says and not clear and clearance == 0.0

    clearance, clear = (np.asarray(a) for a in docking_pose_clearance(ENV, np.full(6, np.nan, np.float32)))
    assert np.isnan(clearance) and not clear


def test_the_shipped_pose_surrogate_loads_in_format_2():
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatTreeFormatWarning)
        tree, meta = policies.load_surrogate("docking", "pose")
        obs_tree, _ = policies.load_surrogate("docking")       # the refitted obs tree, too
    assert policies.surrogate_path("docking", "pose").name == "surrogate_pose.npz"
    assert tree.num_features == 6 and tree.num_outputs == 5 and 250 <= tree.num_leaves <= 312
    assert obs_tree.num_features == 8
    for t, m in ((tree, meta), (obs_tree, FlatTree.load_metadata(policies.surrogate_path("docking")))):
        t.validate()
        count = np.asarray(t.support_count)[np.asarray(t.leaf_mask)]
        assert np.all(count >= 1) and count.sum() == m["fidelity"]["num_train"]
    assert meta["view"] == "pose" and tuple(meta["feature_names"]) == VIEW.feature_names
    assert meta["fit"]["estimator"]["feature_groups"] == [[0, 1, 2], [3, 4, 5]]
    assert min(meta["fidelity"]["r2"]) > 0.94, meta["fidelity"]["r2"]   # surrogate_pose.txt
    assert np.all(np.asarray(tree.data_lower) >= VIEW.lower) and np.all(np.asarray(tree.data_upper) <= VIEW.upper)
