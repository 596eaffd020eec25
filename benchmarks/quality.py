"""Explanation quality side by side: every method, the same states, the same question.

    python benchmarks/quality.py [--states 1000] [--apps pendulum,docking] [--methods ...]
    python benchmarks/compare.py --quality [the same options]

The question, for every method on the same on-policy states of both applications: "the
smallest change of state after which the policy's action changes by at least δ" (the
applications' change-mode defaults: the pendulum's torque by 0.5 N·m; the docking vessel's
commands by ``apps.DOCKING_MIN_CHANGE`` = 2 N, 5 N, 0.3 rad, 5 N, 0.3 rad, in at least one).

Methods (``--methods`` keys):

* ``lmtcfe`` — "lmtcfe (defaults)": the jobs of ``lmtcfe explain pendulum`` / ``lmtcfe
  explain docking``, built by the registry (``apps.get(name).prepare``) and run as
  ``explain(job.tree, job.states, **job.explain_kwargs)``: change mode in the theta view
  (pendulum) and the pose view (docking), data support, correction and trust-region rounds;
* ``lmtcfe-paper`` — "lmtcfe (paper objective)": the same registry with the paper's
  contrast objective (``mode=contrast, support=leaf, output_bounds=null``, no rounds) in the
  paper's features (pendulum xy view, which keeps its ``feasibility: auto`` unit-circle
  projection; docking obs view, the 8 observations);
* ``paper``: :mod:`benchmarks.paper_baseline` (SLSQP per leaf, the first ``--paper-leaves``
  leaves of Algorithm 2's ordering), contrast objective (α of the job), paper's features;
* ``wachter``: :func:`benchmarks.peers.wachter_counterfactuals` on the policy in the paper's
  features, asked for each output i and direction ±: target y_i ± 1.05 δ_i (clipped to the
  actuator range) with tolerance 0.05 δ_i, so that a met target means |Δy_i| ∈ [δ_i, 1.1 δ_i];
  the directions with |y_i ± δ_i| beyond the actuator range are not asked; per state the
  nearest (L1 in its features) candidate the policy confirms is kept, else the one nearest
  to showing the change (largest max_i |Δy_i| / δ_i);
* ``dice``: :func:`benchmarks.peers.dice_counterfactuals` (random sampling) on output 0
  only (the pendulum's torque; the docking vessel's bow thruster F_bow: DiCE's regression
  explainer has one output), desired range [y + δ, max] and [min, y − δ] (each where
  feasible), the nearer confirmed one kept as for Wachter; its training data are the
  on-policy training samples below.

Metrics, all with the POLICY (never the tree), per method and application:

* ``valid``: share of the states whose counterfactual makes the policy's output move by at
  least δ in at least one output (a missing counterfactual is not valid);
* ``valid_feasible``: share of the states with a valid AND physically feasible one;
* ``feasible`` (share of the returned counterfactuals): pendulum on the unit circle
  (|cos² + sin² − 1| <= 1e-3, through the view's ``to_observation``); docking pose-consistent
  (``docking_pose_feasibility``) and hull collision-free (``docking_pose_clearance``) — the
  applications' ``job.feasibility_check``;
* ``in_support`` (share of the returned counterfactuals), judged without any tree: the
  weighted-L1 distance (feature scales) of x' to its nearest on-policy training sample is
  within the 95th percentile of held-out on-policy samples' nearest-neighbour distances to
  the training samples (``--train-samples`` and ``--heldout-samples`` drawn with the
  applications' samplers, other seeds than the explained states, in each method's own
  feature space; a scipy KD-tree); ``support_distance``: the median of that distance over the
  threshold (graded; the json's ``states_in_support`` calibrates: the explained states
  themselves, about 95%);
* ``gap`` (LMT methods): the median per output of |tree − policy| at x' (outputs' units);
* over the valid counterfactuals: ``changed`` (median features changed, |Δx| > 1e-6
  feature scales), ``l1`` (median L1 in the method's own feature scales), ``l1_common``
  (median L1 in a common space, pendulum (θ, θ̇), docking (x̃, ỹ, ψ̃, u, v, r), each method's
  x' mapped there, angles wrapped, in the theta/pose tree's feature scales) and
  ``l1_common_paired`` (the same median over the states where every method that ran on
  all states — lmtcfe, wachter, dice — gave a valid one: equal terms);
* ``distinct_counterfactuals`` / ``distinct_states`` (of the returned ones; points within
  ``report.DISTINCT_RESOLUTION`` feature scales count as one), ``states_per_s`` (compilation
  excluded: the library's median of ``--repeats`` calls after a compiling one; the peers
  compile on two states first).

Writes quality.json, quality.md and quality.png to benchmarks/results/ (or ``--out``),
with ``--save-counterfactuals PATH`` every method's states and counterfactuals (.npz), and
prints one JSON line per method.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import numpy as np

from benchmarks import paper_baseline, peers
from benchmarks.compare import RESULTS, _cell
from benchmarks.provenance import library_info, load_average

METHODS = {"lmtcfe": "lmtcfe (defaults)", "lmtcfe-paper": "lmtcfe (paper objective)",
           "paper": "paper", "wachter": "wachter", "dice": "dice"}
LMT_METHODS = ("lmtcfe", "lmtcfe-paper", "paper")
PAIRED_METHODS = ("lmtcfe", "wachter", "dice")    # the claim's methods, all on every state
# The paper's objective through the registry: as the apps ran it before the change-mode
# defaults (``--set view=xy --mode contrast`` etc.).
PAPER_OBJECTIVE = {"mode": "contrast", "support": "leaf", "output_bounds": None,
                   "correction_rounds": 0, "target_rounds": 0}
PAPER_VIEW = {"pendulum": "xy", "docking": "obs"}
COMMON_VIEW = {"pendulum": "theta", "docking": "pose"}
COMMON_ANGLES = {"pendulum": (0,), "docking": (2,)}   # θ, ψ̃ in the common space: wrapped
SUPPORT_QUANTILE = 0.95
WACHTER_AIM = 1.05      # Wachter's target: y ± 1.05 δ, tolerance 0.05 δ
CHANGE_TOL = paper_baseline.CHANGE_TOLERANCE


# ----------------------------------------------------------------------------- setting
class SupportIndex:
    """In-support by the data alone: weighted-L1 (feature scales) nearest-neighbour
    distance to the training samples within the ``quantile`` of held-out samples' ones."""

    def __init__(self, train, heldout, scale, quantile: float = SUPPORT_QUANTILE):
        from scipy.spatial import cKDTree
        self.scale = np.asarray(scale, np.float64)
        self.kd = cKDTree(np.asarray(train, np.float64) / self.scale)
        d, _ = self.kd.query(np.asarray(heldout, np.float64) / self.scale, p=1)
        self.threshold = float(np.quantile(d, quantile))

    def distance(self, x) -> np.ndarray:
        x = np.asarray(x, np.float64)
        finite = np.all(np.isfinite(x), axis=1)
        d = np.full(len(x), np.inf)
        if finite.any():
            d[finite] = self.kd.query(x[finite] / self.scale, p=1)[0]
        return d

    def contains(self, x) -> np.ndarray:
        return self.distance(x) <= self.threshold


@dataclasses.dataclass
class Space:
    """One feature space of an application: the job that built it, its view and the
    support index over on-policy samples in it."""

    view_name: str
    job: object                        # apps' Job
    view: object                       # FeatureView
    support: SupportIndex
    train: np.ndarray                  # the on-policy training samples in this space

    @property
    def states(self):
        return np.asarray(self.job.states, np.float64)

    @property
    def feature_scale(self):
        return np.asarray(self.job.tree.feature_scale, np.float64)

    @property
    def input_bounds(self):
        return self.job.explain_kwargs["input_bounds"]

    def policy(self, x) -> np.ndarray:
        """The policy's action at points x (B, k) of this space (NaN rows: NaN)."""
        x = np.asarray(x, np.float32)
        finite = np.all(np.isfinite(x), axis=1)
        y = np.asarray(self.job.black_box(np.where(finite[:, None], x, 0.0)), np.float64)
        return np.where(finite[:, None], y, np.nan)


@dataclasses.dataclass
class QualityApp:
    """An application's shared inputs: the states in every space, δ and the actuators."""

    name: str
    spaces: dict                       # "default" (theta / pose), "paper" (xy / obs)
    common: object                     # FeatureView of the common space
    common_scale: np.ndarray
    delta: np.ndarray                  # (n,)
    limit: np.ndarray                  # (n,) |action| bound of the actuators
    y: np.ndarray                      # (B, n) the policy at the states

    def to_common(self, space: Space, x) -> np.ndarray:
        x = np.asarray(x, np.float32)
        finite = np.all(np.isfinite(x), axis=1)
        obs = np.asarray(space.view.to_observation(np.where(finite[:, None], x, 0.0)))
        c = np.asarray(self.common.from_observation(obs), np.float64)
        return np.where(finite[:, None], c, np.nan)


def application(name: str, num_states: int, seed: int = 0, train_samples: int = 20000,
                heldout_samples: int = 2000) -> QualityApp:
    """Both jobs of ``name`` (the library's defaults and the paper objective) on the same
    ``num_states`` on-policy states, and the support indices of both feature spaces."""
    from lmtcfe_jax import apps, policies, views

    app = apps.get(name)
    base = {**app.defaults, "states": num_states, "seed": seed, "figure_states": 0, "out": None}
    jobs = {"default": app.prepare(base),
            "paper": app.prepare({**base, **PAPER_OBJECTIVE, "view": PAPER_VIEW[name]})}
    policy = policies.load(name)
    if name == "pendulum":
        sampler = apps.pendulum_sampler(policy, views.get("pendulum", "xy"))   # observations
        delta = np.array([apps.PENDULUM_DEFAULTS["min_change"]], np.float64)
        limit = np.array([apps.MAX_TORQUE], np.float64)
    elif name == "docking":
        from lmtcfe_jax.envs.vessel import ACTION_SCALE
        sampler = apps.docking_sampler(policy)
        from lmtcfe_jax.apps.docking import DOCKING_MIN_CHANGE
        delta = np.asarray(DOCKING_MIN_CHANGE, np.float64)
        limit = np.asarray(ACTION_SCALE, np.float64)
    else:
        raise ValueError(f"unknown application {name!r}: pendulum or docking")
    train = np.asarray(sampler(jax.random.PRNGKey(seed + 1001), train_samples))
    heldout = np.asarray(sampler(jax.random.PRNGKey(seed + 2002), heldout_samples))
    spaces = {}
    for key, job in jobs.items():
        view_name = base["view"] if key == "default" else PAPER_VIEW[name]
        view = views.get(name, view_name)
        train_k = np.asarray(view.from_observation(train), np.float64)
        spaces[key] = Space(view_name, job, view, SupportIndex(
            train_k, view.from_observation(heldout), job.tree.feature_scale), train_k)
    common = views.get(name, COMMON_VIEW[name])
    assert spaces["default"].view is common, "the defaults' view is the common space"
    qa = QualityApp(name, spaces, common, spaces["default"].feature_scale, delta, limit,
                    spaces["default"].policy(spaces["default"].states))
    # The same states in both spaces (one rollout, two views of it).
    mapped = qa.to_common(spaces["paper"], spaces["paper"].states)
    if not np.allclose(_wrap(mapped - spaces["default"].states, COMMON_ANGLES[name]), 0.0, atol=1e-4):
        raise AssertionError(f"{name}: the two jobs' states differ")
    return qa


def _wrap(d, angles):
    d = np.array(d, np.float64)
    for j in angles:
        d[:, j] = np.angle(np.exp(1j * d[:, j]))
    return d


# ----------------------------------------------------------------------------- methods
def run_library(space: Space, repeats: int = 3):
    """``explain(job.tree, job.states, **job.explain_kwargs)``: the best counterfactual per
    state, the median seconds of ``repeats`` calls after a compiling one, and the library's
    own verdict (change_met in change mode) for comparison."""
    from lmtcfe_jax import explain

    def call():
        result = explain(space.job.tree, space.job.states, **space.job.explain_kwargs)
        jax.block_until_ready(result.x_cf)
        return result

    start = time.perf_counter()
    call()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - start)
    x_cf = np.asarray(result.x_cf[:, 0], np.float64)
    library_met = None if result.change_met is None else np.asarray(result.change_met[:, 0])
    return x_cf, float(np.median(times)), {"first_call_s": round(first, 3), "timed_calls": repeats,
                                           "library_met": library_met}


def run_paper(space: Space, leaves: int, num_states: int, alpha: float):
    """The paper baseline, contrast objective (r = the policy's output at x)."""
    tree = paper_baseline.PaperTree.from_flat(space.job.tree)
    problem = paper_baseline.Problem.of("contrast", space.input_bounds, alpha=alpha)
    black_box = paper_baseline.numpy_black_box(space.job.black_box)
    states = space.states[:num_states]
    refs = space.policy(states)
    black_box(states[0])   # compile the one-state black box before timing
    start = time.perf_counter()
    results = paper_baseline.explain_states(tree, problem, states, refs, black_box, leaves)
    seconds = time.perf_counter() - start
    m = states.shape[1]
    best = np.stack([r.x_cf[np.argmin(r.objective)] if np.isfinite(r.objective).any() else np.full(m, np.nan)
                     for r in results])
    return best, seconds, {"leaves_solved": leaves}


def change_of(app: QualityApp, space: Space, x_cf, y) -> np.ndarray:
    """max_i |policy(x')_i − y_i| / δ_i (NaN rows: 0): at least 1 is a valid counterfactual."""
    ratio = np.abs(space.policy(x_cf) - y) / app.delta
    return np.where(np.isnan(ratio), 0.0, ratio).max(axis=1)


def nearest_confirmed(app: QualityApp, space: Space, candidates, asked, states, y):
    """Per state, among the candidates (B, C, m) of the directions asked (B, C): the
    nearest (L1, feature scales) the policy confirms, else the one nearest to showing the
    change. Returns (B, m), NaN where none was asked."""
    B, C, m = candidates.shape
    ratio = np.stack([change_of(app, space, candidates[:, c], y) for c in range(C)], 1)
    ratio = np.where(asked, ratio, -np.inf)
    l1 = np.sum(np.abs(candidates - states[:, None]) / space.feature_scale, axis=2)
    l1 = np.where(np.isfinite(l1), l1, np.inf)
    confirmed = ratio >= 1.0
    pick = np.where(confirmed.any(1), np.argmin(np.where(confirmed, l1, np.inf), 1), np.argmax(ratio, 1))
    out = candidates[np.arange(B), pick]
    return np.where(asked.any(1)[:, None], out, np.nan)


def directions(app: QualityApp, outputs, y):
    """The (output, sign) pairs asked and, per state, whether y_i + sign δ_i is within the
    actuator range: list of (i, s), (B, C) bool."""
    pairs = [(i, s) for i in outputs for s in (1.0, -1.0)]
    asked = np.stack([np.abs(y[:, i] + s * app.delta[i]) <= app.limit[i] for i, s in pairs], 1)
    return pairs, asked


def run_wachter(app: QualityApp, space: Space, beta: float):
    """Wachter et al. on each output and direction (see the module docstring)."""
    f_scale, o_scale = peers.default_scales(space.job.tree)
    lower, upper = space.input_bounds
    states, y = space.states, app.y
    pairs, asked = directions(app, range(len(app.delta)), y)
    candidates = np.full((len(states), len(pairs), states.shape[1]), np.nan)
    seconds, first_calls, steps = 0.0, 0.0, 0
    bb = space.job.black_box
    for i in range(len(app.delta)):
        output_i = lambda x, i=i: bb(x)[:, i:i + 1]   # one program per output (peers caches it)
        kwargs = dict(feature_scale=f_scale, output_scale=o_scale[i:i + 1], lower=lower, upper=upper, beta=beta,
                      tolerance=float((WACHTER_AIM - 1.0) * app.delta[i] / o_scale[i]))
        warm = False
        for c in (c for c, (j, _) in enumerate(pairs) if j == i):
            if not asked[:, c].any():
                continue
            s = pairs[c][1]
            # Every state, the same shape each time (one compilation); the rows whose
            # direction leaves the actuator range are not considered.
            target = np.clip(y[:, i] + s * WACHTER_AIM * app.delta[i], -app.limit[i], app.limit[i])[:, None]
            if not warm:   # compiles (and runs) once per output, untimed
                _, info = peers.wachter_counterfactuals(output_i, states, target, **kwargs)
                first_calls += info["seconds"]
                warm = True
            x_cf, info = peers.wachter_counterfactuals(output_i, states, target, **kwargs)
            seconds += info["seconds"]
            steps += int(info["steps"][asked[:, c]].sum())
            candidates[:, c] = np.where(asked[:, c][:, None], x_cf, np.nan)
    x = nearest_confirmed(app, space, candidates, asked, states, y)
    return x, seconds, {"asked": [f"{'+-'[s < 0]}y{i}" for i, s in pairs], "problems": int(asked.sum()),
                        "first_calls_s": round(first_calls, 3),
                        "adam_steps": steps, "steps_per_round": peers.WACHTER_STEPS,
                        "max_rounds": peers.WACHTER_ROUNDS}


def run_dice(app: QualityApp, space: Space, num_states: int, train_states):
    """DiCE on output 0, both directions where feasible (see the module docstring)."""
    states, y = space.states[:num_states], app.y[:num_states]
    pairs, asked = directions(app, [0], y)
    lower, upper = space.input_bounds
    bb = space.job.black_box
    predict = lambda x: np.asarray(bb(np.asarray(x, np.float32)))[:, 0]
    lim = app.limit[0]
    candidates = np.full((len(states), 2, states.shape[1]), np.nan)
    start = time.perf_counter()
    for c, (i, s) in enumerate(pairs):
        rows = np.flatnonzero(asked[:, c])
        if not rows.size:
            continue
        edge = y[rows, 0] + s * app.delta[0]
        ranges = np.stack([edge, np.full_like(edge, lim)] if s > 0 else [np.full_like(edge, -lim), edge], 1)
        x_cf, _ = peers.dice_counterfactuals(predict, states[rows], ranges, feature_names=list(space.job.feature_names),
                                             lower=lower, upper=upper, train_states=train_states)
        candidates[rows, c] = x_cf
    seconds = time.perf_counter() - start
    x = nearest_confirmed(app, space, candidates, asked, states, y)
    return x, seconds, {"dice_method": peers.DICE_METHOD, "outputs": [0], "problems": int(asked.sum())}


# ----------------------------------------------------------------------------- metrics
def evaluate(app: QualityApp, space: Space, x_cf, seconds, *, lmt: bool) -> tuple[dict, np.ndarray, np.ndarray]:
    """The method's row (see the module docstring) and, per state, its validity and L1 in
    the common space (for the paired median)."""
    from lmtcfe_jax.report import _distinct

    x_cf = np.asarray(x_cf, np.float64)
    used = len(x_cf)
    states, y = space.states[:used], app.y[:used]
    found = np.all(np.isfinite(x_cf), axis=1)
    y_cf = space.policy(x_cf)
    valid = found & np.any(np.abs(y_cf - y) >= app.delta, axis=1)
    _, feasible = space.job.feasibility_check(np.where(found[:, None], x_cf, np.nan))
    feasible = np.asarray(feasible, bool) & found
    distance = space.support.distance(x_cf)
    supported = (distance <= space.support.threshold) & found
    dx = (x_cf - states) / space.feature_scale
    l1 = np.sum(np.abs(dx), 1)
    changed = np.sum(np.abs(dx) > CHANGE_TOL, 1)
    dc = _wrap(app.to_common(space, x_cf) - app.to_common(space, states), COMMON_ANGLES[app.name])
    l1_common = np.sum(np.abs(dc) / app.common_scale, 1)
    row = {"states": used, "features": space.view_name, "seconds": round(seconds, 4),
           "states_per_s": round(used / seconds, 1) if seconds > 0 else None,
           "found": _share(found), "valid": _share(valid), "valid_feasible": _share(valid & feasible),
           "feasible": _share(feasible[found]), "in_support": _share(supported[found]),
           "support_distance": _median(distance[found] / space.support.threshold),
           "changed": _median(changed[valid]), "l1": _median(l1[valid]), "l1_common": _median(l1_common[valid]),
           "distinct_counterfactuals": _distinct(x_cf[found], space.feature_scale) if found.any() else 0,
           "distinct_states": _distinct(states[found], space.feature_scale) if found.any() else 0}
    if lmt:
        y_tree = np.asarray(space.job.tree.predict(np.where(found[:, None], x_cf, 0.0).astype(np.float32)), np.float64)
        gap = np.abs(y_tree - y_cf)[found]
        row["gap"] = np.median(gap, 0).round(5).tolist() if found.any() else None
    return row, valid, np.where(valid, l1_common, np.nan)


def _share(a):
    return round(float(np.mean(a)), 4) if len(a) else None


def _median(a):
    return round(float(np.median(a)), 5) if len(a) else None


# ----------------------------------------------------------------------------- report
COLUMNS = (("label", "method"), ("features", "features"), ("states", "states"), ("valid", "valid"),
           ("valid_feasible", "valid & feasible"), ("feasible", "feasible"), ("in_support", "in support"),
           ("support_distance", "NN distance / threshold"), ("changed", "changed"), ("l1", "L1 own"), ("l1_common", "L1 common"),
           ("l1_common_paired", "L1 common, paired"), ("gap", "gap (median)"), ("distinct", "distinct cf / states"),
           ("states_per_s", "states/s"))


def markdown(rows, header, verdicts) -> str:
    lines = [header, ""]
    for app in dict.fromkeys(r["app"] for r in rows):
        lines += [f"### {app}", "", "| " + " | ".join(t for _, t in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
        for r in (r for r in rows if r["app"] == app):
            cells = []
            for k, _ in COLUMNS:
                if k == "distinct":
                    cells.append(f"{r['distinct_counterfactuals']} / {r['distinct_states']}")
                elif k == "gap" and r.get("gap") is not None:
                    cells.append(", ".join(f"{g:.3g}" for g in r["gap"]))
                else:
                    cells.append(_cell(r.get(k)))
            lines.append("| " + " | ".join(cells) + " |")
        if app in verdicts:
            lines += ["", verdicts[app]]
        lines.append("")
    if "_all" in verdicts:
        lines += [verdicts["_all"], ""]
    return "\n".join(lines)


def verdict(rows, app: str) -> tuple[dict, str]:
    """The issue's bar on one application: at equal or higher validity the library's median
    L1 (common space, paired and unpaired) no larger than Wachter's and DiCE's; the library
    the only method at 100% feasibility."""
    by = {r["method"]: r for r in rows if r["app"] == app}
    lib = by.get("lmtcfe")
    if lib is None:
        return {}, ""
    out = {"library_feasible_all": lib["feasible"] == 1.0,
           "others_feasible_all": [m for m, r in by.items() if m != "lmtcfe" and r["feasible"] == 1.0]}
    words = [f"lmtcfe (defaults) feasible on {100 * (lib['feasible'] or 0):.1f}% of its counterfactuals; "
             f"other methods at 100%: {', '.join(out['others_feasible_all']) or 'none'}."]
    for peer in ("wachter", "dice"):
        if peer not in by:
            continue
        p = by[peer]
        ok_valid = (lib["valid"] or 0) >= (p["valid"] or 0)
        ok_l1 = {k: (lib.get(k) is not None and p.get(k) is not None and lib[k] <= p[k])
                 for k in ("l1_common", "l1_common_paired")}
        out[peer] = {"validity_at_least": ok_valid, **{f"{k}_no_larger": v for k, v in ok_l1.items()}}
        words.append(f"vs {peer}: validity {lib['valid']:.3f} vs {p['valid']:.3f} "
                     f"({'≥' if ok_valid else '<'}); median L1 common {_cell(lib['l1_common'])} vs "
                     f"{_cell(p['l1_common'])}, paired {_cell(lib.get('l1_common_paired'))} vs "
                     f"{_cell(p.get('l1_common_paired'))} "
                     f"({'no larger' if all(ok_l1.values()) else 'LARGER in ' + ', '.join(k for k, v in ok_l1.items() if not v)}).")
    return out, "Bar: " + " ".join(words)


def feasible_everywhere(rows) -> list[str]:
    """The methods whose counterfactuals are all feasible on every application."""
    apps_ = set(r["app"] for r in rows)
    return [m for m in METHODS if {r["app"] for r in rows if r["method"] == m and r["feasible"] == 1.0} == apps_]


def plot(rows, path):
    from matplotlib.figure import Figure

    apps_ = list(dict.fromkeys(r["app"] for r in rows))
    panels = (("valid", "validity (policy)", False), ("valid_feasible", "valid & feasible", False),
              ("in_support", "in support (data)", False), ("l1_common", "median L1, common space (log)", True))
    fig = Figure(figsize=(14, 3.4 * len(apps_)))
    for i, app in enumerate(apps_):
        sub = [r for r in rows if r["app"] == app]
        for j, (key, label, log) in enumerate(panels):
            ax = fig.add_subplot(len(apps_), len(panels), i * len(panels) + j + 1)
            values = [r.get(key) or (np.nan if log else 0.0) for r in sub]
            colors = ["tab:green" if r["method"] == "lmtcfe" else "tab:blue" for r in sub]
            ax.bar(range(len(sub)), values, color=colors)
            if log:
                ax.set_yscale("log")
            else:
                ax.set_ylim(0.0, 1.05)
            ax.set_xticks(range(len(sub)), [r["label"] for r in sub], rotation=25, ha="right", fontsize=7)
            ax.set_title(f"{app}: {label}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=1000, help="states per application")
    parser.add_argument("--apps", default="pendulum,docking")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"of {', '.join(METHODS)}")
    parser.add_argument("--beta", type=float, default=10.0, help="Wachter's starting λ (as in compare.py)")
    parser.add_argument("--paper-leaves", type=int, default=3, help="leaves the paper's method solves per state")
    parser.add_argument("--paper-states", type=int, default=None, help="states the paper baseline explains (default all)")
    parser.add_argument("--dice-states", type=int, default=None, help="states DiCE explains (default all)")
    parser.add_argument("--train-samples", type=int, default=20000, help="on-policy training samples (support)")
    parser.add_argument("--heldout-samples", type=int, default=2000, help="held-out on-policy samples (support)")
    parser.add_argument("--repeats", type=int, default=3, help="timed library calls")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=RESULTS)
    parser.add_argument("--save-counterfactuals", default=None, metavar="NPZ",
                        help="also write every method's states and counterfactuals to this .npz")
    args = parser.parse_args(argv)
    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {list(METHODS)}")
    rows, verdicts, extra_info, arrays = [], {}, {}, {}
    for name in args.apps.split(","):
        app = application(name, args.states, args.seed, args.train_samples, args.heldout_samples)
        default, paper = app.spaces["default"], app.spaces["paper"]
        runs = {
            "lmtcfe": lambda: (default, *run_library(default, args.repeats)),
            "lmtcfe-paper": lambda: (paper, *run_library(paper, args.repeats)),
            "paper": lambda: (paper, *run_paper(paper, args.paper_leaves, args.paper_states or args.states,
                                                paper.job.explain_kwargs["alpha"])),
            "wachter": lambda: (paper, *run_wachter(app, paper, args.beta)),
            "dice": lambda: (paper, *run_dice(app, paper, args.dice_states or args.states,
                                              paper.train)),
        }
        valid_by, l1_by, app_rows = {}, {}, []
        for method in methods:
            print(f"[quality] {name}: {method}", file=sys.stderr, flush=True)
            space, x_cf, seconds, extra = runs[method]()
            library_met = extra.pop("library_met", None)
            row, valid, l1c = evaluate(app, space, x_cf, seconds, lmt=method in LMT_METHODS)
            if library_met is not None:   # the library's own verdict against the policy's
                row["library_confirmed"] = _share(library_met)
                row["library_policy_disagree"] = int(np.sum(library_met != valid))
            row = {"benchmark": "quality", "app": name, "method": method, "label": METHODS[method], **row, **extra}
            valid_by[method], l1_by[method] = valid, l1c
            arrays[f"{name}/{method}/x_cf"] = np.asarray(x_cf, np.float32)
            arrays[f"{name}/{method}/states"] = np.asarray(space.states[:len(x_cf)], np.float32)
            app_rows.append(row)
        paired = [m for m in PAIRED_METHODS if m in valid_by and len(valid_by[m]) == args.states]
        both = np.all([valid_by[m] for m in paired], axis=0) if paired else None
        for row in app_rows:
            if both is not None and row["method"] in paired:
                row["l1_common_paired"] = _median(l1_by[row["method"]][both])
                row["paired_states"] = int(both.sum())
            print(json.dumps(row), flush=True)
        rows += app_rows
        verdicts[name] = verdict(rows, name)
        extra_info[name] = {
            "delta": app.delta.tolist(), "paired_methods": paired,
            "spaces": {k: sp.view_name for k, sp in app.spaces.items()},
            "support_threshold": {sp.view_name: sp.support.threshold for sp in app.spaces.values()},
            # calibration: the explained (on-policy) states themselves, about the quantile
            "states_in_support": {sp.view_name: _share(sp.support.contains(sp.states)) for sp in app.spaces.values()}}
    everywhere = feasible_everywhere(rows)
    meta = {"states": args.states, "beta": args.beta, "paper_leaves": args.paper_leaves,
            "paper_states": args.paper_states, "dice_states": args.dice_states,
            "train_samples": args.train_samples, "heldout_samples": args.heldout_samples,
            "support_quantile": SUPPORT_QUANTILE, "seed": args.seed, "apps": extra_info,
            "device": jax.devices()[0].device_kind, "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "load_average": load_average(), "library": library_info()}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "quality.json"), "w") as fh:
        json.dump({"meta": meta, "rows": rows, "bar": {**{k: v[0] for k, v in verdicts.items()},
                                                       "feasible_on_every_application": everywhere}}, fh, indent=1)
    if args.save_counterfactuals:
        np.savez_compressed(args.save_counterfactuals, **arrays)
    units = {"pendulum": "N·m", "docking": "N, N, rad, N, rad"}
    deltas = "; ".join(f"{a} δ = {', '.join(f'{d:g}' for d in e['delta'])} {units.get(a, '')}"
                       for a, e in extra_info.items())
    header = (f"The smallest change of state after which the policy's action changes by at least δ "
              f"({deltas}; in at least one output), {args.states} on-policy states per application, every figure measured "
              f"with the policy: `python benchmarks/quality.py --states {args.states}` ({meta['cpu_count']} "
              f"CPU cores, load average {meta['load_average'][0]}). valid: share of states; feasible, in "
              f"support: of the returned counterfactuals; changed, L1: medians over the valid ones (feature "
              f"scales; common space: pendulum (θ, θ̇), docking (x̃, ỹ, ψ̃, u, v, r); paired: over the states "
              f"valid for all of {', '.join(PAIRED_METHODS)} that ran); NN distance / threshold: median over the returned ones of the "
              f"distance to the nearest on-policy training sample over the in-support threshold (the states "
              f"themselves: " + "; ".join(f"{a} " + ", ".join(f"{v} {100 * s:.1f}% in support" for v, s in
                                                               e["states_in_support"].items())
                                         for a, e in extra_info.items())
              + "); gap: median |tree − policy| per output at x' (units).")
    verdicts["_all"] = ({}, "Methods at 100% feasibility on every application run: "
                            f"{', '.join(METHODS[m] for m in everywhere) or 'none'}.")
    with open(os.path.join(args.out, "quality.md"), "w") as fh:
        fh.write(markdown(rows, header, {k: v[1] for k, v in verdicts.items()}))
    plot(rows, os.path.join(args.out, "quality.png"))
    return rows


if __name__ == "__main__":
    main()
