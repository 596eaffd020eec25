"""The docking vessel at a state and at its counterfactual in the harbour.

A counterfactual changes the 8 observations (x̃, ỹ, ψ̃, d_obs, ψ̃_obs, u, v, r), not the
vessel's pose; the pose drawn for it is the one its berth-relative observations (x̃, ỹ, ψ̃)
give (the berth pose is known: :func:`lmtcfe_jax.envs.docking_geometry.docking_pose`
inverts the relative pose). Whether that pose also reproduces the counterfactual's
(d_obs, ψ̃_obs) is :func:`lmtcfe_jax.envs.docking_geometry.docking_pose_feasibility`; an
inconsistent one is drawn dashed.

Frame as the env's (NED): x north (drawn up), y east (drawn right), heading ψ from north
towards east. Drawn: the quay walls, the obstacles (grey), the berth (dotted hull outline),
the hull at the state (red) and at the counterfactual (black), and each thruster's force
as an arrow from the thruster (the bow tunnel thruster laterally, the stern azimuths along
their angle; length proportional to the force, :data:`ARROW_M_PER_N` metres per newton).
Figures are built without pyplot (no global state; savefig renders with Agg).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon, Rectangle

from lmtcfe_jax.envs.docking_geometry import (DOCKING_POSE_TOLERANCE, docking_pose, docking_pose_clearance,
                                              docking_pose_feasibility)
from lmtcfe_jax.explain import Explanation, Status

STATE_COLOUR = "#d62728"
CF_COLOUR = "black"
ARROW_M_PER_N = 0.12          # arrow length per newton of thrust (25 N -> 3 m)


def _world(points, eta):
    """Body-frame points (..., 2) (x forward, y starboard) -> world (x north, y east)."""
    c, s = np.cos(eta[2]), np.sin(eta[2])
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(eta[:2]) + np.asarray(points) @ rot.T


def thruster_forces(params, command):
    """[(position (2,), force (2,))] in the body frame of the bow, port and starboard
    thrusters for a physical command (F_bow, F_port, α_port, F_stbd, α_stbd)."""
    f_bow, f_p, a_p, f_s, a_s = (float(v) for v in command)
    return [(np.asarray(params.bow_pos), np.array([0.0, f_bow])),
            (np.asarray(params.port_pos), f_p * np.array([np.cos(a_p), np.sin(a_p)])),
            (np.asarray(params.stbd_pos), f_s * np.array([np.cos(a_s), np.sin(a_s)]))]


def draw_harbour(ax, env) -> None:
    """Walls, obstacles and the berth of ``env`` (a DockingEnv) on ``ax`` (east right,
    north up)."""
    for (x0, y0), (x1, y1) in np.asarray(env.harbour["walls"], float):
        ax.plot([y0, y1], [x0, x1], color="0.25", lw=2.5, solid_capstyle="butt")
    for x0, y0, x1, y1 in env.harbour["obstacles"]:
        ax.add_patch(Rectangle((y0, x0), y1 - y0, x1 - x0, facecolor="0.7", edgecolor="0.4"))
    berth = _world(np.asarray(env.corners), np.asarray(env.berth, float))
    ax.add_patch(Polygon(berth[:, ::-1], closed=True, fill=False, ls=":", lw=1.2,
                         edgecolor="tab:green"))
    ax.set_aspect("equal")
    lo, hi = env.basin_lower, env.basin_upper
    ax.set_xlim(lo[1] - 1, hi[1] + 1)
    ax.set_ylim(lo[0] - 1, hi[0] + 1)
    ax.set_xlabel("east y (m)", fontsize=8)
    ax.set_ylabel("north x (m)", fontsize=8)
    ax.tick_params(labelsize=7)


def draw_vessel(ax, env, eta, command=None, colour=STATE_COLOUR, dashed=False, lw=1.8) -> None:
    """The hull at pose η (3,) and, with ``command``, its thruster forces as arrows."""
    eta = np.asarray(eta, float)
    if not np.all(np.isfinite(eta)):
        return
    hull = _world(np.asarray(env.corners), eta)
    ax.add_patch(Polygon(hull[:, ::-1], closed=True, fill=False, edgecolor=colour, lw=lw,
                         ls="--" if dashed else "-", zorder=3))
    bow = _world(np.array([[env.params.length / 2 + 0.4, 0.0]]), eta)[0]
    mid = eta[:2]
    ax.plot([mid[1], bow[1]], [mid[0], bow[0]], color=colour, lw=0.8, zorder=3)
    if command is None:
        return
    for pos, force in thruster_forces(env.params, command):
        if np.hypot(*force) < 1e-3:
            continue
        start = _world(pos[None], eta)[0]
        end = _world((pos + ARROW_M_PER_N * force)[None], eta)[0]
        ax.annotate("", xy=(end[1], end[0]), xytext=(start[1], start[0]), zorder=4,
                    arrowprops=dict(arrowstyle="-|>,head_length=0.4,head_width=0.2",
                                    color=colour, lw=1.2, shrinkA=0, shrinkB=0))


def pick_states(result: Explanation, num: int = 4) -> np.ndarray:
    """Up to ``num`` explained states (status OK, valid) spread over the distance to the
    berth (deterministic)."""
    ok = np.flatnonzero((np.asarray(result.status) == Status.OK) & np.asarray(result.valid[:, 0]))
    if ok.size <= num:
        return ok
    dist = np.hypot(*np.asarray(result.states)[ok, :2].T)
    order = ok[np.argsort(dist, kind="stable")]
    return order[np.unique(np.linspace(0, order.size - 1, num).round().astype(int))]


def plot_explanations(result: Explanation, env, indices=None, *, num: int = 4, rank: int = 0,
                      title: str | None = None, path=None, view=None):
    """Two rows of panels, a column per explained state (``indices``, default
    :func:`pick_states`): the whole harbour, and a close-up around the vessel (a
    counterfactual often moves it by centimetres, invisible at the basin's scale). Both
    show the vessel at the state (red) with the policy's thrust there, and at the pose of
    the counterfactual (black; dashed where that pose does not reproduce the
    counterfactual's d_obs, ψ̃_obs, or where its hull touches a wall or obstacle) with the
    policy's thrust at the counterfactual; the close-up lists the changed features.
    ``view``: the feature view of ``result`` (default the 8 observations; the pose view's
    points are mapped to observations). Writes a PNG to ``path`` when given; returns the
    Figure (no pyplot)."""
    if indices is None:
        indices = pick_states(result, num)
    indices = [int(i) for i in np.atleast_1d(indices)]
    cols = max(1, len(indices))
    fig = Figure(figsize=(max(3.6 * cols, 6.4), 8.2), layout="constrained")   # room for the title
    grid = fig.subplots(2, cols, squeeze=False)
    states = np.asarray(result.states)
    x_cf = np.asarray(result.x_cf[:, rank])
    names = ("x̃", "ỹ", "ψ̃", "d_obs", "ψ̃_obs", "u", "v", "r") if view is None else view.feature_names
    units = ("m", "m", "rad", "m", "rad", "m/s", "m/s", "rad/s") if view is None else view.feature_units
    observe = (lambda x: x) if view is None else (lambda x: np.asarray(view.to_observation(x[None]))[0])
    y = np.asarray(result.reference_output)
    y_cf = np.asarray((result.y_cf_black_box if result.y_cf_black_box is not None
                       else result.y_cf_tree)[:, rank])
    for col, i in enumerate(indices):
        eta = docking_pose(env.berth, *states[i, :3])
        eta_cf, dashed = None, False
        if bool(np.asarray(result.valid)[i, rank]):
            feasible, eta_cf, err = docking_pose_feasibility(env, observe(x_cf[i]))
            clearance, clear = (np.asarray(a) for a in docking_pose_clearance(env, x_cf[i, :3]))
            dashed = not (bool(feasible) and bool(clear))
            changed = np.flatnonzero(np.abs(x_cf[i] - states[i]) > 1e-6)
            lines = [f"{names[j]}: {states[i, j]:+.3f} → {x_cf[i, j]:+.3f} {units[j]} "
                     f"(Δ {x_cf[i, j] - states[i, j]:+.2g})" for j in changed[:4]]
            lines.append("pose consistent" if feasible else
                         "pose outside the basin" if np.all(err <= DOCKING_POSE_TOLERANCE) else
                         f"pose inconsistent (Δd_obs {err[0]:.2f} m, Δψ_obs {err[1]:.2f} rad)")
            lines.append(f"hull clear ({clearance:.2f} m)" if clear else "hull touches a wall or obstacle")
        else:
            lines = [f"no explanation ({Status(int(np.asarray(result.status)[i])).name.lower()})"]
        for ax in grid[:, col]:
            draw_harbour(ax, env)
            draw_vessel(ax, env, eta, y[i], STATE_COLOUR, lw=2.4)
            if eta_cf is not None:
                draw_vessel(ax, env, eta_cf, y_cf[i], CF_COLOUR, dashed=dashed)
        grid[0, col].set_title(f"state {i}", fontsize=9)
        _close_up(grid[1, col], env, eta, eta_cf)
        grid[1, col].text(0.02, 0.02, "\n".join(lines), transform=grid[1, col].transAxes, fontsize=7,
                          va="bottom", ha="left", bbox=dict(facecolor="white", alpha=0.8, lw=0))
    handles = [Line2D([], [], color=STATE_COLOUR, lw=2.4, label="state, thrust there"),
               Line2D([], [], color=CF_COLOUR, lw=1.8, label="counterfactual pose, thrust there"),
               Line2D([], [], color="tab:green", ls=":", label="berth")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(3, cols), fontsize=8, frameon=False)
    fig.suptitle(title or "Docking: state (red) and counterfactual (black); below, close to the vessel",
                 fontsize=9)
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def _close_up(ax, env, eta, eta_cf) -> None:
    """Limits of ``ax`` around the vessel at both poses, with room for the hull and the
    thrust arrows (a hull length beyond each pose)."""
    poses = np.array([p[:2] for p in (eta, eta_cf) if p is not None and np.all(np.isfinite(p))], float)
    if poses.size == 0:
        return
    centre = (poses.min(axis=0) + poses.max(axis=0)) / 2
    half = np.max(poses.max(axis=0) - poses.min(axis=0)) / 2 + env.params.length
    ax.set_xlim(centre[1] - half, centre[1] + half)
    ax.set_ylim(centre[0] - half, centre[0] + half)


__all__ = ["ARROW_M_PER_N", "draw_harbour", "draw_vessel", "pick_states", "plot_explanations",
           "thruster_forces"]
