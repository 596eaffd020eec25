"""Figures of explanations (matplotlib, Agg backend; nothing is shown on screen).

``lmtcfe_jax.viz.pendulum.plot_explanations`` draws pendulum states and their
counterfactuals in the style of Fig. 2 of Gjærum et al.: the rod at the state and at
its counterfactual, and the policy's torque at each as a circular arc arrow.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg", force=False)
