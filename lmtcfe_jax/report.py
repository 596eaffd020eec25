"""Summaries and plain-language descriptions of an Explanation."""

from __future__ import annotations

import numpy as np

from lmtcfe_jax.explain import Explanation, Status


def summarise(result: Explanation, seconds: float, first_call_seconds: float | None = None) -> dict:
    """Headline figures of an Explanation (best explanation per state) as a JSON-ready dict:
    speed, statuses, objective, mean |dx| per feature, fidelity gap and target validity."""
    num_states = int(result.status.shape[0])
    status = np.bincount(np.asarray(result.status), minlength=len(Status))
    valid = np.asarray(result.valid[:, 0])
    summary = {
        "states": num_states, "seconds": round(seconds, 4),
        "states_per_s": round(num_states / seconds, 1),
        "status": {s.name.lower(): int(status[s]) for s in Status},
    }
    if first_call_seconds is not None:
        summary["first_call_s"] = round(first_call_seconds, 3)
    if valid.any():
        dx = np.abs(np.asarray(result.x_cf[:, 0]) - np.asarray(result.states))[valid]
        summary["mean_objective"] = round(float(np.asarray(result.objective[:, 0])[valid].mean()), 6)
        summary["mean_abs_dx"] = np.asarray(dx.mean(axis=0), np.float64).round(5).tolist()
        summary["mean_features_changed"] = round(float(np.asarray(result.changed[:, 0])[valid].sum(axis=1).mean()), 4)
        if result.fidelity_gap is not None:
            summary["mean_fidelity_gap"] = np.asarray(np.asarray(result.fidelity_gap[:, 0])[valid].mean(axis=0), np.float64).round(5).tolist()
        if result.target_met is not None:
            summary["target_met_share"] = round(float(np.asarray(result.target_met[:, 0])[valid].mean()), 4)
    return summary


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
    return f"state {i}: had " + " and ".join(causes) + ", " + ", ".join(effects) + "."


def _unit(unit: str) -> str:
    return f" {unit}" if unit else ""
