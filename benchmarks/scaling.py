"""How explain(..., candidates="all") scales: states/s against batch size, number of
leaves and input dimension, on synthetic linear model trees (lmtcfe_jax.synthetic).

    python benchmarks/scaling.py [--sweeps batch,leaves,dims] [--modes contrast,target]
    python benchmarks/scaling.py --quick          # smoke run: tiny trees, a few points

Sweeps (each point: one tree, one batch shape, one mode):

* batch:  1, 10, 100, 1,000, 10,000, 100,000 states on a pendulum-size tree (220 leaves,
  3 features, 1 output) and a docking-size tree (312 leaves, 8 features, 5 outputs);
* leaves: 64 ... 4,096 leaves, 4 features, 2 outputs, 4,096 states;
* dims:   2, 4, 8, 16, 32 features, 256 leaves, 2 outputs, 2,048 states.

Each point runs one compiled program (explain compiles once per batch shape and
options): the first call is timed apart (``first_call_s``; ``compile_s`` is XLA's backend
compile time and ``trace_s`` JAX's tracing and lowering time, both read from
jax.monitoring during that call; the in-memory caches are cleared before each point so
every point compiles cold), then the call is repeated on the same states (at least
``--repeats`` times and ``--min-time`` seconds, at most ``--max-time`` seconds once two
calls are done) and the best time gives ``states_per_s``. A point whose estimated time
(from the previous point of its sweep) would overrun the sweep's share of ``--budget``
is skipped and written as a row with ``skipped`` and the reason.

Prints one JSON line per point (progress on stderr) and writes ``--out`` (default
benchmarks/results/scaling.json; with --quick a file in the temp dir) with all rows, plus
the .md tables and the .png figure next to it. Every row records os.getloadavg().
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np

from provenance import library_info, load_average
from lmtcfe_jax import Status, explain
from lmtcfe_jax.synthetic import fit_tree, make_function

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "scaling.json")
SWEEPS = ("batch", "leaves", "dims")

FULL = {
    "batch": {"trees": [{"name": "pendulum-size", "leaves": 220, "features": 3, "outputs": 1},
                        {"name": "docking-size", "leaves": 312, "features": 8, "outputs": 5}],
              "values": [1, 10, 100, 1_000, 10_000, 100_000]},
    "leaves": {"features": 4, "outputs": 2, "states": 4096,
               "values": [64, 128, 256, 512, 1024, 2048, 4096]},
    "dims": {"leaves": 256, "outputs": 2, "states": 2048, "values": [2, 4, 8, 16, 32]},
}
QUICK = {  # contrast mode only unless --modes says otherwise
    "batch": {"trees": [{"name": "small", "leaves": 16, "features": 2, "outputs": 1}],
              "values": [1, 16]},
    "leaves": {"features": 2, "outputs": 1, "states": 64, "values": [8]},
    "dims": {"leaves": 8, "outputs": 1, "states": 64, "values": [3]},
}
# Share of --budget per sweep (the batch sweep has two trees and the largest batches).
BUDGET_SHARE = {"batch": 0.45, "leaves": 0.3, "dims": 0.25}


def log(*parts):
    print(*parts, file=sys.stderr, flush=True)


class CompileEvents:
    """Sums jax.monitoring durations (tracing, lowering, backend compile) while active."""

    def __init__(self):
        self.totals: dict[str, float] = {}
        jax.monitoring.register_event_duration_secs_listener(self._record)

    def _record(self, name, duration, **_):
        self.totals[name] = self.totals.get(name, 0.0) + duration

    def take(self) -> dict[str, float]:
        out, self.totals = self.totals, {}
        return out


def make_tree(leaves, features, outputs, seed=0):
    """A synthetic tree and its black box; fit time measured. CART needs
    min_samples_leaf (20) samples per leaf, so large trees get more samples."""
    f = make_function(features, outputs, seed)
    samples = max(20_000, 50 * leaves)
    start = time.perf_counter()
    tree = fit_tree(f, features, leaves, num_samples=samples, seed=seed)
    fit_s = time.perf_counter() - start
    log(f"  fitted {tree.num_leaves}-leaf tree ({features} features, {outputs} outputs, "
        f"{samples} samples) in {fit_s:.2f} s")
    return f, tree, {"fit_s": round(fit_s, 3), "fit_samples": samples}


def measure(f, tree, num_states, mode, events, args, seed=0):
    """One point: cold first call, then best of the repeated calls."""
    m = tree.num_features
    rng = np.random.default_rng(seed + 1)
    states = rng.uniform(-1, 1, size=(num_states, m)).astype(np.float32)
    kwargs = {"mode": mode, "candidates": "all"}
    if mode == "target":
        kwargs["target"] = np.asarray(f(np.zeros((1, m))))[0] + 0.5
    jax.clear_caches()
    events.take()
    start = time.perf_counter()
    result = jax.block_until_ready(explain(tree, states, **kwargs))
    first = time.perf_counter() - start
    compile_events = events.take()
    status = np.bincount(np.asarray(result.status), minlength=len(Status))
    del result
    times = []
    while True:
        start = time.perf_counter()
        jax.block_until_ready(explain(tree, states, **kwargs))
        times.append(time.perf_counter() - start)
        total = sum(times)
        if len(times) >= args.max_repeats:
            break
        if len(times) >= args.repeats and total >= args.min_time:
            break
        if len(times) >= 2 and total >= args.max_time:
            break
    recompiled = sum(v for k, v in events.take().items() if k.endswith("backend_compile_duration"))
    best = min(times)
    trace = sum(v for k, v in compile_events.items()
                if k.endswith(("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration")))
    return {
        "mode": mode, "states": num_states, "candidates": "all",
        "first_call_s": round(first, 4),
        "compile_s": round(compile_events.get("/jax/core/compile/backend_compile_duration", 0.0), 4),
        "trace_s": round(trace, 4),
        "steady_s": round(best, 6), "steady_median_s": round(float(np.median(times)), 6),
        "repeats": len(times), "states_per_s": round(num_states / best, 1),
        "us_per_state": round(best / num_states * 1e6, 3),
        "recompiled_in_steady_s": round(recompiled, 4),
        "status_counts": {s.name.lower(): int(status[s]) for s in Status},
    }


def estimate_point_s(prev, num_states):
    """Seconds a point would take: the previous point's first call and repeats, scaled
    linearly in the number of states (throughput only grows with the batch)."""
    if prev is None:
        return 0.0
    steady = prev["steady_s"] * num_states / prev["states"]
    return prev["first_call_s"] - prev["steady_s"] + steady + max(2, prev["repeats"]) * steady


def sweep_points(name, spec):
    """(label, tree spec, x value, num_states) per point of a sweep, in order."""
    if name == "batch":
        for t in spec["trees"]:
            for b in spec["values"]:
                yield t["name"], t, b, b
    elif name == "leaves":
        for L in spec["values"]:
            yield f"{spec['features']}x{spec['outputs']}", {
                "name": f"{L} leaves", "leaves": L, "features": spec["features"],
                "outputs": spec["outputs"]}, L, spec["states"]
    else:
        for m in spec["values"]:
            yield f"{spec['leaves']} leaves x{spec['outputs']}", {
                "name": f"{m} features", "leaves": spec["leaves"], "features": m,
                "outputs": spec["outputs"]}, m, spec["states"]


def run_sweep(name, spec, modes, budget_s, events, args):
    rows, trees = [], {}
    start = time.perf_counter()
    prev = {}            # (series label, mode) -> last measured row
    stopped = set()      # series stopped by the budget (later, larger points skipped too)
    for label, tspec, x, num_states in sweep_points(name, spec):
        key = (tspec["leaves"], tspec["features"], tspec["outputs"])
        for mode in modes:
            series = (label, mode)
            base = {"benchmark": "scaling", "sweep": name, "series": label, "x": x,
                    "tree": tspec["name"] if name != "batch" else label,
                    "leaves_requested": tspec["leaves"], "features": tspec["features"],
                    "outputs": tspec["outputs"]}
            left = budget_s - (time.perf_counter() - start)
            estimate = estimate_point_s(prev.get(series), num_states)
            if series in stopped or estimate > left:
                reason = (f"estimated {estimate:.0f} s > {max(left, 0):.0f} s left of the {name} "
                          f"sweep's {budget_s:.0f} s budget" if series not in stopped else
                          "a smaller point of this series was already skipped")
                stopped.add(series)
                row = {**base, "mode": mode, "states": num_states, "skipped": True,
                       "reason": reason, "load_avg": load_average()}
                log(f"[{name}] {label} {mode} x={x}: skipped ({reason})")
                print(json.dumps(row), flush=True)
                rows.append(row)
                continue
            if key not in trees:
                trees.clear()    # one tree alive at a time
                trees[key] = make_tree(*key)
            f, tree, fit = trees[key]
            log(f"[{name}] {label} {mode} x={x} ({num_states} states, {tree.num_leaves} leaves) ...")
            load_before = load_average()
            r = measure(f, tree, num_states, mode, events, args)
            row = {**base, "leaves": tree.num_leaves, **fit, **r,
                   "load_avg_before": load_before, "load_avg": load_average(),
                   "device": jax.devices()[0].device_kind, "devices": len(jax.local_devices()),
                   "cpu_count": os.cpu_count(), "machine": platform.machine()}
            log(f"    {row['states_per_s']:,.0f} states/s (best of {row['repeats']}: "
                f"{row['steady_s']:.4g} s), first call {row['first_call_s']:.2f} s "
                f"(compile {row['compile_s']:.2f} s), load {row['load_avg']}")
            print(json.dumps(row), flush=True)
            rows.append(row)
            prev[series] = row
    log(f"[{name}] done in {time.perf_counter() - start:.0f} s")
    return rows


# ------------------------------------------------------------------------------ output
def _fmt(v, digits=0):
    return f"{v:,.{digits}f}"


def write_markdown(rows, path, meta):
    lines = ["# explain(..., candidates=\"all\") scaling", "",
             f"`{meta['command']}` — {meta['device']} ({meta['cpu_count']} CPU cores, "
             f"{meta['machine']}), JAX {meta['jax']}, lmtcfe_jax at commit "
             f"{(meta['library']['commit'] or '?')[:10]}"
             f"{' with local changes' if meta['library']['modified'] else ''}, float32. Load average (1, 5, 15 min) "
             f"{meta['load_avg_start']} at the start, {meta['load_avg_end']} at the end; "
             f"total {meta['total_s']:.0f} s. states/s: best of the repeated calls, compile "
             "excluded; first call: compile + trace + one run; compile: XLA backend compile.",
             ""]
    skipped = [r for r in rows if r.get("skipped")]
    lines += [("Points skipped by the time budget: " + "; ".join(
        f"{r['tree']} {r['mode']} at {r['x']:,} ({r['reason']})" for r in skipped)) if skipped
        else "Points skipped by the time budget: none (every sweep ran to its largest size).", ""]
    titles = {"batch": "States/s against batch size",
              "leaves": "States/s against number of leaves",
              "dims": "States/s against input dimension"}
    xname = {"batch": "states", "leaves": "leaves requested", "dims": "features"}
    for sweep in SWEEPS:
        part = [r for r in rows if r["sweep"] == sweep]
        if not part:
            continue
        lines += [f"## {titles[sweep]}", ""]
        first = part[0]
        if sweep == "leaves":
            lines += [f"{first['features']} features, {first['outputs']} outputs, "
                      f"{first['states']:,} states.", ""]
        elif sweep == "dims":
            lines += [f"{first['leaves_requested']} leaves, {first['outputs']} outputs, "
                      f"{first['states']:,} states.", ""]
        lines += [f"| tree | mode | {xname[sweep]} | leaves | states/s | best (s) | repeats | "
                  "first call (s) | compile (s) | tree fit (s) | ok / no_impr. / infeas. | load 1-min |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in part:
            if r.get("skipped"):
                lines.append(f"| {r['tree']} | {r['mode']} | {r['x']:,} | | skipped: {r['reason']} "
                             f"| | | | | | | {r['load_avg'][0]} |")
                continue
            st = r["status_counts"]
            lines.append(
                f"| {r['tree']} | {r['mode']} | {r['x']:,} | {r['leaves']} | {_fmt(r['states_per_s'])} "
                f"| {r['steady_s']:.4g} | {r['repeats']} | {r['first_call_s']:.2f} | {r['compile_s']:.2f} "
                f"| {r['fit_s']:.2f} | {st['ok']} / {st['no_improvement']} / {st['infeasible']} "
                f"| {r['load_avg'][0]} |")
        lines.append("")
    with open(path, "w") as fh:
        fh.write("\n".join(lines))


def write_figure(rows, path, meta):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 4.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    specs = [("batch", "states per call", True), ("leaves", "leaves", True),
             ("dims", "input dimension m", True)]
    styles = {"contrast": "-", "target": "--"}
    for ax, (sweep, xlabel, logx) in zip(axes, specs):
        part = [r for r in rows if r["sweep"] == sweep and not r.get("skipped")]
        for series in dict.fromkeys(r["series"] for r in part):
            for mode in ("contrast", "target"):
                pts = [r for r in part if r["series"] == series and r["mode"] == mode]
                if not pts:
                    continue
                xs = [r["x"] if sweep != "leaves" else r["leaves"] for r in pts]
                ax.plot(xs, [r["states_per_s"] for r in pts], styles[mode], marker="o",
                        label=f"{series}, {mode}" if sweep == "batch" else mode)
        ax.set_xscale("log", base=10 if sweep == "batch" else 2)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("states/s (compile excluded)")
        ax.grid(True, which="both", alpha=0.3)
        if part:
            ax.legend(fontsize=8)
        first = part[0] if part else None
        if sweep == "batch":
            ax.set_title("batch size")
        elif first:
            ax.set_title(f"leaves ({first['features']} features, {first['outputs']} outputs, "
                         f"{first['states']:,} states)" if sweep == "leaves" else
                         f"input dimension ({first['leaves_requested']} leaves, "
                         f"{first['outputs']} outputs, {first['states']:,} states)", fontsize=10)
    fig.suptitle(f"explain(candidates='all') on {meta['device']}, {meta['cpu_count']} cores; "
                 f"load avg {meta['load_avg_start'][0]}–{meta['load_avg_end'][0]}", fontsize=10)
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sweeps", default=",".join(SWEEPS))
    parser.add_argument("--modes", default=None, help="default contrast,target (--quick: contrast)")
    parser.add_argument("--quick", action="store_true", help="smoke run: tiny trees, few points")
    parser.add_argument("--repeats", type=int, default=5, help="at least this many timed calls")
    parser.add_argument("--min-time", type=float, default=2.0, help="repeat until this many seconds")
    parser.add_argument("--max-time", type=float, default=30.0,
                        help="stop repeating after this many seconds (once 2 calls are done)")
    parser.add_argument("--max-repeats", type=int, default=200)
    parser.add_argument("--budget", type=float, default=1320.0,
                        help="seconds for all sweeps together (split between the sweeps)")
    parser.add_argument("--out", default=None, help="JSON path; .md and .png written beside it")
    args = parser.parse_args(argv)
    sweeps = [s for s in args.sweeps.split(",") if s]
    modes = [m for m in (args.modes or ("contrast" if args.quick else "contrast,target")).split(",") if m]
    for s in sweeps:
        if s not in SWEEPS:
            parser.error(f"unknown sweep {s!r}; expected some of {SWEEPS}")
    for m in modes:
        if m not in ("contrast", "target"):
            parser.error(f"unknown mode {m!r}")
    if args.quick:
        args.repeats, args.min_time, args.max_time = 1, 0.0, 1.0
    out = args.out or (os.path.join(tempfile.gettempdir(), "scaling_quick.json") if args.quick else RESULTS)
    config = QUICK if args.quick else FULL
    events = CompileEvents()
    meta = {"command": " ".join(["python benchmarks/scaling.py"] + (sys.argv[1:] if argv is None else list(argv))),
            "device": jax.devices()[0].device_kind, "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "jax": jax.__version__, "library": library_info(),
            "load_avg_start": load_average()}
    t0 = time.perf_counter()
    rows = []
    for i, s in enumerate(sweeps):
        # Time a sweep leaves unused goes to the sweeps after it.
        left = args.budget - (time.perf_counter() - t0)
        share = BUDGET_SHARE[s] / sum(BUDGET_SHARE[t] for t in sweeps[i:])
        rows += run_sweep(s, config[s], modes, left * share, events, args)
    meta.update(total_s=time.perf_counter() - t0, load_avg_end=load_average())
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as fh:
        json.dump({"meta": meta, "rows": rows}, fh, indent=1)
    stem = os.path.splitext(out)[0]
    write_markdown(rows, stem + ".md", meta)
    write_figure(rows, stem + ".png", meta)
    log(f"wrote {out}, {stem}.md, {stem}.png ({meta['total_s']:.0f} s in all)")
    return rows


if __name__ == "__main__":
    main()
