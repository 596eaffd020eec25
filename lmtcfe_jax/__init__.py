"""lmtcfe_jax: batched counterfactual explanations of continuous controllers through
linear model trees."""

from lmtcfe_jax.explain import Explanation, Status, explain
from lmtcfe_jax.fidelity import FidelityReport
from lmtcfe_jax.fit import LinearModelTreeRegressor
from lmtcfe_jax.sampling import fit_surrogate
from lmtcfe_jax.solve import SolverOptions
from lmtcfe_jax.tree import FlatTree, FlatTreeFormatError

__all__ = ["Explanation", "FlatTree", "FlatTreeFormatError", "SolverOptions", "Status", "explain",
           "FidelityReport", "LinearModelTreeRegressor", "fit_surrogate"]
