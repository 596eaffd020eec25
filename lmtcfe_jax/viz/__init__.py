"""Figures of explanations (matplotlib ``Figure`` objects built without pyplot, so no GUI
backend is touched and the user's backend is left alone; PNGs are rendered with Agg).

``lmtcfe_jax.viz.pendulum.plot_explanations`` draws pendulum states and their
counterfactuals in the style of Fig. 2 of Gjærum et al.: the rod at the state and at
its counterfactual, and the policy's torque at each as a circular arc arrow.
"""

from __future__ import annotations
