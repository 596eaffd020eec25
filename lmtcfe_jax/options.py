"""ExplainOptions: the static settings of one explain() program (hashable, so one object
is the static part of the jit)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from lmtcfe_jax.problem import MAX_PROJECTED_DIM
from lmtcfe_jax.solve import SolverOptions

MODES = ("contrast", "target", "change")
SUPPORTS = ("leaf", "data")
ORDERINGS = ("tree", "box")


@dataclasses.dataclass(frozen=True)
class ExplainOptions:
    """What the compiled program depends on besides the arrays; see :func:`lmtcfe_jax.explain`
    for each setting's meaning."""

    mode: str
    black_box: Callable | None
    output_bounded: bool
    sparse: bool
    feasibility: Any
    num_explanations: int
    num_candidates: int
    ordering: str
    target_tolerance: float
    correction_rounds: int
    target_rounds: int
    state_chunk: int
    leaf_chunk: int
    solver: SolverOptions
    target_band: bool = False
    support: str = "leaf"
    support_margin: float = 0.0
    min_support: int = 1

    @property
    def contrast(self) -> bool:
        return self.mode == "contrast"

    @property
    def distance_only(self) -> bool:
        """Whether J is the distance alone under a hard requirement on the output
        (minimal-change contrast, the hard target band)."""
        return self.mode == "change" or self.target_band

    @property
    def checks_requirement(self) -> bool:
        """Whether correction keeps points that meet the requirement (the change, the
        band, the target) over those with a lower J."""
        return self.distance_only or self.target_rounds > 0

    def uses_exact_bounds(self, num_outputs: int, num_features: int) -> bool:
        """Whether the leaves' bounds are their optima themselves: then one solve per
        explanation, no branch and bound. :func:`lmtcfe_jax.problem.lower_bounds` in target
        mode with one output, no L0, output bounds or feasibility projection; the closed
        form of minimal change (and of the hard band with one output) without L0."""
        if self.distance_only:
            return not self.sparse and (self.mode == "change" or num_outputs == 1)
        return (self.mode == "target" and num_outputs == 1 and num_features <= MAX_PROJECTED_DIM
                and not self.output_bounded and not self.sparse and self.feasibility is None)

    def uses_refined_bounds(self, num_outputs: int, num_features: int) -> bool:
        """Whether the branch and bound refines open leaves' bounds with
        :func:`lmtcfe_jax.problem.refined_lower_bound` before solving them: target mode with
        several outputs, no output bounds, L0 or feasibility projection, m up to the
        projection bound's limit."""
        return (self.solver.refine_sweeps > 0 and self.mode == "target" and not self.target_band
                and num_outputs > 1
                and num_features <= MAX_PROJECTED_DIM and not self.output_bounded and not self.sparse
                and self.feasibility is None)


# Where every leaf's bound is its optimum (no search), and for the hard band without L0,
# ``state_chunk="auto"`` explains up to this many states in one piece: XLA on CPU ran the
# same work 4-6x slower inside the chunk loop (measured in docs/performance.md); without a
# search there are no stragglers to bound, and the band's stragglers cost less than the
# loop (docking size, 8,192 states: 4,241 states/s in chunks of 32, 3,834 of 1,024, 6,634
# in one piece); about 35 KB per state at docking size (the band: ~60 KB, 950 MiB for 16,384 states).
UNLOOPED_STATES = 16384


def auto_state_chunk(num_leaves: int, num_features: int) -> int:
    """``state_chunk="auto"``: about 2^20 / (leaves * m^2) states per chunk, a power of two
    in 32..256, so that a chunk's bound pass stays near cache size."""
    return int(np.clip(2 ** np.floor(np.log2(2 ** 20 / (num_leaves * max(num_features, 2) ** 2))), 32, 256))


def auto_leaf_chunk(mode: str, num_outputs: int, sparsity: float, output_bounded: bool) -> int:
    """``leaf_chunk="auto"``: 1 where the bounds are exact or nearly so (target mode, one
    output, no L0, no output bounds: one solve usually ends a state's search), else 2."""
    return 1 if (mode == "target" and num_outputs == 1 and sparsity == 0 and not output_bounded) else 2
