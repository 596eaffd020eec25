"""Feasibility projections: physical constraints between features that the solver keeps
at every step (the paper's "adding constraints" remedy for infeasible counterfactuals).

A projection is a hashable object with

* ``project(point (m,), lower (m,), upper (m,)) -> (m,)``: a nearest point of the
  constraint set inside the box ``[lower, upper]`` (NaN where the two do not meet);
* ``residual(x (..., m)) -> (...)``: how far states are from satisfying the constraint;
* ``tighten(lower (..., m), upper (..., m)) -> (lower, upper)``: the bounding box of the
  constraint set within a box (empty, lower > upper, where they do not meet), so that
  leaves' lower bounds on J see the constraint.

Pass one to ``explain(..., feasibility=...)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

# A reported counterfactual on the unit circle: |x² + y² − 1| at or below this (a looser
# check than the solver's, which keeps its points within 1e-4).
FEASIBLE_TOLERANCE = 1e-3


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

    def _crossings(self, lo_a, hi_a, lo_b, hi_b):
        """Points where the circle crosses the box's sides: (..., 8, 2), NaN where not."""
        R = self.radius

        def half_chord(c):  # the other coordinate of the circle's points at coordinate c
            return jnp.where(jnp.abs(c) <= R, jnp.sqrt(jnp.maximum(R * R - c * c, 0.0)), jnp.nan)

        ha_lo, ha_hi, hb_lo, hb_hi = half_chord(lo_a), half_chord(hi_a), half_chord(lo_b), half_chord(hi_b)
        return jnp.stack([
            jnp.stack([lo_a, ha_lo], -1), jnp.stack([lo_a, -ha_lo], -1),
            jnp.stack([hi_a, ha_hi], -1), jnp.stack([hi_a, -ha_hi], -1),
            jnp.stack([hb_lo, lo_b], -1), jnp.stack([-hb_lo, lo_b], -1),
            jnp.stack([hb_hi, hi_b], -1), jnp.stack([-hb_hi, hi_b], -1)], axis=-2)

    @staticmethod
    def _inside(points, lo_a, hi_a, lo_b, hi_b):
        a, b = points[..., 0], points[..., 1]
        return (jnp.isfinite(a) & jnp.isfinite(b) & (a >= lo_a[..., None]) & (a <= hi_a[..., None])
                & (b >= lo_b[..., None]) & (b <= hi_b[..., None]))

    def tighten(self, lower: jax.Array, upper: jax.Array):
        """Bounding box of the circle's arcs inside each box: its crossings with the box
        and the circle's extreme points (+-R, 0), (0, +-R) that lie inside."""
        lo_a, hi_a, lo_b, hi_b = lower[..., self.x], upper[..., self.x], lower[..., self.y], upper[..., self.y]
        R = self.radius
        extremes = jnp.broadcast_to(jnp.asarray([[R, 0.0], [-R, 0.0], [0.0, R], [0.0, -R]], lower.dtype),
                                    lo_a.shape + (4, 2))
        points = jnp.concatenate([self._crossings(lo_a, hi_a, lo_b, hi_b), extremes], axis=-2)
        inside = self._inside(points, lo_a, hi_a, lo_b, hi_b)
        a, b = points[..., 0], points[..., 1]
        lower = lower.at[..., self.x].set(jnp.min(jnp.where(inside, a, jnp.inf), axis=-1))
        upper = upper.at[..., self.x].set(jnp.max(jnp.where(inside, a, -jnp.inf), axis=-1))
        lower = lower.at[..., self.y].set(jnp.min(jnp.where(inside, b, jnp.inf), axis=-1))
        upper = upper.at[..., self.y].set(jnp.max(jnp.where(inside, b, -jnp.inf), axis=-1))
        return lower, upper

    def project(self, point: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
        R = jnp.asarray(self.radius, point.dtype)
        a, b = point[self.x], point[self.y]
        lo_a, hi_a, lo_b, hi_b = lower[self.x], upper[self.x], lower[self.y], upper[self.y]
        r = jnp.sqrt(a * a + b * b)
        radial = jnp.where(r > 0, jnp.stack([a, b]) * R / jnp.where(r > 0, r, 1.0),
                           jnp.stack([R, jnp.zeros_like(R)]))
        candidates = jnp.concatenate([radial[None], self._crossings(lo_a, hi_a, lo_b, hi_b)])  # (9, 2)
        inside = self._inside(candidates, lo_a, hi_a, lo_b, hi_b)
        distance = jnp.where(inside, jnp.sum((candidates - jnp.stack([a, b])) ** 2, axis=1), jnp.inf)
        best = candidates[jnp.argmin(distance)]
        best = jnp.where(jnp.any(inside), best, jnp.nan)
        return point.at[self.x].set(best[0]).at[self.y].set(best[1])
