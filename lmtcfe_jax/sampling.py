"""Fit a surrogate tree to a black box, drawing more states where the tree is worst.

The data sampling process of Gjærum et al. 2021: label states drawn from a sampler with the
black box, fit, then for a number of rounds draw candidate states (fresh draws and
perturbations of the states already used), keep those where the tree's error is largest,
and refit on everything.
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from sklearn.base import clone
from tqdm.auto import tqdm

from lmtcfe_jax.compilation import jit
from lmtcfe_jax.fidelity import FidelityReport
from lmtcfe_jax.fit import LinearModelTreeRegressor
from lmtcfe_jax.tree import FlatTree

_CHUNK = 65536  # black-box states per call, bounding its memory


def label(black_box: Callable, X, *, num_features: int | None = None,
          num_outputs: int | None = None) -> np.ndarray:
    """Black-box outputs of states in chunks. X: (B, m) -> (B, n) float64."""
    X = np.asarray(X, np.float32)
    if X.ndim != 2 or (num_features is not None and X.shape[1] != num_features):
        raise ValueError(f"expected states of shape (B, {num_features or 'm'}), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("the sampler returned NaN or inf states")
    f = jit(black_box)
    out = [np.asarray(f(X[i:i + _CHUNK]), np.float64) for i in range(0, len(X), _CHUNK)]
    Y = np.concatenate(out).reshape(len(X), -1) if out else np.zeros((0, num_outputs or 0))
    if num_outputs is not None and Y.shape[1] != num_outputs:
        raise ValueError(f"black box returned {Y.shape[1]} outputs, expected {num_outputs}")
    if not np.all(np.isfinite(Y)):
        raise ValueError("the black box returned NaN or inf outputs")
    return Y


def hardest_states(tree: FlatTree, X, Y, num: int, output_scale=None) -> np.ndarray:
    """Indices of the ``num`` states where the tree is furthest from the black box.

    X: (B, m), Y: (B, n) black-box outputs -> (num,) indices, largest error first. The
    error is ``sum_j ((tree_j - y_j) / output_scale_j)²`` (default the tree's scale)."""
    scale = np.asarray(tree.output_scale if output_scale is None else output_scale, np.float64)
    error = ((np.asarray(tree.predict(np.asarray(X, np.float32)), np.float64) - Y) / scale) ** 2
    order = np.argsort(-error.sum(axis=1), kind="stable")
    return order[:num]


def fit_surrogate(black_box: Callable, sampler: Callable, *, key: jax.Array, rounds: int = 3,
                  samples_per_round: int = 20_000, holdout: int = 10_000,
                  candidate_factor: int = 4, perturbation: float = 0.05,
                  estimator: LinearModelTreeRegressor | None = None,
                  output_names=None, progress: bool = True) -> tuple[FlatTree, FidelityReport]:
    """Fit a linear model tree surrogate of ``black_box`` on states from ``sampler``.

    Args:
      black_box: jit-able JAX function (B, m) -> (B, n), e.g. a policy's mean action.
      sampler: ``sampler(key, num) -> (num, m)`` states (policy rollouts, a box, ...).
      key: PRNG key.
      rounds: refinement rounds after the first fit.
      samples_per_round: states drawn for the first fit and added by each round.
      holdout: held-out states from the sampler for the fidelity report.
      candidate_factor: each round labels ``candidate_factor * samples_per_round``
        candidates, half fresh from the sampler, half perturbations of states already used
        (Gaussian, ``perturbation`` times each feature's spread, clipped to the data
        box), and keeps the ``samples_per_round`` with the largest error.
      estimator: the (unfitted) tree to fit, default ``LinearModelTreeRegressor()``.
      output_names: optional names for the report.
      progress: show a tqdm progress bar over the fits.

    Returns (tree, report): the final fit as a FlatTree and its FidelityReport; save both
    with ``tree.save(path, metadata={"fidelity": report.to_dict()})``.
    """
    for name, value, low in (("rounds", rounds, 0), ("samples_per_round", samples_per_round, 1),
                             ("holdout", holdout, 2), ("candidate_factor", candidate_factor, 1)):
        if not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if not perturbation >= 0:
        raise ValueError(f"perturbation must be >= 0, got {perturbation!r}")
    template = LinearModelTreeRegressor() if estimator is None else estimator
    key, k_train, k_hold = jax.random.split(key, 3)
    X = np.asarray(sampler(k_train, samples_per_round), np.float32)
    if X.ndim != 2 or X.shape[0] != samples_per_round:
        raise ValueError(f"sampler(key, {samples_per_round}) must return ({samples_per_round}, m) "
                         f"states, got shape {X.shape}")
    m = X.shape[1]
    Y = label(black_box, X, num_features=m)
    n = Y.shape[1]
    X_hold = np.asarray(sampler(k_hold, holdout), np.float32)
    Y_hold = label(black_box, X_hold, num_features=m, num_outputs=n)

    bar = tqdm(total=rounds + 1, desc="fit_surrogate", disable=not progress)
    model = clone(template).fit(X, Y)
    tree = model.to_flat_tree()
    bar.update(1)
    for _ in range(rounds):
        key, k_fresh, k_pick, k_noise = jax.random.split(key, 4)
        num_candidates = candidate_factor * samples_per_round
        fresh = np.asarray(sampler(k_fresh, num_candidates // 2), np.float32)
        picked = X[np.asarray(jax.random.randint(k_pick, (num_candidates - len(fresh),), 0, len(X)))]
        lower, upper = X.min(axis=0), X.max(axis=0)
        noise = np.asarray(jax.random.normal(k_noise, picked.shape)) * perturbation * (upper - lower)
        moved = np.clip(picked + noise, lower, upper).astype(np.float32)
        candidates = np.concatenate([fresh.reshape(-1, m), moved])
        Y_candidates = label(black_box, candidates, num_features=m, num_outputs=n)
        keep = hardest_states(tree, candidates, Y_candidates, samples_per_round)
        X = np.concatenate([X, candidates[keep]])
        Y = np.concatenate([Y, Y_candidates[keep]])
        model = clone(template).fit(X, Y)
        tree = model.to_flat_tree()
        bar.update(1)
    leaf_counts = model.node_samples_[np.asarray(tree.leaf_node)]
    report = FidelityReport.compute(tree, X_hold, Y_hold, leaf_counts, num_train=len(X),
                                    output_names=output_names)
    bar.set_postfix(r2_min=f"{min(report.r2):.4f}")
    bar.close()
    return tree, report
