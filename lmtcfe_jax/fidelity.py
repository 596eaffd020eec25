"""How closely a surrogate tree follows the black box: held-out errors and leaf occupancy."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from lmtcfe_jax.tree import FlatTree


@dataclasses.dataclass(frozen=True)
class FidelityReport:
    """Held-out fidelity of a surrogate, per output, and its training leaf occupancy.

    Attributes:
      r2, mae, max_error: (n,) per-output R², mean and max absolute error of the tree
        against the black box on ``num_holdout`` held-out states.
      leaf_counts: (L,) training samples per leaf, in FlatTree leaf order.
      num_train, num_holdout: sample counts.
      output_names: optional (n,) names for printing.
      states: optional description of the held-out states (e.g. "uniform in the data box").
    """

    r2: tuple[float, ...]
    mae: tuple[float, ...]
    max_error: tuple[float, ...]
    leaf_counts: tuple[int, ...]
    num_train: int
    num_holdout: int
    output_names: tuple[str, ...] | None = None
    states: str | None = None

    @classmethod
    def compute(cls, tree: FlatTree, X_holdout, Y_holdout, leaf_counts, *, num_train=None,
                output_names=None, states=None) -> "FidelityReport":
        """X_holdout: (B, m), Y_holdout: (B, n) black-box outputs, leaf_counts: (L,)."""
        X = np.asarray(X_holdout, np.float32)
        Y = np.asarray(Y_holdout, np.float64).reshape(len(X), -1)
        if len(X) < 2:
            raise ValueError(f"need at least 2 held-out states for R², got {len(X)}")
        if Y.shape[1] != tree.num_outputs:
            raise ValueError(f"held-out outputs have {Y.shape[1]} columns, the tree has "
                             f"{tree.num_outputs} outputs")
        error = np.asarray(tree.predict(X), np.float64) - Y
        spread = ((Y - Y.mean(axis=0)) ** 2).sum(axis=0)
        r2 = 1.0 - (error ** 2).sum(axis=0) / np.where(spread > 0, spread, np.nan)
        counts = np.asarray(leaf_counts, np.int64)
        if counts.shape != (int(np.asarray(tree.leaf_mask).sum()),):
            raise ValueError(f"expected one leaf count per tree leaf "
                             f"({int(np.asarray(tree.leaf_mask).sum())}), got shape {counts.shape}")
        return cls(r2=tuple(map(float, r2)), mae=tuple(map(float, np.abs(error).mean(axis=0))),
                   max_error=tuple(map(float, np.abs(error).max(axis=0))),
                   leaf_counts=tuple(map(int, counts)),
                   num_train=int(counts.sum() if num_train is None else num_train),
                   num_holdout=len(X),
                   output_names=None if output_names is None else tuple(map(str, output_names)),
                   states=states)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (for ``FlatTree.save(metadata={"fidelity": ...})``)."""
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FidelityReport":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown FidelityReport fields {sorted(unknown)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    def __str__(self) -> str:
        names = self.output_names or tuple(f"y{j}" for j in range(len(self.r2)))
        width = max(8, *map(len, names))
        counts = np.asarray(self.leaf_counts)
        held_out = f"held-out states, {self.states}" if self.states else "held-out states"
        lines = [f"Fidelity on {self.num_holdout} {held_out} ({len(counts)} leaves, "
                 f"{self.num_train} training samples; per leaf min {counts.min()}, "
                 f"median {int(np.median(counts))}, max {counts.max()})",
                 f"{'output':<{width}}  {'R²':>9}  {'MAE':>10}  {'max error':>10}"]
        for name, r2, mae, mx in zip(names, self.r2, self.mae, self.max_error):
            lines.append(f"{name:<{width}}  {r2:9.5f}  {mae:10.4g}  {mx:10.4g}")
        return "\n".join(lines)
