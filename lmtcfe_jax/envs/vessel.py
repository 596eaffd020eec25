"""The 3-DOF docking vessel (ReVolt-class 1:20 model ship) in pure JAX.

Fossen's manoeuvring model in the horizontal plane, every figure in ``docs/vessel.md``:

* kinematics ``η̇ = R(ψ) ν``, η = (x north, y east, ψ heading from north towards east),
  ν = (u surge, v sway, r yaw rate) in the body frame (x forward, y starboard);
* kinetics ``M ν̇ + C(ν) ν + D(ν) ν = τ`` with ``M = M_RB + M_A`` (added mass),
  ``C = C_RB + C_A`` (skew-symmetric, so it does no work) and diagonal linear plus
  quadratic damping ``D(ν) ν = (d_u u + d_uu |u| u, d_v v + d_vv |v| v, d_r r + d_rr |r| r)``;
* thrusters: a bow tunnel thruster (lateral force only) and two stern azimuth thrusters;
  ``τ = Σ_i (F_i cos α_i, F_i sin α_i, x_i F_i sin α_i − y_i F_i cos α_i)``.

The 5 normalised actions ``a ∈ [−1, 1]⁵`` scale to the physical command
``(F_bow, F_port, α_port, F_stbd, α_stbd)`` by :data:`ACTION_SCALE` (N, N, rad, N, rad).
Thruster dynamics (lags, azimuth rate limits) are not modelled: the command acts at once,
so (η, ν) is the whole state. Integration: classic RK4 with fixed substeps.

With these figures the hull is directionally unstable at speed: the Munk moment
``(X_u̇ − Y_v̇) u v`` outweighs the yaw damping above u ≈ 0.63 m/s (the linearised sway-yaw
stiffness ``d_v (d_r − Y_ṙ u) − (m − X_u̇)(X_u̇ − Y_v̇) u²`` changes sign), so straight
motion at speed needs steering, as for many real hulls.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

RHO = 1025.0            # water density, kg/m³
VOLUME = 0.268          # displaced volume ∇, m³
LENGTH = 3.0            # length over all, m
BEAM = 0.72             # m
MASS = 257.0            # hull 157 kg + payload 100 kg

# Physical limits of the command (F_bow, F_port, α_port, F_stbd, α_stbd).
ACTION_SCALE = (14.0, 25.0, np.pi / 2, 25.0, np.pi / 2)
ACTION_NAMES = ("F_bow", "F_port", "alpha_port", "F_stbd", "alpha_stbd")
ACTION_UNITS = ("N", "N", "rad", "N", "rad")


@dataclasses.dataclass(frozen=True)
class VesselParams:
    """Figures of the model (SI units); defaults are those of ``docs/vessel.md``."""

    m: float = MASS
    iz: float = MASS / VOLUME * 0.310          # ≈ 297 kg·m²
    xg: float = 0.0
    x_udot: float = -0.0253 * RHO * VOLUME     # ≈ −6.95 kg
    y_vdot: float = -0.1802 * RHO * VOLUME     # ≈ −49.5 kg
    y_rdot: float = -0.0085 * LENGTH * RHO * VOLUME  # ≈ −7.0 kg·m (= N_v̇)
    n_rdot: float = -0.0099 * LENGTH ** 2 * RHO * VOLUME  # ≈ −24.5 kg·m²
    d_u: float = 25.0
    d_uu: float = 10.0
    d_v: float = 100.0
    d_vv: float = 150.0
    d_r: float = 40.0
    d_rr: float = 30.0
    # thruster positions (x forward, y starboard), m: bow tunnel, port azimuth, starboard azimuth
    bow_pos: tuple[float, float] = (1.15, 0.0)
    port_pos: tuple[float, float] = (-1.65, -0.15)
    stbd_pos: tuple[float, float] = (-1.65, 0.15)
    length: float = LENGTH
    beam: float = BEAM

    @property
    def n_vdot(self) -> float:
        return self.y_rdot

    def mass_matrix(self) -> np.ndarray:
        """M = M_RB + M_A (3, 3), symmetric positive definite."""
        m, xg = self.m, self.xg
        return np.array([
            [m - self.x_udot, 0.0, 0.0],
            [0.0, m - self.y_vdot, m * xg - self.y_rdot],
            [0.0, m * xg - self.n_vdot, self.iz - self.n_rdot]])


def rotation(psi):
    """R(ψ): body-frame (u, v, r) -> (ẋ north, ẏ east, ψ̇)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    z, o = jnp.zeros_like(psi), jnp.ones_like(psi)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                      jnp.stack([z, z, o], -1)], -2)


def coriolis(p: VesselParams, nu):
    """C(ν) = C_RB(ν) + C_A(ν) (…, 3, 3), skew-symmetric."""
    u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
    m = p.m
    a = -m * (p.xg * r + v) + p.y_vdot * v + p.y_rdot * r   # (1,3) entry
    b = m * u - p.x_udot * u                               # (2,3) entry
    z = jnp.zeros_like(u)
    return jnp.stack([jnp.stack([z, z, a], -1), jnp.stack([z, z, b], -1),
                      jnp.stack([-a, -b, z], -1)], -2)


def damping(p: VesselParams, nu):
    """D(ν) ν (…, 3): linear plus quadratic, diagonal."""
    u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
    return jnp.stack([p.d_u * u + p.d_uu * jnp.abs(u) * u,
                      p.d_v * v + p.d_vv * jnp.abs(v) * v,
                      p.d_r * r + p.d_rr * jnp.abs(r) * r], -1)


def scale_action(action):
    """Normalised actions (…, 5) in [−1, 1] (clipped) -> (F_bow, F_port, α_port, F_stbd, α_stbd)."""
    return jnp.clip(jnp.asarray(action), -1.0, 1.0) * jnp.asarray(ACTION_SCALE, jnp.float32)


def clip_command(command):
    """The physical command (…, 5) clipped to the thrusters' limits."""
    lim = jnp.asarray(ACTION_SCALE, jnp.float32)
    return jnp.clip(jnp.asarray(command), -lim, lim)


def allocation_matrix(p: VesselParams, alpha_port, alpha_stbd):
    """B(α) (…, 3, 3): τ = B(α) (F_bow, F_port, F_stbd) for azimuth angles α."""
    def col(x, y, alpha):
        c, s = jnp.cos(alpha), jnp.sin(alpha)
        return jnp.stack([c, s, x * s - y * c], -1)

    alpha_port, alpha_stbd = jnp.asarray(alpha_port), jnp.asarray(alpha_stbd)
    bow = col(p.bow_pos[0], p.bow_pos[1], jnp.full_like(alpha_port, np.pi / 2))
    bow = bow.at[..., 0].set(0.0)  # exactly lateral
    return jnp.stack([bow, col(*p.port_pos, alpha_port), col(*p.stbd_pos, alpha_stbd)], -1)


def thrust(p: VesselParams, command):
    """τ (…, 3) = (X, Y, N) of the physical command (F_bow, F_port, α_port, F_stbd, α_stbd).

    Equal to ``allocation_matrix(p, α_port, α_stbd) @ (F_bow, F_port, F_stbd)``, summed term by
    term so that mirror-symmetric azimuth commands give exactly zero sway force and yaw moment
    (the hull is directionally unstable above about 0.6 m/s: a rounding error would grow)."""
    command = jnp.asarray(command)
    fb, fp, ap, fs, as_ = (command[..., i] for i in range(5))
    xp, yp = p.port_pos
    xs, ys = p.stbd_pos
    xb, _ = p.bow_pos
    cp, sp, cs, ss = fp * jnp.cos(ap), fp * jnp.sin(ap), fs * jnp.cos(as_), fs * jnp.sin(as_)
    x = cp + cs
    y = fb + (sp + ss)
    n = xb * fb + ((xp * sp + xs * ss) - (yp * cp + ys * cs))
    return jnp.stack([x, y, n], -1)


def derivatives(p: VesselParams, eta, nu, tau):
    """(η̇, ν̇) for state (η, ν) (…, 3) each and generalised force τ (…, 3)."""
    minv = jnp.asarray(np.linalg.inv(p.mass_matrix()), nu.dtype)
    eta_dot = jnp.einsum("...ij,...j->...i", rotation(eta[..., 2]), nu)
    rhs = tau - jnp.einsum("...ij,...j->...i", coriolis(p, nu), nu) - damping(p, nu)
    nu_dot = jnp.einsum("ij,...j->...i", minv, rhs)
    return eta_dot, nu_dot


def rk4_step(p: VesselParams, eta, nu, tau, dt: float, substeps: int = 1):
    """Advance (η, ν) by ``dt`` seconds under constant τ with ``substeps`` RK4 steps."""
    h = dt / substeps

    def one(carry, _):
        e, n = carry
        k1e, k1n = derivatives(p, e, n, tau)
        k2e, k2n = derivatives(p, e + 0.5 * h * k1e, n + 0.5 * h * k1n, tau)
        k3e, k3n = derivatives(p, e + 0.5 * h * k2e, n + 0.5 * h * k2n, tau)
        k4e, k4n = derivatives(p, e + h * k3e, n + h * k3n, tau)
        e = e + h / 6.0 * (k1e + 2 * k2e + 2 * k3e + k4e)
        n = n + h / 6.0 * (k1n + 2 * k2n + 2 * k3n + k4n)
        return (e, n), None

    (eta, nu), _ = jax.lax.scan(one, (eta, nu), None, length=substeps)
    return eta, nu


def kinetic_energy(p: VesselParams, nu):
    """½ νᵀ M ν (…,), J."""
    m = jnp.asarray(p.mass_matrix(), nu.dtype)
    return 0.5 * jnp.einsum("...i,ij,...j->...", nu, m, nu)


def hull_corners(p: VesselParams):
    """(4, 2) corners of the hull rectangle in the body frame (x forward, y starboard)."""
    hl, hb = p.length / 2, p.beam / 2
    return np.array([[hl, -hb], [hl, hb], [-hl, hb], [-hl, -hb]], np.float32)


__all__ = ["ACTION_NAMES", "ACTION_SCALE", "ACTION_UNITS", "VesselParams", "allocation_matrix",
           "clip_command", "coriolis", "damping", "derivatives", "hull_corners", "kinetic_energy",
           "rk4_step", "rotation", "scale_action", "thrust"]
