"""The docking environment: harbour geometry as data, the 8 observations, reward, termination."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from brax import envs as brax_envs
from brax.envs.wrappers import training as brax_training

from lmtcfe_jax import envs
from lmtcfe_jax.envs import docking as dk

ENV = envs.make("docking")
BERTH = np.asarray(ENV.berth, np.float64)


def _state(x, y, psi, u=0.0, v=0.0, r=0.0):
    return ENV.state_from(dk.VesselState(eta=jnp.asarray([x, y, psi]), nu=jnp.asarray([u, v, r])))


def test_make_and_registration():
    assert isinstance(ENV, dk.DockingEnv)
    assert ENV.episode_length == envs.EPISODE_LENGTHS["docking"] == 400
    assert ENV.observation_size == 8 and ENV.action_size == 5 and ENV.dt == 0.25
    assert ENV.observation_names == ("x_berth", "y_berth", "psi_berth", "d_obs", "psi_obs", "u", "v", "r")
    assert isinstance(brax_envs.get_environment("lmtcfe_docking"), dk.DockingEnv)
    with open(dk.CONFIG_PATH) as fh:
        cfg = yaml.safe_load(fh)
    assert cfg["episode_length"] == ENV.episode_length
    assert cfg["harbour"] == dk.DEFAULT_HARBOUR  # the packaged fallback is the config


def test_harbour_geometry_is_data():
    h = dk.load_harbour()
    assert len(ENV.segments) == len(h["walls"]) + 4 * len(h["obstacles"])
    h2 = copy.deepcopy(h)
    h2["obstacles"] = h2["obstacles"][:1]
    h2["berth"] = [38.64, 25.0, np.pi / 2]
    env2 = dk.DockingEnv(harbour=h2)
    assert len(env2.segments) == len(h["walls"]) + 4
    s = env2.state_from(dk.VesselState(eta=jnp.asarray([30.0, 25.0, 0.0]), nu=jnp.zeros(3)))
    np.testing.assert_allclose(np.asarray(s.obs[:2]), [8.64, 0.0], atol=1e-5)


def test_observations_at_the_berth_and_body_frame():
    s = _state(*BERTH, u=0.05, v=-0.02, r=0.01)
    obs = np.asarray(s.obs)
    np.testing.assert_allclose(obs[:3], 0.0, atol=1e-6)
    assert obs[3] == pytest.approx(1.0, abs=1e-4)          # hull 1 m off the quay
    assert obs[4] < 0                                        # the quay is to port (north, heading east)
    np.testing.assert_allclose(obs[5:], [0.05, -0.02, 0.01], atol=1e-7)
    # 6 m south of the berth, heading north: berth 6 m ahead; heading error +90°
    obs = np.asarray(_state(BERTH[0] - 6, BERTH[1], 0.0).obs)
    np.testing.assert_allclose(obs[:3], [6.0, 0.0, np.pi / 2], atol=1e-5)
    # same point heading west (psi = -90°): the berth is to starboard... of a west-heading
    # vessel north is to starboard: y~ = +6
    obs = np.asarray(_state(BERTH[0] - 6, BERTH[1], -np.pi / 2).obs)
    np.testing.assert_allclose(obs[:2], [0.0, 6.0], atol=1e-5)
    assert abs(obs[2]) == pytest.approx(np.pi, abs=1e-5)       # wrapped to [-pi, pi)


def test_nearest_obstacle_distance_and_bearing_by_hand():
    # heading north, bow 2 m south of the pier's south-west corner region: the pier is the
    # rectangle x 33..40, y 19..20; vessel centre at (29, 19.5), bow at x = 30.5
    obs = np.asarray(_state(29.0, 19.5, 0.0).obs)
    assert obs[3] == pytest.approx(2.5, abs=1e-4)           # bow edge to the pier's south side
    # the nearest point (33, ~19.5) lies dead ahead
    assert abs(obs[4]) < 0.15
    # beam-on to the pier, heading east at x = 31: starboard side (x = 31 - 0.36) is 2.36 m
    # from the west basin wall? no: the pier is 2 m north (x = 33) of the port side (x = 31.36)
    obs = np.asarray(_state(31.0, 19.5, np.pi / 2).obs)
    assert obs[3] == pytest.approx(33.0 - 31.36, abs=1e-4)
    assert obs[4] == pytest.approx(-np.pi / 2, abs=0.3)      # to port
    # near the west wall (y = 0): vessel at y = 2 heading north: side 2 - 0.36 from the wall
    obs = np.asarray(_state(20.0, 2.0, 0.0).obs)
    assert obs[3] == pytest.approx(1.64, abs=1e-4)
    assert obs[4] == pytest.approx(-np.pi / 2, abs=1e-3)


def _plain_nearest_obstacle(eta):
    """The hull-to-segments distance and nearest point of one pose, written plainly (every
    hull corner and edge against every segment) and differentiated by JAX itself."""
    c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
    hull = eta[:2] + jnp.asarray(ENV.corners) @ jnp.array([[c, s], [-s, c]])
    seg = jnp.asarray(ENV.segments)

    def to_segment(p, a, b):
        t = jnp.clip(jnp.sum((p - a) * (b - a), -1) / jnp.sum((b - a) ** 2, -1), 0.0, 1.0)
        q = a + t[..., None] * (b - a)
        return jnp.sqrt(jnp.sum((p - q) ** 2, -1)), q

    def cross(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])

    p0, p1 = hull[:, None], jnp.roll(hull, -1, 0)[:, None]
    q0, q1 = seg[None, :, 0], seg[None, :, 1]
    (d1, n1), (d2, n2) = to_segment(p0, q0, q1), to_segment(p1, q0, q1)
    d3, _ = to_segment(q0, p0, p1)
    d4, _ = to_segment(q1, p0, p1)
    crossing = (cross(p0, p1, q0) * cross(p0, p1, q1) < 0) & (cross(q0, q1, p0) * cross(q0, q1, p1) < 0)
    d = jnp.where(crossing[..., None], 0.0, jnp.stack([d1, d2, d3, d4], -1))
    pts = jnp.stack([n1, n2, jnp.broadcast_to(q0, n1.shape), jnp.broadcast_to(q1, n1.shape)], -2)
    w = (d <= jnp.min(d) + dk.TIE_TOLERANCE).astype(d.dtype)
    return jnp.min(d), jnp.sum(w[..., None] * pts, (0, 1, 2)) / jnp.sum(w)


def test_nearest_obstacle_and_its_derivatives_equal_the_plain_geometry():
    # nearest_obstacle is batched and its JVP is hand-written (from the nearest candidates
    # only); both must agree with the plain per-pose geometry and JAX's own derivatives.
    rng = np.random.default_rng(3)
    eta = np.stack([rng.uniform(-1, 41, 2000), rng.uniform(-1, 31, 2000), rng.uniform(-np.pi, np.pi, 2000)],
                   -1).astype(np.float32)
    d, point = jax.jit(ENV.nearest_obstacle)(eta)
    d_ref, point_ref = jax.jit(jax.vmap(_plain_nearest_obstacle))(eta)
    np.testing.assert_allclose(d, d_ref, atol=2e-5)
    np.testing.assert_allclose(point, point_ref, atol=2e-5)
    jac, jac_ref = (jax.jit(jax.vmap(jax.jacfwd(f)))(eta) for f in (ENV.nearest_obstacle, _plain_nearest_obstacle))
    np.testing.assert_allclose(jac[0], jac_ref[0], atol=1e-3)
    np.testing.assert_allclose(jac[1], jac_ref[1], atol=1e-3)
    # the rule is linear in batched tangents, and reverse mode transposes it
    along = lambda t: jax.jvp(ENV.nearest_obstacle, (jnp.asarray(eta),), (jnp.asarray(t, jnp.float32),))[1]
    columns = [along(np.broadcast_to(np.eye(3)[k], eta.shape)) for k in range(3)]
    tangent = rng.normal(size=eta.shape).astype(np.float32)
    d_dot, point_dot = along(tangent)
    np.testing.assert_allclose(d_dot, sum(c[0] * tangent[:, k] for k, c in enumerate(columns)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(point_dot, sum(c[1] * tangent[:, k, None] for k, c in enumerate(columns)),
                               rtol=1e-5, atol=1e-5)
    grad = jax.grad(lambda e: jnp.sum(ENV.nearest_obstacle(e)[0]))(jnp.asarray(eta))
    np.testing.assert_allclose(grad, np.stack([c[0] for c in columns], -1), rtol=1e-5, atol=1e-6)
    # one pose (3,) gives a scalar and a (2,) point
    one_d, one_point = ENV.nearest_obstacle(eta[7])
    assert one_d.shape == () and one_point.shape == (2,)
    np.testing.assert_allclose(one_d, d[7], atol=1e-6)


def test_collision_ends_the_episode():
    # the hull overlapping the pier
    s = ENV.step(_state(33.5, 19.5, 0.0, u=0.5), jnp.zeros(5))
    assert float(s.done) == 1.0 and float(s.metrics["collision"]) == 1.0
    assert float(s.metrics["success"]) == 0.0
    assert float(s.reward) < -ENV.reward_cfg["collision"] + 1.0
    assert s.done.dtype == jnp.float32
    # a beam touching the quay
    s = ENV.step(_state(39.7, 25.0, np.pi / 2), jnp.zeros(5))
    assert float(s.metrics["collision"]) == 1.0
    # clear water: not done
    s = ENV.step(_state(20.0, 15.0, 0.0), jnp.zeros(5))
    assert float(s.done) == 0.0


def test_success_at_the_berth_slow_and_not_when_fast():
    s = ENV.step(_state(BERTH[0] - 0.2, BERTH[1] + 0.2, BERTH[2] + 0.1), jnp.zeros(5))
    assert float(s.done) == 1.0 and float(s.metrics["success"]) == 1.0
    assert float(s.reward) > ENV.reward_cfg["success"] - 1.0
    # too fast
    s = ENV.step(_state(*BERTH, u=0.4), jnp.zeros(5))
    assert float(s.metrics["success"]) == 0.0
    # heading off by 20°
    s = ENV.step(_state(*BERTH[:2], BERTH[2] + np.radians(20)), jnp.zeros(5))
    assert float(s.metrics["success"]) == 0.0


def test_reward_rewards_progress_towards_the_berth():
    toward = ENV.step(_state(BERTH[0] - 8, BERTH[1], 0.0, u=0.6), jnp.zeros(5))
    away = ENV.step(_state(BERTH[0] - 8, BERTH[1], np.pi, u=0.6), jnp.zeros(5))
    assert float(toward.reward) > 0.1 > 0 > float(away.reward)


def test_start_distribution():
    s = jax.jit(jax.vmap(ENV.reset))(jax.random.split(jax.random.PRNGKey(0), 1000))
    eta, nu = np.asarray(s.pipeline_state.eta), np.asarray(s.pipeline_state.nu)
    st = ENV.start
    assert np.all((eta[:, 0] >= st["x"][0]) & (eta[:, 0] <= st["x"][1]))
    assert np.all((eta[:, 1] >= st["y"][0]) & (eta[:, 1] <= st["y"][1]))
    assert np.all(np.asarray(s.obs[:, 3]) >= st["min_clearance"])
    bearing = np.arctan2(BERTH[1] - eta[:, 1], BERTH[0] - eta[:, 0])
    off = np.angle(np.exp(1j * (eta[:, 2] - bearing)))
    assert np.all(np.abs(off) <= st["heading_noise"] + 1e-5)
    dist = np.hypot(*(BERTH[:2] - eta[:, :2]).T)
    assert dist.min() > 4.0 and dist.max() < 20.0
    assert np.all(nu[:, 1:] == 0) and np.all((nu[:, 0] >= 0) & (nu[:, 0] <= 0.3))
    assert np.all(np.asarray(s.done) == 0) and s.obs.dtype == jnp.float32
    assert len(np.unique(eta[:, 0])) > 990


def test_brax_training_wrappers_auto_reset():
    env = brax_training.wrap(envs.make("docking"), episode_length=ENV.episode_length)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(1), 4))
    step = jax.jit(env.step)
    # drive full ahead: the vessels hit something or time out, and are reset in place
    for _ in range(60):
        state = step(state, jnp.tile(jnp.asarray([0.0, 1.0, 0.0, 1.0, 0.0]), (4, 1)))
        assert np.all(np.isfinite(np.asarray(state.obs)))
    assert state.obs.shape == (4, 8) and state.done.dtype == jnp.float32


def test_evaluate_random_policy_runs():
    r = dk.evaluate(ENV, dk.random_command(ENV), jax.random.PRNGKey(0), 16, episode_length=40)
    assert r["success"].shape == (16,) and np.all(r["steps"] <= 40)
    assert np.all((r["success"] + r["collision"]) <= 1)


def test_docking_view():
    from lmtcfe_jax import views
    v = views.get("docking")
    assert v is views.get("docking", "obs") and views.names("docking") == ["obs", "pose"]
    assert v.feature_names == ENV.observation_names and v.feature_units == dk.OBSERVATION_UNITS
    assert views.get("pendulum").name == "xy"
    s = jax.jit(jax.vmap(ENV.reset))(jax.random.split(jax.random.PRNGKey(2), 500))
    obs = np.asarray(s.obs)
    np.testing.assert_array_equal(np.asarray(v.from_observation(obs)), obs)
    assert np.all(obs >= v.lower) and np.all(obs <= v.upper)
