"""Feasibility projections: physical constraints between features that the solver keeps
at every step (the paper's "adding constraints" remedy for infeasible counterfactuals).

A projection is a hashable object with

* ``project(point (m,), lower (m,), upper (m,)) -> (m,)``: a nearest point of the
  constraint set inside the box ``[lower, upper]`` (NaN where the two do not meet);
* ``residual(x (..., m)) -> (...)``: how far states are from satisfying the constraint.

Pass one to ``explain(..., feasibility=...)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class UnitCircle:
    """Features ``x`` and ``y`` on the circle x² + y² = radius², e.g. the pendulum's
    (cos θ, sin θ). The projection is exact: the nearest point of the circle's arcs
    inside the box is the radial projection when that lies in the box, else an end of
    an arc, where the circle crosses a side of the box."""

    x: int = 0
    y: int = 1
    radius: float = 1.0

    def residual(self, states: jax.Array) -> jax.Array:
        """|x² + y² − radius²| per state: (..., m) -> (...)."""
        a, b = states[..., self.x], states[..., self.y]
        return jnp.abs(a * a + b * b - self.radius ** 2)

    def project(self, point: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
        R = jnp.asarray(self.radius, point.dtype)
        a, b = point[self.x], point[self.y]
        lo_a, hi_a, lo_b, hi_b = lower[self.x], upper[self.x], lower[self.y], upper[self.y]
        r = jnp.sqrt(a * a + b * b)
        radial = jnp.where(r > 0, jnp.stack([a, b]) * R / jnp.where(r > 0, r, 1.0),
                           jnp.stack([R, jnp.zeros_like(R)]))

        def crossings(c):  # the circle's points whose other coordinate is c
            h = jnp.sqrt(jnp.maximum(R * R - c * c, 0.0))
            return jnp.where(jnp.abs(c) <= R, h, jnp.nan)

        ha_lo, ha_hi, hb_lo, hb_hi = crossings(lo_a), crossings(hi_a), crossings(lo_b), crossings(hi_b)
        candidates = jnp.stack([
            radial,
            jnp.stack([lo_a, ha_lo]), jnp.stack([lo_a, -ha_lo]),
            jnp.stack([hi_a, ha_hi]), jnp.stack([hi_a, -ha_hi]),
            jnp.stack([hb_lo, lo_b]), jnp.stack([-hb_lo, lo_b]),
            jnp.stack([hb_hi, hi_b]), jnp.stack([-hb_hi, hi_b]),
        ])                                                            # (9, 2)
        inside = (jnp.all(jnp.isfinite(candidates), axis=1)
                  & (candidates[:, 0] >= lo_a) & (candidates[:, 0] <= hi_a)
                  & (candidates[:, 1] >= lo_b) & (candidates[:, 1] <= hi_b))
        distance = jnp.where(inside, jnp.sum((candidates - jnp.stack([a, b])) ** 2, axis=1), jnp.inf)
        best = candidates[jnp.argmin(distance)]
        best = jnp.where(jnp.any(inside), best, jnp.nan)
        return point.at[self.x].set(best[0]).at[self.y].set(best[1])
