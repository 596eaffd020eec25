"""The ``synthetic`` application: a built-in smooth m-input, n-output black box
(:func:`lmtcfe_jax.synthetic.make_function`) and a tree fitted to it with
:func:`lmtcfe_jax.fit_surrogate`, states uniform in [−1, 1]^m. Target mode's default
target is the black box at the first state plus an eighth of the tree's output scale.
Settings: ``configs/synthetic.yaml`` (:data:`SYNTHETIC_DEFAULTS`).
"""

from __future__ import annotations

import jax
import numpy as np

from lmtcfe_jax.apps import settings as s
from lmtcfe_jax.apps.settings import Job

SYNTHETIC_DEFAULTS = {
    **s.SEARCH_DEFAULTS,
    "features": 4, "outputs": 2, "leaves": 128, "fit_rounds": 2, "fit_samples": 20000,
    "states": 4096, "mode": "contrast", "target": None, "num_explanations": 1,
    "candidates": "all", "alpha": 1.0, "beta": 1.0, "sparsity": 0.0, "correction_rounds": 0, "target_rounds": 0,
    "seed": 0, "examples": 3, "out": None,
}


def prepare_synthetic(config: dict, progress=None) -> Job:
    """The synthetic :class:`Job` from its settings (:data:`SYNTHETIC_DEFAULTS`)."""
    from lmtcfe_jax.fit import LinearModelTreeRegressor
    from lmtcfe_jax.sampling import fit_surrogate
    from lmtcfe_jax.synthetic import make_function

    c = s.check_common(config)
    m, n = s.integer("features", c["features"], 1), s.integer("outputs", c["outputs"], 1)
    leaves = s.integer("leaves", c["leaves"], 2)
    target = s.target(c["target"], n)
    black_box = jax.jit(make_function(m, n, c["seed"]))

    def sampler(key, num):
        return jax.random.uniform(key, (num, m), minval=-1.0, maxval=1.0)

    fit_key, state_key = jax.random.split(jax.random.PRNGKey(c["seed"]))
    s.say(progress, f"fitting a {leaves}-leaf linear model tree to the synthetic {m}-input, "
                    f"{n}-output black box")
    tree, report = fit_surrogate(
        black_box, sampler, key=fit_key, rounds=s.integer("fit_rounds", c["fit_rounds"], 0),
        samples_per_round=s.integer("fit_samples", c["fit_samples"], 100),
        estimator=LinearModelTreeRegressor(max_leaves=leaves, min_samples_leaf=20))
    states = np.asarray(sampler(state_key, c["states"]))
    kwargs = s.explain_kwargs(c, black_box)
    if c["mode"] == "target":
        kwargs["target"] = (target if target is not None else
                            np.asarray(black_box(states[:1]))[0] + 0.5 * np.asarray(tree.output_scale) / 4)
    return Job(title=f"synthetic {m}-input, {n}-output black box, {leaves}-leaf tree",
               tree=tree, states=states, black_box=black_box, explain_kwargs=kwargs,
               feature_names=[f"x{j}" for j in range(m)], feature_units=[""] * m,
               output_names=[f"y{j}" for j in range(n)], output_units=[""] * n,
               fidelity=report)


__all__ = ["SYNTHETIC_DEFAULTS", "prepare_synthetic"]
