"""lmtcfe_jax: batched counterfactual explanations of continuous controllers through
linear model trees."""

from lmtcfe_jax.tree import FlatTree, FlatTreeFormatError

__all__ = ["FlatTree", "FlatTreeFormatError"]
