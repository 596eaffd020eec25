"""lmtcfe_jax: batched counterfactual explanations of continuous controllers through
linear model trees."""

from lmtcfe_jax.explain import Explanation, Status, explain
from lmtcfe_jax.solve import SolverOptions
from lmtcfe_jax.tree import FlatTree, FlatTreeFormatError

__all__ = ["Explanation", "FlatTree", "FlatTreeFormatError", "SolverOptions", "Status", "explain"]
