"""lmtcfe_jax.viz.pendulum: the Fig. 2-style figure (rods and torque arcs)."""

from __future__ import annotations

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest

from lmtcfe_jax import apps, explain
from lmtcfe_jax.viz import pendulum as vp


@pytest.fixture(scope="module")
def theta_result():
    view, policy, tree, _ = apps.load_pendulum("theta")
    states = apps.on_policy_states(policy, view, 48, seed=1)
    return view, explain(tree, states, black_box=jax.jit(view.black_box(policy)),
                         input_bounds=apps.view_input_bounds(view, tree))


def test_figures_leave_pyplot_alone(theta_result, tmp_path):
    before = matplotlib.get_backend()
    view, result = theta_result
    open_figures = plt.get_fignums()
    vp.plot_explanations(result, view, num=2, path=tmp_path / "f.png")
    assert plt.get_fignums() == open_figures and matplotlib.get_backend() == before


def test_figure_grid_written_as_png(tmp_path, theta_result):
    view, result = theta_result
    path = tmp_path / "fig.png"
    fig = vp.plot_explanations(result, view, num=4, path=path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    panels = [ax for ax in fig.axes if ax.axison]
    assert len(panels) == 4
    # every panel: a red (state) and a black (counterfactual) rod from the pivot
    for ax in panels:
        colours = {matplotlib.colors.to_hex(line.get_color()) for line in ax.lines}
        assert matplotlib.colors.to_hex(vp.STATE_COLOUR) in colours and "#000000" in colours
        assert "→" in ax.get_xlabel() and "N·m" in ax.get_xlabel()


def test_pick_states_spread_distinct(theta_result):
    view, result = theta_result
    idx = vp.pick_states(result, view, 6)
    assert len(idx) == len(set(idx.tolist())) == 6
    assert np.all(np.asarray(result.valid)[idx, 0])


def _arc_lines(ax, colour):
    return [ln for ln in ax.lines if matplotlib.colors.to_hex(ln.get_color()) == matplotlib.colors.to_hex(colour)
            and len(ln.get_xdata()) > 10]


@pytest.mark.parametrize("torque", [1.0, -1.5])
def test_torque_arc_direction_and_length(torque):
    fig, ax = plt.subplots()
    upright = np.array([1.0, 0.0, 0.0])
    vp.draw_pendulum(ax, upright, upright, torque, 0.0)
    (arc,) = _arc_lines(ax, vp.STATE_COLOUR)
    angles = np.unwrap(np.arctan2(arc.get_ydata(), arc.get_xdata()))
    span = np.rad2deg(angles[-1] - angles[0])
    assert np.sign(span) == np.sign(torque)              # counter-clockwise for positive torque
    expected = vp.ARC_SPAN_DEG * abs(torque) / 2.0        # proportional to the torque
    assert abs(abs(span) - expected) < 0.1 * expected
    # the rod points up at θ = 0: tip at (−sin θ, cos θ) = (0, 1)
    rod = [ln for ln in ax.lines if len(ln.get_xdata()) == 2][0]
    assert np.allclose(rod.get_xydata()[1], [0.0, 1.0])
    plt.close(fig)


def test_off_circle_counterfactual_is_dashed():
    fig, ax = plt.subplots()
    vp.draw_pendulum(ax, np.array([1.0, 0.0, 0.0]), np.array([0.5, 0.5, 0.0]), 0.5, -0.5)
    styles = {ln.get_linestyle() for ln in ax.lines if len(ln.get_xdata()) == 2}
    assert "--" in styles and "-" in styles
    plt.close(fig)
