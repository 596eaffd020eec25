"""Feasibility projections: exactness of the circle projection, and explain() keeping it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lmtcfe_jax import explain
from lmtcfe_jax.feasibility import UnitCircle
from lmtcfe_jax.synthetic import fit_tree


def _dense_arc_nearest(point, lower, upper, samples=200_000):
    t = np.linspace(-np.pi, np.pi, samples)
    arc = np.c_[np.cos(t), np.sin(t)]
    inside = np.all((arc >= lower[:2]) & (arc <= upper[:2]), axis=1)
    if not inside.any():
        return None
    arc = arc[inside]
    return arc[np.argmin(np.sum((arc - point[:2]) ** 2, axis=1))]


def test_circle_projection_is_the_nearest_point_of_the_arc_in_the_box():
    rng = np.random.default_rng(0)
    project = jax.jit(UnitCircle(0, 1).project)
    checked = 0
    for _ in range(300):
        corner = rng.uniform(-1.3, 1.3, (2, 3))
        lower, upper = corner.min(0).astype(np.float32), corner.max(0).astype(np.float32)
        point = rng.uniform(-1.5, 1.5, 3).astype(np.float32)
        expected = _dense_arc_nearest(point, lower, upper)
        got = np.asarray(project(jnp.asarray(point), jnp.asarray(lower), jnp.asarray(upper)))
        if expected is None:
            assert np.all(np.isnan(got[:2])), (point, lower, upper, got)
            continue
        checked += 1
        assert abs(np.hypot(got[0], got[1]) - 1) < 1e-5
        assert np.all(got[:2] >= lower[:2] - 1e-6) and np.all(got[:2] <= upper[:2] + 1e-6)
        # No point of the arc in the box is nearer (up to the sampling resolution).
        assert np.linalg.norm(got[:2] - point[:2]) <= np.linalg.norm(expected - point[:2]) + 1e-4
        assert got[2] == point[2]  # exact: a feature outside the circle's pair is passed through
    assert checked > 100


@pytest.mark.parametrize("mode", ["contrast", "target"])
def test_explain_with_the_projection_gives_feasible_counterfactuals(mode):
    def f(x):  # a controller of (cos θ, sin θ, θ̇)
        return jnp.stack([jnp.sin(2 * x[:, 1]) + 0.3 * x[:, 2] - x[:, 0]], axis=1)

    tree = fit_tree(f, 3, 32, num_samples=6000, seed=1)
    rng = np.random.default_rng(2)
    theta = rng.uniform(-np.pi, np.pi, 128)
    states = np.c_[np.cos(theta), np.sin(theta), rng.uniform(-1, 1, 128)].astype(np.float32)
    # θ̇ held fixed so that every counterfactual has to move along (or off) the circle.
    kwargs = dict(mode=mode, immutable=[2])
    kwargs.update(dict(target=np.array([0.2], np.float32), beta=50.0) if mode == "target" else dict(alpha=5.0))
    circle = UnitCircle(0, 1)
    free = explain(tree, states, **kwargs)
    kept = explain(tree, states, feasibility=circle, **kwargs)
    valid = np.asarray(kept.valid[:, 0])
    assert valid.mean() > 0.5
    x_cf = np.asarray(kept.x_cf[:, 0])[valid]
    assert np.all(np.asarray(circle.residual(x_cf)) <= 1e-4)
    np.testing.assert_array_equal(np.asarray(tree.apply(x_cf)), np.asarray(kept.leaf[:, 0])[valid])
    # The constraint can only make the optimum worse; without it most are infeasible.
    both = valid & np.asarray(free.valid[:, 0])
    assert np.all(np.asarray(kept.objective[:, 0])[both] >= np.asarray(free.objective[:, 0])[both] - 1e-5)
    free_residual = np.asarray(circle.residual(np.asarray(free.x_cf[:, 0])[np.asarray(free.valid[:, 0])]))
    assert (free_residual > 1e-3).mean() > 0.2


def test_bad_feasibility_object_is_named():
    tree = fit_tree(lambda x: x[:, :1], 2, 4, num_samples=500)
    with pytest.raises(TypeError, match="feasibility to have project"):
        explain(tree, np.zeros((2, 2)), feasibility=object())


def test_tightened_box_is_the_bounding_box_of_the_arc():
    rng = np.random.default_rng(3)
    circle = UnitCircle(0, 1)
    corners = rng.uniform(-1.3, 1.3, (200, 2, 3))
    lower, upper = corners.min(1).astype(np.float32), corners.max(1).astype(np.float32)
    tight_lower, tight_upper = (np.asarray(a) for a in jax.jit(circle.tighten)(lower, upper))
    t = np.linspace(-np.pi, np.pi, 100_000)
    arc = np.c_[np.cos(t), np.sin(t)]
    for i in range(len(lower)):
        inside = np.all((arc >= lower[i, :2]) & (arc <= upper[i, :2]), axis=1)
        if not inside.any():
            assert np.all(tight_lower[i, :2] > tight_upper[i, :2])
            continue
        np.testing.assert_allclose(tight_lower[i, :2], arc[inside].min(0), atol=1e-3)
        np.testing.assert_allclose(tight_upper[i, :2], arc[inside].max(0), atol=1e-3)
        np.testing.assert_array_equal(tight_lower[i, 2], lower[i, 2])  # passed through, exact
