"""The pendulum at a state and at its counterfactual, in the style of Fig. 2 of Gjærum et
al.: the rod at the state (red, thick) and at the counterfactual (black), and the
policy's torque at each as a circular arc arrow around the pivot (red: the action at the
state; black: the action at the counterfactual). The arc's length is proportional to the
torque (a full ``max_torque`` is ``ARC_SPAN_DEG`` degrees), counter-clockwise for a
positive torque (the direction in which θ grows).

Geometry as gymnasium renders Pendulum-v1: θ = 0 is upright, the rod's tip is at
(−sin θ, cos θ). In the (cos θ, sin θ, θ̇) view a counterfactual need not lie on the
unit circle; its rod is drawn to (−sin θ, cos θ) as given, so an infeasible one shows
up as a rod of the wrong length (drawn dashed).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from lmtcfe_jax.explain import Explanation, Status
from lmtcfe_jax.feasibility import FEASIBLE_TOLERANCE

STATE_COLOUR = "#d62728"
CF_COLOUR = "black"
ARC_SPAN_DEG = 180.0          # arc of a torque of max_torque
STATE_ARC_RADIUS = 0.30
CF_ARC_RADIUS = 0.45


def to_cos_sin(view, x) -> np.ndarray:
    """(..., k) features in ``view`` -> (..., 3) (cos θ, sin θ, θ̇) as the view maps them
    (the xy view passes points off the unit circle through unchanged)."""
    x = np.asarray(x, np.float32)
    shape = x.shape
    obs = np.asarray(view.to_observation(x.reshape(-1, shape[-1])))
    return obs.reshape(shape[:-1] + (obs.shape[-1],))


def pick_states(result: Explanation, view, num: int = 6) -> np.ndarray:
    """Indices of up to ``num`` explained states (status OK) spread around the circle:
    for each angle 0, 2π/num, 4π/num, ... the OK state whose θ is nearest (each state once).
    Deterministic."""
    ok = np.flatnonzero((np.asarray(result.status) == Status.OK) & np.asarray(result.valid[:, 0]))
    if ok.size <= num:
        return ok
    obs = to_cos_sin(view, np.asarray(result.states)[ok])
    theta = np.arctan2(obs[:, 1], obs[:, 0])
    chosen: list[int] = []
    free = np.ones(ok.size, bool)
    for target in 2 * np.pi * np.arange(num) / num:
        dist = np.abs(np.angle(np.exp(1j * (theta - target))))
        dist[~free] = np.inf
        j = int(np.argmin(dist))
        free[j] = False
        chosen.append(int(ok[j]))
    return np.asarray(chosen)


def _arc(ax, start_angle, torque, radius, colour, max_torque, lw):
    """A circular arc arrow around the pivot from ``start_angle`` (radians, plot frame),
    of span proportional to |torque|, counter-clockwise for torque > 0."""
    span = np.deg2rad(ARC_SPAN_DEG) * float(np.clip(torque / max_torque, -1.0, 1.0))
    if abs(span) < 1e-3:
        ax.plot([radius * np.cos(start_angle)], [radius * np.sin(start_angle)], "o",
                color=colour, ms=3)
        return
    t = start_angle + np.linspace(0.0, span, 64)
    px, py = radius * np.cos(t), radius * np.sin(t)
    ax.plot(px[:-3], py[:-3], color=colour, lw=lw, solid_capstyle="butt")
    ax.annotate("", xy=(px[-1], py[-1]), xytext=(px[-5], py[-5]),
                arrowprops=dict(arrowstyle="-|>,head_length=0.5,head_width=0.3", color=colour,
                                lw=lw, shrinkA=0, shrinkB=0))


def draw_pendulum(ax, state_obs, cf_obs, torque, cf_torque, *, max_torque: float = 2.0,
                  title: str | None = None, text: str | None = None) -> None:
    """One panel: the rod and torque arc at the state (red) and at the counterfactual
    (black). ``state_obs``/``cf_obs`` are (cos θ, sin θ, ...); torques in N·m."""
    ax.set_aspect("equal")
    ax.set_xlim(-1.25, 1.25)
    ax.set_ylim(-1.25, 1.25)
    ax.set_xticks([])
    ax.set_yticks([])
    circle = Circle((0, 0), 1.0, fill=False, ls=":", lw=0.7, color="0.6")
    ax.add_patch(circle)
    for obs, colour, lw, r_arc, tq, z in (
            (cf_obs, CF_COLOUR, 2.0, CF_ARC_RADIUS, cf_torque, 3),
            (state_obs, STATE_COLOUR, 5.0, STATE_ARC_RADIUS, torque, 2)):
        if obs is None or not np.all(np.isfinite(obs[:2])):
            continue
        c, s = float(obs[0]), float(obs[1])
        tip = (-s, c)                                  # gymnasium: θ = 0 upright
        on_circle = abs(c * c + s * s - 1.0) <= FEASIBLE_TOLERANCE
        ax.plot([0, tip[0]], [0, tip[1]], color=colour, lw=lw, zorder=z,
                solid_capstyle="round", ls="-" if on_circle else "--")
        ax.plot([tip[0]], [tip[1]], "o", color=colour, ms=lw + 3, zorder=z)
        if tq is not None and np.isfinite(tq):
            _arc(ax, np.arctan2(tip[1], tip[0]), float(tq), r_arc, colour, max_torque,
                 lw=1.6 if colour == CF_COLOUR else 2.4)
    ax.plot([0], [0], "o", color="0.3", ms=5, zorder=4)
    if title:
        ax.set_title(title, fontsize=9)
    if text:
        ax.set_xlabel(text, fontsize=8.5)


def _fmt_change(name, unit, a, b):
    unit = f" {unit}" if unit else ""
    return f"{name}: {a:+.2f} → {b:+.2f}{unit}"


def plot_explanations(result: Explanation, view, indices=None, *, num: int = 6,
                      max_torque: float = 2.0, rank: int = 0, title: str | None = None,
                      path=None):
    """A grid of pendulum panels, one per explained state (``indices``, default
    :func:`pick_states`): the state and its counterfactual number ``rank``, each with the
    policy's torque (the black box's output; the tree's where no black box was given).
    Writes a PNG to ``path`` when given. Returns the matplotlib Figure, built without
    pyplot (no GUI backend, nothing to close; savefig renders with Agg)."""
    if indices is None:
        indices = pick_states(result, view, num)
    indices = [int(i) for i in np.atleast_1d(indices)]
    cols = min(3, max(1, len(indices)))
    rows = max(1, -(-len(indices) // cols))
    fig = Figure(figsize=(3.4 * cols, 4.0 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    states = np.asarray(result.states)
    x_cf = np.asarray(result.x_cf[:, rank])
    y = np.asarray(result.reference_output)[:, 0]
    y_cf = np.asarray((result.y_cf_black_box if result.y_cf_black_box is not None
                       else result.y_cf_tree)[:, rank, 0])
    for ax in axes.ravel()[len(indices):]:
        ax.axis("off")
    for ax, i in zip(axes.ravel(), indices):
        s_obs = to_cos_sin(view, states[i])
        valid = bool(np.asarray(result.valid)[i, rank])
        c_obs = to_cos_sin(view, x_cf[i]) if valid else None
        th, thd = np.arctan2(s_obs[1], s_obs[0]), s_obs[2]
        lines = []
        if valid:
            th_cf, thd_cf = np.arctan2(c_obs[1], c_obs[0]), c_obs[2]
            lines = [_fmt_change(r"$\theta$", "rad", th, th_cf),
                     _fmt_change(r"$\dot\theta$", "rad/s", thd, thd_cf),
                     _fmt_change("u", "N·m", y[i], y_cf[i])]
            r2 = float(c_obs[0] ** 2 + c_obs[1] ** 2)
            if abs(r2 - 1.0) > FEASIBLE_TOLERANCE:
                lines.append(f"off the circle: x²+y² = {r2:.3f}")
        else:
            lines = [rf"$\theta$ {th:+.2f} rad, $\dot\theta$ {thd:+.2f} rad/s", "no explanation "
                     f"({Status(int(np.asarray(result.status)[i])).name.lower()})"]
        draw_pendulum(ax, s_obs, c_obs, y[i], y_cf[i] if valid else None,
                      max_torque=max_torque, title=f"state {i}", text="\n".join(lines))
    handles = [Line2D([], [], color=STATE_COLOUR, lw=4, label="state, policy's torque there"),
               Line2D([], [], color=CF_COLOUR, lw=2, label="counterfactual, policy's torque there")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(2, cols), fontsize=8, frameon=False)
    fig.suptitle(title or "Pendulum: state (red) and counterfactual (black); arcs: torque "
                 f"(±{max_torque:g} N·m = ±{ARC_SPAN_DEG:.0f}°, counter-clockwise > 0)", fontsize=9)
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


__all__ = ["plot_explanations", "draw_pendulum", "pick_states", "to_cos_sin"]
