"""lmtcfe_jax: batched counterfactual explanations of continuous controllers through
linear model trees.

The solver's names are imported here; the subpackages (:mod:`~lmtcfe_jax.envs`,
:mod:`~lmtcfe_jax.policies`, :mod:`~lmtcfe_jax.views`, :mod:`~lmtcfe_jax.apps`,
:mod:`~lmtcfe_jax.feasibility`, ...) are attributes imported on first use
(``lmtcfe_jax.envs.make("pendulum")`` after ``import lmtcfe_jax``), so that importing the
package stays quick and prints nothing.
"""

import importlib as _importlib

from lmtcfe_jax.compilation import COMPILER_OPTIONS
from lmtcfe_jax.explain import Explanation, Status, explain
from lmtcfe_jax.fidelity import FidelityReport
from lmtcfe_jax.fit import LinearModelTreeRegressor
from lmtcfe_jax.sampling import fit_surrogate
from lmtcfe_jax.solve import SolverOptions
from lmtcfe_jax.tree import FlatTree, FlatTreeFormatError

# Subpackages and modules imported on first attribute access (module __getattr__, PEP 562).
_LAZY_SUBMODULES = ("apps", "envs", "feasibility", "policies", "report", "synthetic", "views",
                    "viz")

__all__ = ["COMPILER_OPTIONS", "Explanation", "FlatTree", "FlatTreeFormatError", "SolverOptions", "Status",
           "explain", "FidelityReport", "LinearModelTreeRegressor", "fit_surrogate"]


def __getattr__(name: str):
    if name in _LAZY_SUBMODULES:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_SUBMODULES))
