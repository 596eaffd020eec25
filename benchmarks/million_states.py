"""Explain a million on-policy docking states in bounded memory.

    python benchmarks/million_states.py [--states 1000000] [--chunk 50000] [--seed 0]

The shipped docking policy and its 312-leaf surrogate, with the settings of
``lmtcfe explain docking`` (contrast mode, candidates "all", every counterfactual verified
by the policy, input bounds = the view's bounds within the tree's data bounds): the job is
prepared by the registry (``apps.get("docking")``) from its defaults (with one state, which
is not used), so its explain options are reused as they are. States come from
``apps.docking_sampler`` (the deterministic policy's episodes), ``--chunk`` at a time with
key fold_in(PRNGKey(seed), chunk index); every chunk is explained by one ``explain`` call
of the same shape (one compiled program; the last chunk is sampled in full and only its
first rows are counted when ``--chunk`` does not divide ``--states``). Only summary
statistics are kept: per chunk, ``report.summarise`` and the job's pose-consistency share
(``Job.summary_extra``), combined over chunks (status counts summed, means and shares
weighted by the chunk's explained states, maxima maximised).

Prints one JSON line (progress on stderr) and writes ``--out`` (default
benchmarks/results/million_states.json): states explained, wall time (rollouts and
summaries included) and explain time, states/s, peak RSS (ru_maxrss) and the RSS after
every chunk, os.getloadavg() along the way.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

import jax
import numpy as np

from provenance import library_info, load_average
from lmtcfe_jax import Status, apps, explain
from lmtcfe_jax.report import summarise

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "million_states.json")


def log(*parts):
    print(*parts, file=sys.stderr, flush=True)


def rss_mb() -> float:
    """Resident set size now (VmRSS), MiB."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_rss_mb() -> float:
    """ru_maxrss (KiB on Linux), MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Totals:
    """Summary statistics combined over chunks."""

    WEIGHTED = ("mean_objective", "mean_features_changed", "same_direction_share",
                "target_met_share", "feasible_share")
    WEIGHTED_LISTS = ("mean_abs_dx", "mean_fidelity_gap")

    def __init__(self):
        self.states = 0
        self.status = {s.name.lower(): 0 for s in Status}
        self.sums: dict = {}
        self.weights: dict = {}
        self.max_gap = None
        self.names: dict = {}

    def add(self, summary: dict, extra: dict):
        self.states += summary["states"]
        for k, v in summary["status"].items():
            self.status[k] += v
        explained = summary["status"]["ok"]   # status OK <=> the best slot is valid
        for key in self.WEIGHTED + self.WEIGHTED_LISTS:
            v = extra.get(key) if key == "feasible_share" else summary.get(key)
            if v is None or explained == 0:
                continue
            self.sums[key] = self.sums.get(key, 0.0) + np.asarray(v, np.float64) * explained
            self.weights[key] = self.weights.get(key, 0) + explained
        if "max_fidelity_gap" in summary:
            g = np.asarray(summary["max_fidelity_gap"], np.float64)
            self.max_gap = g if self.max_gap is None else np.maximum(self.max_gap, g)
        for key in ("feature_names", "output_names", "feature_units", "output_units"):
            self.names[key] = summary[key]
        for key in ("feasibility", "feasible_label", "feasible_tolerance"):
            if key in extra:
                self.names[key] = extra[key]

    def result(self) -> dict:
        out = {"states": self.states, "status_counts": dict(self.status),
               "explained_share": round(self.status["ok"] / max(self.states, 1), 6)}
        for key, total in self.sums.items():
            mean = total / self.weights[key]
            out[key] = (round(float(mean), 6) if np.ndim(mean) == 0 else
                        [round(float(v), 6) for v in mean])
        if "mean_abs_dx" in out:
            out["mean_abs_dx_by_feature"] = dict(zip(self.names["feature_names"], out["mean_abs_dx"]))
        if "mean_fidelity_gap" in out:
            out["mean_fidelity_gap_by_output"] = dict(zip(self.names["output_names"], out["mean_fidelity_gap"]))
        if self.max_gap is not None:
            out["max_fidelity_gap"] = [round(float(v), 5) for v in self.max_gap]
        out.update(self.names)
        return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--states", type=int, default=1_000_000)
    parser.add_argument("--chunk", type=int, default=50_000, help="states per explain call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=RESULTS)
    args = parser.parse_args(argv)
    if args.states < 1 or args.chunk < 1:
        parser.error("--states and --chunk must be >= 1")
    command = " ".join(["python benchmarks/million_states.py"] + (sys.argv[1:] if argv is None else list(argv)))
    load_start = load_average()
    t_start = time.perf_counter()

    # The docking job's own settings; its one sampled state is not used.
    app = apps.get("docking")
    job = app.prepare({**app.defaults, "states": 1, "figure_states": 0, "seed": args.seed, "out": None})
    env, view, policy, _, _ = apps.load_docking(app.defaults["view"])
    sampler = apps.docking_sampler(policy, env)
    kwargs = job.explain_kwargs
    names = dict(feature_names=job.feature_names, feature_units=job.feature_units,
                 output_names=job.output_names, output_units=job.output_units)
    setup_s = time.perf_counter() - t_start
    rss_setup = rss_mb()
    log(f"docking job ready in {setup_s:.1f} s ({job.tree.num_leaves}-leaf tree, mode "
        f"{kwargs['mode']}), RSS {rss_setup:.0f} MiB; explaining {args.states:,} states, "
        f"{args.chunk:,} per call")

    num_chunks = -(-args.states // args.chunk)
    totals = Totals()
    key = jax.random.PRNGKey(args.seed)
    sample_s = explain_s = summary_s = 0.0
    chunk_explain_s, rss_after, loads = [], [], []
    t_loop = time.perf_counter()
    for i in range(num_chunks):
        t = time.perf_counter()
        states = view.from_observation(sampler(jax.random.fold_in(key, i), args.chunk))
        t_sampled = time.perf_counter()
        result = jax.block_until_ready(explain(job.tree, states, **kwargs))
        t_explained = time.perf_counter()
        need = min(args.chunk, args.states - i * args.chunk)
        if need < args.chunk:
            result = jax.tree_util.tree_map(lambda a: a[:need], result)
        totals.add(summarise(result, t_explained - t_sampled, **names), job.summary_extra(result) or {})
        del result, states
        t_done = time.perf_counter()
        sample_s += t_sampled - t
        explain_s += t_explained - t_sampled
        summary_s += t_done - t_explained
        chunk_explain_s.append(round(t_explained - t_sampled, 3))
        rss_after.append(round(rss_mb(), 1))
        loads.append(load_average())
        elapsed = t_done - t_loop
        rate = totals.states / elapsed
        eta = (num_chunks - i - 1) * (t_done - t) if i else float("nan")
        log(f"chunk {i + 1}/{num_chunks}: {totals.states:,} states, explain {chunk_explain_s[-1]:.2f} s "
            f"({args.chunk / chunk_explain_s[-1]:,.0f} states/s), rollout {t_sampled - t:.2f} s; "
            f"{rate:,.0f} states/s so far; RSS {rss_after[-1]:.0f} MiB (peak {peak_rss_mb():.0f}); "
            f"load {loads[-1]}; about {eta / 60:.1f} min left")
    wall_s = time.perf_counter() - t_start
    loop_s = time.perf_counter() - t_loop
    steady = chunk_explain_s[1:] or chunk_explain_s
    settings = {k: v for k, v in kwargs.items() if k not in ("black_box", "input_bounds", "target")}
    if "input_bounds" in kwargs:
        settings["input_bounds"] = [np.asarray(b, np.float64).round(6).tolist() for b in kwargs["input_bounds"]]
    row = {
        "benchmark": "million_states", "application": "docking", "command": command,
        "states_requested": args.states, "states": totals.states, "chunk": args.chunk,
        "chunks": num_chunks, "sampled_not_counted": num_chunks * args.chunk - totals.states,
        "leaves": job.tree.num_leaves, "features": job.tree.num_features, "outputs": job.tree.num_outputs,
        "settings": settings,
        **totals.result(),
        "wall_s": round(wall_s, 2), "loop_s": round(loop_s, 2), "setup_s": round(setup_s, 2),
        "rollout_s": round(sample_s, 2), "explain_s": round(explain_s, 2), "summary_s": round(summary_s, 2),
        "first_chunk_explain_s": chunk_explain_s[0],
        "chunk_explain_s_min": min(steady), "chunk_explain_s_median": float(np.median(steady)),
        "states_per_s": round(totals.states / loop_s, 1),
        "states_per_s_wall": round(totals.states / wall_s, 1),
        "explain_states_per_s": round(len(steady) * args.chunk / sum(steady), 1),
        "peak_rss_mb": round(peak_rss_mb(), 1), "rss_after_setup_mb": round(rss_setup, 1),
        "rss_after_first_chunk_mb": rss_after[0], "rss_after_last_chunk_mb": rss_after[-1],
        "rss_after_chunk_mb": rss_after,
        "load_avg_start": load_start, "load_avg_end": load_average(),
        "load_avg_1min_max": max(l[0] for l in loads),
        "device": jax.devices()[0].device_kind, "devices": len(jax.local_devices()),
        "cpu_count": os.cpu_count(), "machine": platform.machine(), "jax": jax.__version__,
        "library": library_info(),
    }
    print(json.dumps(row), flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(row, fh, indent=1)
    return row


if __name__ == "__main__":
    main()
