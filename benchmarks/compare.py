"""The library against the paper's method and its peers: the same states, one run.

    python benchmarks/compare.py [--states 1000] [--apps pendulum,docking] [--beta 10] [--host-devices 2]

For each application (the pendulum in the paper's features (cos θ, sin θ, θ̇), and the
docking vessel's 8 observations), on the same on-policy states and targets (target
mode: each state's own action with one output shifted, as ``lmtcfe explain`` does):

* ``lmtcfe``: :func:`lmtcfe_jax.explain`, batched, candidates="all" (exact over the tree);
* ``lmtcfe + correction``: the same with ``correction_rounds`` Gauss-Newton rounds on the
  black box; ``+ target``: then also ``target_rounds`` trust-region rounds for those that
  still miss the target; ``+ projection``: also with the application's feasibility projection (the
  pendulum's unit circle, the docking vessel's pose consistency) at every solver step;
* ``paper``: :mod:`benchmarks.paper_baseline` (Algorithms 1 and 2 with SLSQP per leaf,
  one state at a time, the first ``--paper-leaves`` leaves of the ordering);
* ``wachter``: gradient counterfactuals on the policy network (:mod:`benchmarks.peers`);
* ``dice``: DiCE, random sampling with a desired range (pendulum only: one output).

Per method: seconds per state and states/s (compilation excluded and reported apart; for
the library the median of 7 calls, the fastest alongside), validity (the black box
within ``tolerance`` output scales of the target in every output, DiCE's desired range),
proximity (mean L1 and L2 of Δx in feature scales), sparsity (features changed),
feasibility (|x² + y² − 1| on the pendulum; the pose-consistency error on the docking
vessel), the fidelity gap |tree − black box| at x' (output scales), J under the tree
(LMT methods; float64, the same evaluator for all) and J with the black box's output
(every method). Writes compare.json, compare.md and compare.png to benchmarks/results/
(or ``--out``) and prints one JSON line per method.

Explanation QUALITY, the change-mode question asked of every method (the library's
default jobs, the paper objective, the paper, Wachter, DiCE; validity, feasibility and
support judged by the policy and the data, L1 in a common space):
``python benchmarks/compare.py --quality [options]``, which runs
:mod:`benchmarks.quality` (``python benchmarks/quality.py --help``).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import sys
import time
from typing import Callable

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.provenance import use_host_devices

if __name__ == "__main__":
    use_host_devices(sys.argv)

import jax
import numpy as np

from benchmarks import paper_baseline, peers

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
J_TOLERANCE = 1e-6   # "never worse than the paper by more than" this


@dataclasses.dataclass
class App:
    """An application's shared inputs: every method explains these states."""

    name: str
    tree: object                       # FlatTree
    black_box: Callable                # jit-able (B, m) -> (B, n)
    states: np.ndarray                 # (B, m)
    targets: np.ndarray                # (B, n)
    input_bounds: tuple                # (lower (m,), upper (m,))
    tolerance: float                   # validity, in output scales
    feature_names: tuple
    feasibility: Callable              # x_cf (B, m) -> (residual (B,), feasible (B,) bool)
    projection: object                 # the feasibility projection explain() can keep

    @functools.cached_property
    def paper_tree(self) -> paper_baseline.PaperTree:
        """The tree as the paper baseline reads it, built once."""
        return paper_baseline.PaperTree.from_flat(self.tree)

    def paper_problem(self, beta: float) -> paper_baseline.Problem:
        """Target mode with weight beta and this application's input bounds."""
        return paper_baseline.Problem.of("target", self.input_bounds, beta=beta)


# The application settings of the comparison: the pendulum in the paper's features and
# both with their feasibility projection (kept apart from the plain library runs).
SETTINGS = {"pendulum": {"view": "xy", "feasibility": "circle"}, "docking": {"view": "obs", "feasibility": "pose"}}


def application(name: str, num_states: int, seed: int = 0) -> App:
    """The pendulum (xy view) or the docking vessel as ``lmtcfe explain`` prepares it in
    target mode (the shipped policy and surrogate, ``num_states`` on-policy states, the
    application's default targets, target tolerance and input bounds)."""
    from lmtcfe_jax import apps

    if name not in SETTINGS:
        raise ValueError(f"unknown application {name!r}: {' or '.join(SETTINGS)}")
    app = apps.get(name)
    job = app.prepare({**app.defaults, **SETTINGS[name], "mode": "target", "states": num_states,
                       "seed": seed, "figure_states": 0, "out": None})
    kwargs = job.explain_kwargs
    return App(name, job.tree, job.black_box, job.states, kwargs["target"], kwargs["input_bounds"],
               kwargs["target_tolerance"], tuple(job.feature_names), job.feasibility_check,
               kwargs["feasibility"])


# ----------------------------------------------------------------------------- methods
def run_library(app: App, beta: float, correction_rounds: int = 0, projection=None, repeats: int = 7,
                target_rounds: int = 0):
    """The library's counterfactuals and the median seconds of ``repeats`` timed calls
    after a compiling one (the fastest is reported alongside)."""
    from lmtcfe_jax import explain

    def call():
        return explain(app.tree, app.states, mode="target", target=app.targets, black_box=app.black_box,
                       candidates="all", input_bounds=app.input_bounds, beta=beta,
                       target_tolerance=app.tolerance, correction_rounds=correction_rounds,
                       target_rounds=target_rounds, feasibility=projection)

    start = time.perf_counter()
    jax.block_until_ready(call().objective)
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = call()
        jax.block_until_ready(result.objective)
        times.append(time.perf_counter() - start)
    return (np.asarray(result.x_cf[:, 0], np.float64), float(np.median(times)),
            {"first_call_s": round(first, 3), "timed_calls": repeats,
             "fastest_states_per_s": round(len(app.states) / min(times), 1)})


def run_paper(app: App, beta: float, leaves: int):
    tree, problem = app.paper_tree, app.paper_problem(beta)
    black_box = paper_baseline.numpy_black_box(app.black_box)
    black_box(app.states[0])  # compile the one-state black box before timing
    start = time.perf_counter()
    results = paper_baseline.explain_states(tree, problem, app.states, app.targets, black_box, leaves)
    seconds = time.perf_counter() - start
    best = [res.x_cf[np.argmin(res.objective)] for res in results]
    return np.stack(best), seconds, {"leaves_solved": leaves}


def run_wachter(app: App, beta: float):
    feature_scale, output_scale = peers.default_scales(app.tree)
    lower, upper = app.input_bounds
    kwargs = dict(feature_scale=feature_scale, output_scale=output_scale, lower=lower, upper=upper,
                  beta=beta, tolerance=app.tolerance)
    peers.wachter_counterfactuals(app.black_box, app.states[:2], app.targets[:2], **kwargs)  # compile
    start = time.perf_counter()
    x_cf, info = peers.wachter_counterfactuals(app.black_box, app.states, app.targets, **kwargs)
    seconds = time.perf_counter() - start
    return np.asarray(x_cf, np.float64), seconds, {"steps_per_round": peers.WACHTER_STEPS,
                                                   "max_rounds": peers.WACHTER_ROUNDS}


def run_dice(app: App, num_states: int):
    _, output_scale = peers.default_scales(app.tree)
    states, targets = app.states[:num_states], app.targets[:num_states]
    half = app.tolerance * output_scale
    lower, upper = app.input_bounds
    predict = lambda x: np.asarray(app.black_box(np.asarray(x, np.float32)))[:, 0]
    start = time.perf_counter()
    x_cf, _ = peers.dice_counterfactuals(predict, states, np.concatenate([targets - half, targets + half], 1),
                                         feature_names=list(app.feature_names), lower=lower, upper=upper,
                                         train_states=app.states)
    seconds = time.perf_counter() - start
    return np.asarray(x_cf, np.float64), seconds, {"dice_method": peers.DICE_METHOD}


# ----------------------------------------------------------------------------- metrics
def tree_objective(app: App, x_cf, beta, states=None, targets=None):
    """J under the tree at x_cf, in float64 with the paper baseline's evaluator; inf where
    x_cf is NaN."""
    states = app.states if states is None else states
    targets = app.targets if targets is None else targets
    tree, problem = app.paper_tree, app.paper_problem(beta)
    finite = np.all(np.isfinite(x_cf), axis=1)
    leaves = np.asarray(app.tree.apply(np.where(finite[:, None], x_cf, 0.0).astype(np.float32)))
    return np.array([paper_baseline.objective(tree, problem, int(l), x, r, z) if ok else np.inf
                     for l, x, r, z, ok in zip(leaves, states, targets, x_cf, finite)])


def metrics(app: App, x_cf, seconds, beta, *, lmt: bool, states_used: int) -> dict:
    states, targets = app.states[:states_used], app.targets[:states_used]
    feature_scale, output_scale = peers.default_scales(app.tree)
    finite = np.all(np.isfinite(x_cf), axis=1)
    safe = np.where(finite[:, None], x_cf, states).astype(np.float32)
    y_bb = np.asarray(app.black_box(safe), np.float64)
    y_tree = np.asarray(app.tree.predict(safe), np.float64)
    met = finite & np.all(np.abs(y_bb - targets) <= app.tolerance * output_scale, axis=1)
    dx = (x_cf - states) / feature_scale
    residual, feasible = app.feasibility(np.where(finite[:, None], x_cf, np.nan))
    tree, problem = app.paper_tree, app.paper_problem(beta)
    j_bb = np.array([paper_baseline.objective_of_output(tree, problem, x, r, z, y) if ok else np.inf
                     for x, r, z, y, ok in zip(states, targets, x_cf, y_bb, finite)])
    row = {
        "states": states_used, "seconds": round(seconds, 4),
        "ms_per_state": round(1e3 * seconds / states_used, 4),
        "states_per_s": round(states_used / seconds, 1),
        "found": round(float(finite.mean()), 4), "validity": round(float(met.mean()), 4),
        "l1": _mean(np.sum(np.abs(dx), 1)[finite]), "l2": _mean(np.linalg.norm(dx, axis=1)[finite]),
        "features_changed": _mean(np.sum(np.abs(dx) > 1e-6, 1)[finite]),
        "feasibility_residual": _mean(residual[finite]), "feasible": round(float(np.mean(feasible & finite)), 4),
        "fidelity_gap": _mean(np.mean(np.abs(y_tree - y_bb) / output_scale, 1)[finite]),
        "J_black_box_median": _median(j_bb[finite]),
    }
    if lmt:
        row["J_tree_median"] = _median(tree_objective(app, x_cf, beta, states, targets)[finite])
    return row, j_bb


def _mean(a):
    return round(float(np.mean(a)), 6) if len(a) else None


def _median(a):
    return round(float(np.median(a)), 6) if len(a) else None


def against_paper(app, beta, x_lib, x_paper) -> dict:
    """Per state, J under the tree of the library's counterfactual against the paper's."""
    j_lib, j_paper = tree_objective(app, x_lib, beta), tree_objective(app, x_paper, beta)
    both = np.isfinite(j_lib) & np.isfinite(j_paper)
    diff = j_lib[both] - j_paper[both]
    return {"states_compared": int(both.sum()),
            "paper_only": int(np.sum(np.isfinite(j_paper) & ~np.isfinite(j_lib))),
            "max_J_excess": float(diff.max()) if both.any() else None,
            "worse_than_paper": int(np.sum(diff > J_TOLERANCE)),
            "strictly_better_share": round(float(np.mean(diff < -J_TOLERANCE)), 4) if both.any() else None,
            "median_J_improvement": _median(-diff)}


# ----------------------------------------------------------------------------- report
COLUMNS = (("method", "method"), ("states", "states"), ("ms_per_state", "ms/state"),
           ("states_per_s", "states/s"), ("validity", "valid"), ("l1", "L1"), ("l2", "L2"),
           ("features_changed", "changed"), ("feasible", "feasible"), ("fidelity_gap", "gap"),
           ("J_tree_median", "J tree"), ("J_black_box_median", "J black box"))


def markdown(rows, comparisons, header) -> str:
    lines = [header, ""]
    for app in dict.fromkeys(r["app"] for r in rows):
        lines += [f"### {app}", "", "| " + " | ".join(t for _, t in COLUMNS) + " |",
                  "|" + "---|" * len(COLUMNS)]
        for r in (r for r in rows if r["app"] == app):
            lines.append("| " + " | ".join(_cell(r.get(k)) for k, _ in COLUMNS) + " |")
        c = comparisons.get(app)
        if c:
            lines += ["", f"Library vs paper, J under the tree per state ({c['states_compared']} states): "
                          f"max excess {c['max_J_excess']:.3g}, worse by more than {J_TOLERANCE:g} on "
                          f"{c['worse_than_paper']}, strictly better on {100 * c['strictly_better_share']:.1f}%, "
                          f"median improvement {c['median_J_improvement']:.4g}; speed-up "
                          f"{c['speedup']:.0f}× (states/s)."]
        lines.append("")
    return "\n".join(lines)


def _cell(v):
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def plot(rows, path):
    from matplotlib.figure import Figure

    apps_ = list(dict.fromkeys(r["app"] for r in rows))
    panels = (("states_per_s", "states/s (log)", True), ("validity", "validity", False),
              ("J_black_box_median", "median J (black box)", False))
    fig = Figure(figsize=(12, 3.4 * len(apps_)))
    for i, app in enumerate(apps_):
        sub = [r for r in rows if r["app"] == app]
        for j, (key, label, log) in enumerate(panels):
            ax = fig.add_subplot(len(apps_), len(panels), i * len(panels) + j + 1)
            values = [r[key] or 0.0 for r in sub]
            ax.bar(range(len(sub)), values, color="tab:blue")
            ax.set_xticks(range(len(sub)), [r["method"] for r in sub], rotation=25, ha="right", fontsize=8)
            if log:
                ax.set_yscale("log")
            ax.set_title(f"{app}: {label}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--quality" in argv:   # the quality comparison: benchmarks/quality.py
        from benchmarks import quality
        return quality.main([a for a in argv if a != "--quality"])
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=1000, help="states per application")
    parser.add_argument("--apps", default="pendulum,docking")
    parser.add_argument("--beta", type=float, default=10.0,
                        help="output weight of J for every method (Wachter's starting λ)")
    parser.add_argument("--correction-rounds", type=int, default=4)
    parser.add_argument("--target-rounds", type=int, default=16, help="target_rounds of lmtcfe+target")
    parser.add_argument("--paper-leaves", type=int, default=3, help="leaves the paper's method solves per state")
    parser.add_argument("--paper-states", type=int, default=None,
                        help="states the paper baseline explains (default all); the J comparison uses these")
    parser.add_argument("--dice-states", type=int, default=None, help="states DiCE explains (default all)")
    parser.add_argument("--methods", default="lmtcfe,lmtcfe+correction,lmtcfe+target,lmtcfe+correction+projection,"
                                           "paper,wachter,dice")
    parser.add_argument("--host-devices", type=int, default=1,
                        help="expose the CPU as this many devices, which the library's batches are split across")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=RESULTS)
    args = parser.parse_args(argv)
    methods = args.methods.split(",")
    rows, comparisons, x_by = [], {}, {}
    for name in args.apps.split(","):
        app = application(name, args.states, args.seed)
        runs = {
            "lmtcfe": lambda: run_library(app, args.beta),
            "lmtcfe+correction": lambda: run_library(app, args.beta, args.correction_rounds),
            "lmtcfe+target": lambda: run_library(app, args.beta, args.correction_rounds,
                                                 target_rounds=args.target_rounds),
            "lmtcfe+correction+projection": lambda: run_library(app, args.beta, args.correction_rounds,
                                                                app.projection, repeats=1),
            "paper": lambda: run_paper(_first(app, args.paper_states), args.beta, args.paper_leaves),
            "wachter": lambda: run_wachter(app, args.beta),
            "dice": lambda: run_dice(app, args.dice_states or args.states),
        }
        for method in methods:
            if method == "dice" and app.targets.shape[1] != 1:
                continue   # DiCE's regression explainer has one output
            print(f"[compare] {name}: {method}", file=sys.stderr, flush=True)
            x_cf, seconds, extra = runs[method]()
            row, _ = metrics(app, x_cf, seconds, args.beta, lmt=method.startswith(("lmtcfe", "paper")),
                             states_used=len(x_cf))
            row = {"benchmark": "compare", "app": name, "method": method, **row, **extra}
            x_by[name, method] = x_cf
            print(json.dumps(row), flush=True)
            rows.append(row)
        if ("lmtcfe" in methods) and ("paper" in methods):
            used = len(x_by[name, "paper"])
            c = against_paper(_first(app, used), args.beta, x_by[name, "lmtcfe"][:used], x_by[name, "paper"])
            rate = {r["method"]: r["states_per_s"] for r in rows if r["app"] == name}
            c["speedup"] = rate["lmtcfe"] / rate["paper"]
            comparisons[name] = c
            print(json.dumps({"benchmark": "compare", "app": name, "library_vs_paper": c}), flush=True)
    meta = {"beta": args.beta, "correction_rounds": args.correction_rounds,
            "target_rounds": args.target_rounds, "paper_leaves": args.paper_leaves,
            "seed": args.seed, "device": jax.devices()[0].device_kind, "devices": len(jax.local_devices()),
            "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "load_average": [round(v, 2) for v in os.getloadavg()]}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "compare.json"), "w") as fh:
        json.dump({"meta": meta, "rows": rows, "library_vs_paper": comparisons}, fh, indent=1)
    header = (f"Target mode, β = {args.beta:g}, {args.states} on-policy states per application, "
              f"`python benchmarks/compare.py` ({meta['cpu_count']} CPU cores, the library on "
              f"{meta['devices']} device(s), load average {meta['load_average'][0]}).")
    with open(os.path.join(args.out, "compare.md"), "w") as fh:
        fh.write(markdown(rows, comparisons, header))
    plot(rows, os.path.join(args.out, "compare.png"))


def _first(app: App, num: int | None) -> App:
    """The application restricted to its first ``num`` states (all when None)."""
    if num is None:
        return app
    return dataclasses.replace(app, states=app.states[:num], targets=app.targets[:num])


if __name__ == "__main__":
    main()
