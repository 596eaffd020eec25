"""Summaries and plain-language descriptions of an Explanation."""

from __future__ import annotations

import numpy as np

from lmtcfe_jax.explain import Explanation, Status


DISTINCT_RESOLUTION = 1e-3   # feature scales: points closer than this count as one


def summarise(result: Explanation, seconds: float, first_call_seconds: float | None = None, *,
              feature_names=None, feature_units=None, output_names=None,
              output_units=None, feature_scale=None) -> dict:
    """Headline figures of an Explanation (best explanation per state) as a JSON-ready dict:
    speed, statuses (and the share not OK), objective, mean |dx| per feature, features
    changed, fidelity gap per output, the share in data support, validity by the black box
    (``valid_by_black_box_share``: change mode the asked change shown, target mode the target
    met, contrast mode the black box moving as the tree says) and, with ``feature_scale``
    (m,), the median L1 distance in feature scales and the distinct counterfactuals per
    distinct state (points within ``DISTINCT_RESOLUTION`` feature scales count as one).
    Names and units label the per-feature and per-output figures."""
    num_states = int(result.status.shape[0])
    status = np.bincount(np.asarray(result.status), minlength=len(Status))
    valid = np.asarray(result.valid[:, 0])
    m = int(result.states.shape[1])
    n = int(result.reference_output.shape[1])
    feature_names = list(feature_names or [f"x{j}" for j in range(m)])
    output_names = list(output_names or [f"y{j}" for j in range(n)])
    summary = {
        "states": num_states, "seconds": round(seconds, 4),
        "states_per_s": round(num_states / seconds, 1),
        "status": {s.name.lower(): int(status[s]) for s in Status},
        "share_not_ok": round(float(1.0 - status[Status.OK] / num_states), 4),
        "explained_share": round(float(valid.mean()), 4),
        "feature_names": feature_names,
        "feature_units": list(feature_units or [""] * m),
        "output_names": output_names,
        "output_units": list(output_units or [""] * n),
    }
    if first_call_seconds is not None:
        summary["first_call_s"] = round(first_call_seconds, 3)
    if valid.any():
        dx = np.abs(np.asarray(result.x_cf[:, 0]) - np.asarray(result.states))[valid]
        summary["mean_objective"] = round(float(np.asarray(result.objective[:, 0])[valid].mean()), 6)
        summary["mean_abs_dx"] = np.asarray(dx.mean(axis=0), np.float64).round(5).tolist()
        summary["mean_abs_dx_by_feature"] = dict(zip(feature_names, summary["mean_abs_dx"]))
        changed = np.asarray(result.changed[:, 0])[valid].sum(axis=1)
        summary["mean_features_changed"] = round(float(changed.mean()), 4)
        summary["median_features_changed"] = float(np.median(changed))
        if result.fidelity_gap is not None:
            gap = np.asarray(result.fidelity_gap[:, 0], np.float64)[valid]
            summary["mean_fidelity_gap"] = gap.mean(axis=0).round(5).tolist()
            summary["median_fidelity_gap"] = np.median(gap, axis=0).round(5).tolist()
            summary["max_fidelity_gap"] = gap.max(axis=0).round(5).tolist()
            summary["mean_fidelity_gap_by_output"] = dict(zip(output_names, summary["mean_fidelity_gap"]))
        if result.in_support is not None:
            summary["in_support_share"] = round(float(np.asarray(result.in_support[:, 0])[valid].mean()), 4)
        if result.target_met is not None:
            summary["target_met_share"] = round(float(np.asarray(result.target_met[:, 0])[valid].mean()), 4)
            summary["valid_by_black_box_share"] = summary["target_met_share"]
        if result.change_met is not None:
            summary["change_met_share"] = round(float(np.asarray(result.change_met[:, 0])[valid].mean()), 4)
            summary["valid_by_black_box_share"] = summary["change_met_share"]
        if result.target is None and result.change_met is None and result.y_cf_black_box is not None:
            y = np.asarray(result.reference_output, np.float64)[valid]
            d_tree = np.asarray(result.y_cf_tree[:, 0], np.float64)[valid] - y
            d_bb = np.asarray(result.y_cf_black_box[:, 0], np.float64)[valid] - y
            agree = np.all((np.sign(d_tree) == np.sign(d_bb)) | (np.abs(d_tree) < 1e-6), axis=1)
            summary["same_direction_share"] = round(float(agree.mean()), 4)
            summary["valid_by_black_box_share"] = summary["same_direction_share"]
        if feature_scale is not None:
            scale = np.asarray(feature_scale, np.float64)
            summary["median_l1_feature_scales"] = round(float(np.median((dx / scale).sum(axis=1))), 5)
            states = np.asarray(result.states, np.float64)[valid]
            summary["distinct_states"] = _distinct(states, scale)
            summary["distinct_counterfactuals"] = _distinct(np.asarray(result.x_cf[:, 0], np.float64)[valid], scale)
            summary["distinct_share"] = round(summary["distinct_counterfactuals"] / summary["distinct_states"], 4)
    return summary


def _distinct(points, scale) -> int:
    """Points (B, m) that differ by at least DISTINCT_RESOLUTION feature scales."""
    return int(np.unique(np.round(points / (DISTINCT_RESOLUTION * scale)), axis=0).shape[0])


def format_summary(summary: dict) -> str:
    """The summary of :func:`summarise` (and an application's additions) as aligned lines."""
    units = dict(zip(summary.get("feature_names", []), summary.get("feature_units", [])))
    out_units = dict(zip(summary.get("output_names", []), summary.get("output_units", [])))
    rows = []
    if "first_call_s" in summary:
        rows.append(("first call (compile + run)", f"{summary['first_call_s']:.2f} s"))
    timed = summary.get("timed_calls_s")
    rows.append((f"explain (median of {len(timed)} timed calls)" if timed else "explain (second call)",
                 f"{summary['seconds']:.3f} s for {summary['states']:,} states: {summary['states_per_s']:,.0f} states/s"))
    st = summary["status"]
    rows.append(("status", ", ".join(f"{k} {v}" for k, v in st.items())
                 + f" (not ok: {100 * summary['share_not_ok']:.2f}%)"))
    if "target_met_share" in summary:
        rows.append(("valid: target met by the black box", f"{100 * summary['target_met_share']:.2f}% of explained"))
    if "change_met_share" in summary:
        rows.append(("valid: the black box shows the change", f"{100 * summary['change_met_share']:.2f}% of explained"))
    if "same_direction_share" in summary:
        rows.append(("valid: black box moves as the tree says",
                     f"{100 * summary['same_direction_share']:.2f}% of explained"))
    if "mean_fidelity_gap_by_output" in summary:
        rows.append(("fidelity gap |tree - black box| at x_cf", ", ".join(
            f"{k} median {md:.3g}, mean {v:.3g}{_unit(out_units.get(k, ''))} (max {mx:.3g})"
            for (k, v), md, mx in zip(summary["mean_fidelity_gap_by_output"].items(),
                                      summary["median_fidelity_gap"], summary["max_fidelity_gap"]))))
    if "in_support_share" in summary:
        rows.append(("in the surrogate's data support", f"{100 * summary['in_support_share']:.2f}% of explained"))
    if "mean_abs_dx_by_feature" in summary:
        rows.append(("mean |dx|", ", ".join(f"{k} {v:.4g}{_unit(units.get(k, ''))}"
                                            for k, v in summary["mean_abs_dx_by_feature"].items())))
        rows.append(("features changed", f"median {summary['median_features_changed']:g}, "
                                         f"mean {summary['mean_features_changed']:.3g}"))
    if "median_l1_feature_scales" in summary:
        rows.append(("L1 distance (feature scales)", f"median {summary['median_l1_feature_scales']:.3g}"))
        rows.append(("distinct counterfactuals / distinct states",
                     f"{summary['distinct_counterfactuals']:,} / {summary['distinct_states']:,} "
                     f"({100 * summary['distinct_share']:.1f}%)"))
    if "feasible_share" in summary and "feasible_label" in summary:
        share = summary["feasible_share"]
        rows.append((f"feasible: {summary['feasible_label']}",
                     "n/a" if share is None else f"{100 * share:.2f}% of explained"))
    elif "feasible_share" in summary:
        share = summary["feasible_share"]
        rows.append((f"feasible (|x²+y²-1| <= {summary.get('feasible_tolerance', 1e-3):g})",
                     "n/a" if share is None else
                     f"{100 * share:.2f}% (projection: {summary.get('feasibility', '?')})"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def describe(result: Explanation, i: int, rank: int = 0, feature_names=None, output_names=None,
             feature_units=None, output_units=None) -> str:
    """State ``i``'s explanation number ``rank`` in words: "had x0 been 0.31 larger, y0
    would have been 1.2 lower". Outputs are the black box's where it was given."""
    if int(result.status[i]) != Status.OK or not bool(result.valid[i, rank]):
        return f"state {i}: no explanation ({Status(int(result.status[i])).name.lower()})"
    x = np.asarray(result.states[i])
    x_cf = np.asarray(result.x_cf[i, rank])
    y = np.asarray(result.reference_output[i])
    y_cf = np.asarray(result.y_cf_black_box[i, rank] if result.y_cf_black_box is not None
                      else result.y_cf_tree[i, rank])
    changed = np.asarray(result.changed[i, rank])
    feature_names = feature_names or [f"x{j}" for j in range(x.shape[0])]
    output_names = output_names or [f"y{j}" for j in range(y.shape[0])]
    feature_units = feature_units or [""] * x.shape[0]
    output_units = output_units or [""] * y.shape[0]
    causes = [f"{feature_names[j]} been {abs(x_cf[j] - x[j]):.3g}{_unit(feature_units[j])} "
              f"{'larger' if x_cf[j] > x[j] else 'smaller'}" for j in np.flatnonzero(changed)]
    effects = [f"{output_names[o]} would have been {abs(y_cf[o] - y[o]):.3g}{_unit(output_units[o])} "
               f"{'higher' if y_cf[o] > y[o] else 'lower'} ({y[o]:.3g} -> {y_cf[o]:.3g})"
               for o in range(y.shape[0])]
    text = f"state {i}: had " + " and ".join(causes) + ", " + ", ".join(effects) + "."
    if confirmed(result, i, rank) is False:
        text += (" The black box does not confirm it: the tree predicts "
                 + ", ".join(f"{output_names[o]} {float(result.y_cf_tree[i, rank, o]):.3g}"
                             for o in range(y.shape[0])) + ".")
    return text


def confirmed(result: Explanation, i: int, rank: int = 0) -> bool | None:
    """Whether the black box confirms state ``i``'s explanation ``rank`` (change mode: it
    shows the asked change; target mode: it meets the target); None where nothing is
    asked of it (contrast mode, or no black box)."""
    met = result.change_met if result.change_met is not None else result.target_met
    return None if met is None else bool(met[i, rank])


def table_title(result: Explanation, i: int, rank: int = 0) -> str:
    """``state i``, with whether the black box confirms the explanation where that is asked."""
    verdict = confirmed(result, i, rank)
    return f"state {i}" + ("" if verdict is None else " (confirmed by the black box)" if verdict
                           else " (NOT confirmed by the black box: it does not act as the tree says)")


def _unit(unit: str) -> str:
    return f" {unit}" if unit else ""


def change_rows(result: Explanation, i: int, rank: int = 0, *, feature_names, feature_units,
                output_names, output_units) -> list[tuple]:
    """State ``i``'s explanation ``rank`` as rows (kind, name, unit, value, counterfactual
    value, change, target (target mode, actions; else NaN)) in the style of Fig. 3 of Gjærum et al.: every feature ("state"), then
    every output ("action", the black box's where it was given, else the tree's)."""
    x = np.asarray(result.states[i], np.float64)
    x_cf = np.asarray(result.x_cf[i, rank], np.float64)
    y = np.asarray(result.reference_output[i], np.float64)
    y_cf = np.asarray((result.y_cf_black_box if result.y_cf_black_box is not None
                       else result.y_cf_tree)[i, rank], np.float64)
    target = (np.full(y.shape, np.nan) if result.target is None else
              np.broadcast_to(np.asarray(result.target, np.float64), result.reference_output.shape)[i])
    rows = [("state", n, u, a, b, b - a, np.nan)
            for n, u, a, b in zip(feature_names, feature_units, x, x_cf)]
    rows += [("action", n, u, a, b, b - a, t)
             for n, u, a, b, t in zip(output_names, output_units, y, y_cf, target)]
    return rows


def format_change_table(rows, title: str | None = None, markdown: bool = False) -> str:
    """Rows of :func:`change_rows` as an aligned text table (or a markdown table); changes
    below 1e-6 in magnitude shown as 0 (unchanged)."""
    has_target = any(np.isfinite(r[6]) for r in rows)
    head = ("", "name", "unit", "value", "counterfactual", "change") + (("target",) if has_target else ())
    body = [(kind, name, unit, f"{a:+.3f}", f"{b:+.3f}", "0" if abs(d) < 1e-6 else f"{d:+.3f}")
            + ((f"{t:+.3f}" if np.isfinite(t) else "",) if has_target else ())
            for kind, name, unit, a, b, d, t in rows]
    if markdown:
        lines = ([f"**{title}**", ""] if title else []) + [
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines)
    widths = [max(len(r[k]) for r in [head] + body) for k in range(len(head))]
    lines = [title] if title else []
    lines += ["  ".join(c.rjust(w) if k >= 3 else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths)))
              for r in [head] + body]
    return "\n".join(lines)


def write_change_tables(result: Explanation, out_dir: str, indices=None, rank: int = 0, *,
                        feature_names, feature_units, output_names, output_units,
                        num_markdown: int = 20) -> list[str]:
    """``explanations.csv`` (one row per explained state: each feature's and each
    output's value, counterfactual value and change, and whether the black box confirms
    it where that is asked) and ``explanations.md`` (Fig. 3-style
    tables of the first ``num_markdown`` of ``indices``, default the explained states) in
    ``out_dir``. Returns the paths written."""
    import csv
    import os
    os.makedirs(out_dir, exist_ok=True)
    ok = np.flatnonzero((np.asarray(result.status) == Status.OK) & np.asarray(result.valid[:, rank]))
    indices = ok if indices is None else np.asarray(indices, int)
    names = dict(feature_names=feature_names, feature_units=feature_units,
                 output_names=output_names, output_units=output_units)
    csv_path = os.path.join(out_dir, "explanations.csv")
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        cols = ["state"]
        for n, u in list(zip(feature_names, feature_units)) + list(zip(output_names, output_units)):
            unit = f" ({u})" if u else ""
            cols += [f"{n}{unit}", f"{n}_cf{unit}", f"d_{n}{unit}"]
        if result.target is not None:
            cols += [f"{n}_target{f' ({u})' if u else ''}" for n, u in zip(output_names, output_units)]
        asked = result.change_met is not None or result.target_met is not None
        if asked:
            cols.append("confirmed_by_black_box")
        w.writerow(cols)
        for i in indices:
            row = [int(i)]
            rows = change_rows(result, int(i), rank, **names)
            for _, _, _, a, b, d, _ in rows:
                row += [f"{a:.6g}", f"{b:.6g}", f"{d:.6g}"]
            if result.target is not None:
                row += [f"{r[6]:.6g}" for r in rows if r[0] == "action"]
            if asked:
                row.append(int(confirmed(result, int(i), rank)))
            w.writerow(row)
    md_path = os.path.join(out_dir, "explanations.md")
    with open(md_path, "w") as fh:
        fh.write("# Counterfactual explanations: the state, the counterfactual state and the "
                 "change of each feature, and the actions at both\n\n")
        for i in indices[:num_markdown]:
            fh.write(format_change_table(change_rows(result, int(i), rank, **names),
                                         title=table_title(result, int(i), rank), markdown=True) + "\n\n")
    return [csv_path, md_path]
