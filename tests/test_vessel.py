"""Physics of the 3-DOF docking vessel (lmtcfe_jax.envs.vessel)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax.envs import vessel as vs

P = vs.VesselParams()


def _simulate(command, seconds, eta0=(0.0, 0.0, 0.0), nu0=(0.0, 0.0, 0.0), dt=0.25, substeps=4):
    tau = vs.thrust(P, jnp.asarray(command, jnp.float32))
    steps = int(round(seconds / dt))

    @jax.jit
    def run(eta, nu):
        def body(c, _):
            e, n = vs.rk4_step(P, c[0], c[1], tau, dt, substeps)
            return (e, n), (e, n)

        return jax.lax.scan(body, (eta, nu), None, length=steps)[1]

    etas, nus = run(jnp.asarray(eta0, jnp.float32), jnp.asarray(nu0, jnp.float32))
    return np.asarray(etas, np.float64), np.asarray(nus, np.float64)


def test_figures_of_the_docs():
    assert P.iz == pytest.approx(297.3, abs=0.1)
    assert P.x_udot == pytest.approx(-6.95, abs=0.01)
    assert P.y_vdot == pytest.approx(-49.5, abs=0.1)
    assert P.y_rdot == pytest.approx(-7.0, abs=0.01) and P.n_vdot == P.y_rdot
    assert P.n_rdot == pytest.approx(-24.5, abs=0.05)
    m = P.mass_matrix()
    np.testing.assert_allclose(m, m.T)
    assert np.all(np.linalg.eigvalsh(m) > 0)
    assert vs.ACTION_SCALE == (14.0, 25.0, np.pi / 2, 25.0, np.pi / 2)


def test_full_forward_thrust_settles_where_thrust_equals_damping():
    _, nus = _simulate([0.0, 25.0, 0.0, 25.0, 0.0], 60.0)
    # 50 N = d_u u + d_uu u^2  ->  u* = (-d_u + sqrt(d_u^2 + 4 d_uu 50)) / (2 d_uu) ≈ 1.31 m/s
    u_star = (-P.d_u + np.sqrt(P.d_u ** 2 + 4 * P.d_uu * 50.0)) / (2 * P.d_uu)
    assert u_star == pytest.approx(1.31, abs=0.01)
    assert nus[-1, 0] == pytest.approx(u_star, rel=1e-4)
    assert np.all(np.diff(nus[:, 0]) >= -1e-6)            # monotone rise, no overshoot
    # Exact by design: thrust() sums the mirrored terms so that they cancel exactly, and
    # every sway and yaw term is then a product with 0 (a rounding error would grow).
    assert np.all(nus[:, 1:] == 0.0)                       # straight: no sway, no yaw
    # full reverse thrust: the same speed backwards
    _, back = _simulate([0.0, -25.0, 0.0, -25.0, 0.0], 60.0)
    assert back[-1, 0] == pytest.approx(-u_star, rel=1e-4)


def test_zero_thrust_kinetic_energy_only_decays():
    rng = np.random.default_rng(0)
    for nu0 in [(1.2, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, 0.0, 0.4), *rng.uniform(-1, 1, (5, 3)) * [1.3, 0.6, 0.5]]:
        _, nus = _simulate([0.0] * 5, 40.0, nu0=nu0, dt=0.25)
        e = np.asarray(vs.kinetic_energy(P, jnp.asarray(nus, jnp.float32)), np.float64)
        e0 = float(vs.kinetic_energy(P, jnp.asarray(nu0, jnp.float32)))
        e = np.concatenate([[e0], e])
        assert np.all(np.diff(e) <= 1e-6 * max(e0, 1e-9)), nu0
        assert e[-1] < 0.05 * e0


def test_power_balance_coriolis_does_no_work():
    """νᵀ C(ν) ν = 0 and dT/dt = νᵀ(τ − D ν), the skew-symmetric C."""
    nu = jnp.asarray(np.random.default_rng(1).normal(size=(100, 3)), jnp.float32)
    c = vs.coriolis(P, nu)
    np.testing.assert_allclose(np.asarray(c + jnp.swapaxes(c, -1, -2)), 0.0, atol=1e-4)
    work = jnp.einsum("bi,bij,bj->b", nu, c, nu)
    np.testing.assert_allclose(np.asarray(work), 0.0, atol=1e-3)


@pytest.mark.parametrize("force,angle", [(25.0, 0.0), (10.0, 0.4), (-20.0, -0.9), (25.0, np.pi / 2)])
def test_symmetric_azimuth_forces_give_no_sway_or_yaw(force, angle):
    # equal forces, mirrored angles (toe-in/out); the bow thruster off
    command = [0.0, force, angle, force, -angle]
    tau = np.asarray(vs.thrust(P, jnp.asarray(command, jnp.float32)))
    assert tau[1] == 0.0 and tau[2] == 0.0  # exact by design, see vs.thrust
    assert tau[0] == pytest.approx(2 * force * np.cos(angle), abs=1e-4)
    etas, nus = _simulate(command, 30.0)
    assert np.all(nus[:, 1:] == 0.0) and np.all(etas[:, 1:] == 0.0)


def test_thrust_allocation_by_hand():
    # bow 14 N to starboard: Y = 14, N = 1.15 * 14
    b = np.asarray(vs.allocation_matrix(P, jnp.float32(0.0), jnp.float32(0.0)))
    np.testing.assert_allclose(b @ [14.0, 0, 0], [0.0, 14.0, 16.1], atol=1e-5)
    # port azimuth forward 25 N (at y = -0.15): N = -y F = +3.75 (turns to starboard)
    np.testing.assert_allclose(b @ [0, 25.0, 0], [25.0, 0.0, 3.75], atol=1e-5)
    np.testing.assert_allclose(b @ [0, 0, 25.0], [25.0, 0.0, -3.75], atol=1e-5)
    # both azimuths at +90°, 20 N each: Y = 40, N = 2 * (-1.65 * 20) = -66
    b = np.asarray(vs.allocation_matrix(P, jnp.float32(np.pi / 2), jnp.float32(np.pi / 2)))
    np.testing.assert_allclose(b @ [0, 20.0, 20.0], [0.0, 40.0, -66.0], atol=1e-4)
    # pure sway: bow 14 N, both azimuths at +90° with F (1.15 * 14 = 2 * 1.65 F -> F = 4.879)
    f = 1.15 * 14 / 3.3
    np.testing.assert_allclose(b @ [14.0, f, f], [0.0, 14 + 2 * f, 0.0], atol=1e-4)
    # port 25 N at 30°, starboard -10 N at -45°
    a_p, a_s = np.radians(30), np.radians(-45)
    b = np.asarray(vs.allocation_matrix(P, jnp.float32(a_p), jnp.float32(a_s)))
    X = 25 * np.cos(a_p) - 10 * np.cos(a_s)
    Y = 25 * np.sin(a_p) - 10 * np.sin(a_s)
    N = (-1.65 * 25 * np.sin(a_p) + 0.15 * 25 * np.cos(a_p)) + (-1.65 * -10 * np.sin(a_s) - 0.15 * -10 * np.cos(a_s))
    np.testing.assert_allclose(b @ [0, 25.0, -10.0], [X, Y, N], atol=1e-4)
    # thrust() is the allocation matrix applied to the forces
    cmd = jnp.asarray([5.0, 25.0, a_p, -10.0, a_s], jnp.float32)
    np.testing.assert_allclose(np.asarray(vs.thrust(P, cmd)), b @ [5.0, 25.0, -10.0], atol=1e-4)


def test_scale_and_clip_actions():
    a = jnp.asarray([[1.0, -1.0, 0.5, 2.0, -3.0]])
    np.testing.assert_allclose(np.asarray(vs.scale_action(a)),
                               [[14.0, -25.0, np.pi / 4, 25.0, -np.pi / 2]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(vs.clip_command(jnp.asarray([100.0, -100, 3, 0, -3]))),
                               [14.0, -25.0, np.pi / 2, 0.0, -np.pi / 2], rtol=1e-6)


def test_kinematics_rotate_body_velocity():
    # heading east (psi = 90°), surge 1 m/s: moves east; sway to starboard moves south
    eta = jnp.asarray([0.0, 0.0, np.pi / 2], jnp.float32)
    d_eta, _ = vs.derivatives(P, eta, jnp.asarray([1.0, 0.5, 0.0], jnp.float32), jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(d_eta), [-0.5, 1.0, 0.0], atol=1e-6)


def test_rk4_converges_and_turning_is_stable():
    """A hard turn for 20 s: 4 substeps agree with 32 to 1e-3 m; no blow-up."""
    cmd = [14.0, 25.0, 0.5, 25.0, 0.5]
    e4, n4 = _simulate(cmd, 20.0, substeps=4)
    e32, n32 = _simulate(cmd, 20.0, substeps=32)
    np.testing.assert_allclose(e4[-1, :2], e32[-1, :2], atol=1e-3)
    np.testing.assert_allclose(n4[-1], n32[-1], atol=1e-4)
    assert np.all(np.isfinite(e4)) and np.abs(n4).max() < 2.0
