"""Peer counterfactual methods for ``benchmarks/compare.py``, run on the black box itself
(the policy in the explained features), never on the surrogate tree.

* :func:`wachter_counterfactuals`: Wachter, Mittelstadt & Russell (2017) style gradient
  counterfactuals on the policy network, batched over states in one ``jax.jit``. Per
  state it minimises the library's target-mode objective with Wachter's weight λ in place
  of β,

  .. math::

      L_\\lambda(x') = \\sum_j |x'_j - x_j| / \\mathrm{feature\\_scale}_j
                     + \\lambda \\sum_i ((b(x')_i - Y_i) / \\mathrm{output\\_scale}_i)^2,

  ``x'`` kept in ``[lower, upper]``, and raises λ (λ_k = β·growth^k, k = 0 .. rounds−1)
  until the black box's output is within ``tolerance`` output scales of the target in
  every output: the smallest such λ is the state's answer (Wachter's "max over λ"). Each
  round runs ``steps`` Adam steps (optax, cosine-decayed learning rate, state reset per
  round) in feature-scale units z = (x' − x) / feature_scale on the smooth output term,
  the L1 term by its proximal step in Adam's diagonal metric (soft-thresholding by
  η_t / (sqrt(v̂) + ε); ``l1="subgradient"`` adds sign(z) to the gradient instead) and,
  after every step, the projection onto the box (``optax.projections.projection_box``;
  with the separable L1 prox it is the exact prox of L1 plus box) and optionally a
  feasibility projection of the library (e.g. ``UnitCircle``). Rounds start from the
  previous round's point; a state whose output met the tolerance is frozen there.
* :func:`dice_counterfactuals`: DiCE (``dice-ml``, model-agnostic explainers) for a
  single-output regressor with a per-state ``desired_range``, one state at a time.

Both return counterfactuals in the explained features; :func:`target_met` checks them
against the black box the way the library's ``target_met`` does (``|b(x') − Y| <=
tolerance · output_scale`` in every output).
"""

from __future__ import annotations

import contextlib
import functools
import io
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax

# The peer methods' settings in benchmarks/compare.py.
WACHTER_STEPS = 150          # Adam steps per λ round
WACHTER_ROUNDS = 8           # λ = β, β·growth, ..., β·growth^(rounds−1)
WACHTER_GROWTH = 3.0
WACHTER_LEARNING_RATE = 0.02  # in feature scales per step (cosine-decayed to 1% per round)
WACHTER_L1 = "prox"          # or "subgradient"
DICE_METHOD = "random"


def default_scales(tree):
    """The library's default feature_scale (m,) and output_scale (n,) (those of
    ``explain`` when none are given): the tree's, i.e. the data range per feature and the
    range of the leaf models over their boxes within the data per output."""
    return np.asarray(tree.feature_scale, np.float32), np.asarray(tree.output_scale, np.float32)


def target_met(black_box, x_cf, targets, output_scale, tolerance) -> np.ndarray:
    """(B,) bool: finite rows whose black-box output is within ``tolerance`` output scales
    of the target in every output."""
    x_cf = np.asarray(x_cf, np.float32)
    finite = np.all(np.isfinite(x_cf), axis=1)
    y = np.asarray(black_box(jnp.asarray(np.where(finite[:, None], x_cf, 0.0))))
    err = np.abs(y - np.asarray(targets, np.float32)) / np.asarray(output_scale, np.float32)
    return finite & np.all(err <= tolerance, axis=1)


# --------------------------------------------------------------------------- Wachter
@functools.lru_cache(maxsize=16)
def _wachter_program(black_box, steps: int, rounds: int, l1: str, feasibility):
    def run(x, target, f_scale, o_scale, lower, upper, beta, growth, lr, tol, z0):
        z_lo = (lower - x) / f_scale                     # the box in z = (x' - x) / f_scale
        z_hi = (upper - x) / f_scale
        schedule = optax.cosine_decay_schedule(lr, steps, alpha=0.01)
        adam = optax.scale_by_adam()
        eps = 1e-8                                       # scale_by_adam's default

        def err(z):                                      # (B, n) in output scales
            return (black_box(x + f_scale * z) - target) / o_scale

        def smooth(z, lam):                              # summed over states: grads per state
            e = err(z)
            return jnp.sum(lam[:, None] * e * e)

        grad = jax.grad(smooth)

        def project(z):
            z = optax.projections.projection_box(z, z_lo, z_hi)
            if feasibility is not None:
                xp = jax.vmap(feasibility.project)(x + f_scale * z, lower, upper)
                xp = jnp.where(jnp.isfinite(xp), xp, x + f_scale * z)
                z = jnp.clip((xp - x) / f_scale, z_lo, z_hi)
            return z

        def adam_step(z, s, lam, t):
            g = grad(z, lam)
            if l1 == "subgradient":                      # d|z|/dz = sign(z), 0 at 0
                g = g + jnp.sign(z)
            u, s = adam.update(g, s, z)                  # m_hat / (sqrt(v_hat) + eps)
            eta = schedule(t)
            z = z - eta * u
            if l1 == "prox":                             # prox of |z| in Adam's metric
                v_hat = s.nu / (1.0 - 0.999 ** s.count.astype(jnp.float32))
                thresh = eta / (jnp.sqrt(v_hat) + eps)
                z = jnp.sign(z) * jnp.maximum(jnp.abs(z) - thresh, 0.0)
            return project(z), s

        def one_round(carry):
            k, z, done, lam_met, round_met = carry
            lam = jnp.full(x.shape[:1], beta * growth ** k.astype(jnp.float32))

            def step(c, t):
                return adam_step(*c, lam, t), None

            (z_new, _), _ = jax.lax.scan(step, (z, adam.init(z)), jnp.arange(steps))
            z = jnp.where(done[:, None], z, z_new)
            met = jnp.all(jnp.abs(err(z)) <= tol, axis=1)
            new = met & ~done
            lam_met = jnp.where(new, lam, lam_met)
            round_met = jnp.where(new, k, round_met)
            return k + 1, z, done | met, lam_met, round_met

        def more(carry):                                 # stop once every state is done
            return (carry[0] < rounds) & ~jnp.all(carry[2])

        z = project(z0)
        done = jnp.all(jnp.abs(err(z)) <= tol, axis=1)   # already at the target
        init = (jnp.int32(0), z, done, jnp.where(done, 0.0, jnp.nan),
                jnp.where(done, -1, rounds).astype(jnp.int32))
        _, z, done, lam_met, round_met = jax.lax.while_loop(more, one_round, init)
        x_cf = x + f_scale * z
        e = err(z)
        distance = jnp.sum(jnp.abs(z), axis=1)
        return dict(x_cf=x_cf, y_cf=black_box(x_cf), met=done, lam=lam_met,
                    round=round_met, distance=distance,
                    objective=distance + beta * jnp.sum(e * e, axis=1),
                    steps=(jnp.minimum(round_met, rounds - 1) + 1) * steps)

    return jax.jit(run)


def _wachter_program_checked(black_box, steps, rounds, l1, feasibility):
    if l1 not in ("subgradient", "prox"):
        raise ValueError(f"expected l1 'subgradient' or 'prox', got {l1!r}")
    try:
        hash(feasibility)
    except TypeError:
        raise TypeError("feasibility must be hashable (a frozen dataclass like UnitCircle)") from None
    return _wachter_program(black_box, steps, rounds, l1, feasibility)


def wachter_counterfactuals(black_box, states, targets, *, feature_scale, output_scale,
                            lower, upper, beta: float = 1.0, steps: int = WACHTER_STEPS,
                            learning_rate: float = WACHTER_LEARNING_RATE,
                            rounds: int = WACHTER_ROUNDS, growth: float = WACHTER_GROWTH,
                            tolerance: float, l1: str = WACHTER_L1, feasibility=None,
                            init_noise: float = 0.0,
                            seed: int = 0):
    """Wachter-style counterfactuals of ``states`` (B, m) for ``targets`` (B, n) or (n,)
    on ``black_box`` (jit-able (B, m) -> (B, n)), all states in one jitted program.

    Minimises Σ_j |x'_j − x_j| / feature_scale_j + λ Σ_i ((b(x')_i − Y_i) / output_scale_i)²
    over the box [lower, upper] by projected Adam (subgradient of the L1 term), λ raised
    from ``beta`` by ``growth`` for at most ``rounds`` rounds of ``steps`` steps until
    |b(x') − Y| <= ``tolerance`` · output_scale in every output (see the module docstring).
    ``lower``, ``upper``: (m,) or per state (B, m) (an immutable feature: lower = upper = x).
    ``l1``: "prox" (default; soft-thresholding in Adam's diagonal metric after each step,
    which leaves unneeded features exactly unchanged) or "subgradient" (sign(z) added to
    the gradient, as most Wachter implementations do; features then jitter around x and
    nearly all count as changed). ``learning_rate`` is in feature scales per step. ``feasibility``: an optional projection
    of :mod:`lmtcfe_jax.feasibility` (e.g. ``UnitCircle()`` in the pendulum's xy view)
    applied after every step. Starts from x (``init_noise`` > 0: from x plus uniform noise
    of that many feature scales, drawn with ``seed``; deterministic otherwise).

    Returns (x_cf (B, m) np.ndarray, info) with info a dict of np.ndarrays: ``y_cf`` (B, n)
    the black box at x_cf; ``met`` (B,) bool, the tolerance met; ``lam`` (B,) the λ that met
    it (NaN where none did; 0 where x already did); ``round`` (B,) its round (−1: x itself;
    ``rounds``: none); ``steps`` (B,) the Adam steps until then; ``distance`` (B,) the L1
    term; ``objective`` (B,) the library's J at β; and ``seconds``, the wall time of the
    call (compilation included on the first call with these shapes).
    """
    x = jnp.asarray(states, jnp.float32)
    if x.ndim != 2:
        raise ValueError(f"expected states of shape (B, m), got {x.shape}")
    B, m = x.shape
    target = jnp.asarray(targets, jnp.float32)
    n = target.shape[-1]
    target = jnp.broadcast_to(target, (B, n))
    f_scale = jnp.broadcast_to(jnp.asarray(feature_scale, jnp.float32), (m,))
    o_scale = jnp.broadcast_to(jnp.asarray(output_scale, jnp.float32), (n,))
    lo = jnp.broadcast_to(jnp.asarray(lower, jnp.float32), (B, m))
    hi = jnp.broadcast_to(jnp.asarray(upper, jnp.float32), (B, m))
    if not (steps >= 1 and rounds >= 1 and growth >= 1.0 and beta > 0 and learning_rate > 0):
        raise ValueError("expected steps, rounds >= 1, growth >= 1, beta > 0 and learning_rate > 0")
    if init_noise > 0:
        z0 = jax.random.uniform(jax.random.PRNGKey(seed), (B, m), minval=-init_noise, maxval=init_noise)
    else:
        z0 = jnp.zeros((B, m), jnp.float32)
    run = _wachter_program_checked(black_box, int(steps), int(rounds), l1, feasibility)
    start = time.perf_counter()
    out = run(x, target, f_scale, o_scale, lo, hi, jnp.float32(beta), jnp.float32(growth),
              jnp.float32(learning_rate), jnp.float32(tolerance), z0)
    out = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(out))
    out["seconds"] = time.perf_counter() - start
    x_cf = out.pop("x_cf")
    return x_cf, out


# --------------------------------------------------------------------------- DiCE
class _Regressor:
    """A sklearn-like regressor over a DataFrame of the features: ``predict(df) -> (N,)``
    from ``predict_fn`` ((N, m) float32 -> (N,) or (N, 1))."""

    def __init__(self, predict_fn, feature_names):
        self.predict_fn = predict_fn
        self.feature_names = list(feature_names)
        self.calls = 0

    def predict(self, X):
        X = X[self.feature_names].to_numpy(np.float32) if hasattr(X, "to_numpy") else np.asarray(X, np.float32)
        self.calls += 1
        return np.asarray(self.predict_fn(X), np.float64).reshape(len(X))


def dice_counterfactuals(predict_fn, states, desired_ranges, *, feature_names, lower, upper,
                         method: str = DICE_METHOD, train_states=None, seed: int = 0,
                         precision: int = 4, total_cfs: int = 1, outcome_name: str = "y",
                         **dice_kwargs):
    """DiCE counterfactuals of ``states`` (B, m), one state at a time, for a single-output
    regressor: ``predict_fn`` ((N, m) float32 array -> (N,) or (N, 1)), wrapped as a
    sklearn-like regressor over a pandas DataFrame (``dice_ml.Model(backend="sklearn",
    model_type="regressor")``). ``desired_ranges`` (B, 2) or (2,): [low, high] of the output
    per state. ``train_states`` (N, m) (default: ``states``): DiCE's training data, with
    ``predict_fn``'s outputs as the outcome; features are continuous, kept in [lower,
    upper] (``permitted_range``) and rounded by DiCE to ``precision`` decimals. ``method``:
    a model-agnostic DiCE method, "random", "genetic" or "kdtree". ``seed``: state b uses
    seed + b, as DiCE's ``random_seed`` (random) and for NumPy's global generator, which
    DiCE draws from.
    ``dice_kwargs`` go to ``generate_counterfactuals``.

    Returns (x_cf (B, m) float32, NaN rows where DiCE found none; found (B,) bool). With
    ``total_cfs`` > 1 the first of DiCE's counterfactuals is returned."""
    import dice_ml
    import pandas as pd

    states = np.asarray(states, np.float32)
    B, m = states.shape
    names = list(feature_names)
    if len(names) != m:
        raise ValueError(f"expected {m} feature names, got {len(names)}")
    ranges = np.broadcast_to(np.asarray(desired_ranges, np.float64), (B, 2))
    train = states if train_states is None else np.asarray(train_states, np.float32)
    lower, upper = np.broadcast_to(lower, (m,)), np.broadcast_to(upper, (m,))
    df = pd.DataFrame(train.astype(np.float64), columns=names)
    df[outcome_name] = np.asarray(predict_fn(train), np.float64).reshape(len(train))
    data = dice_ml.Data(dataframe=df, continuous_features=names, outcome_name=outcome_name,
                        continuous_features_precision={c: precision for c in names},
                        permitted_range={c: [float(lo), float(hi)]
                                         for c, lo, hi in zip(names, lower, upper)})
    model = dice_ml.Model(model=_Regressor(predict_fn, names), backend="sklearn",
                          model_type="regressor")
    explainer = dice_ml.Dice(data, model, method=method)
    is_random = method == "random"
    x_cf = np.full((B, m), np.nan, np.float32)
    found = np.zeros(B, bool)
    for b in range(B):
        query = pd.DataFrame(states[b:b + 1].astype(np.float64), columns=names)
        np.random.seed(seed + b)      # DiCE draws from NumPy's global generator
        seed_kw = {"random_seed": seed + b} if is_random else {}
        try:
            with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):   # DiCE's prints and tqdm bar
                warnings.simplefilter("ignore")
                res = explainer.generate_counterfactuals(
                    query, total_CFs=total_cfs, desired_range=[float(ranges[b, 0]), float(ranges[b, 1])],
                    verbose=False, **seed_kw, **dice_kwargs)
        except Exception as err:  # raised when no counterfactual was found for the query
            if "No counterfactuals found" not in str(err):
                raise
            continue
        ex = res.cf_examples_list[0]   # the post-hoc sparsified ones where DiCE made them
        cfs = ex.final_cfs_df_sparse if ex.final_cfs_df_sparse is not None else ex.final_cfs_df
        if cfs is not None and len(cfs) > 0:
            x_cf[b] = cfs[names].to_numpy(np.float32)[0]
            found[b] = True
    return x_cf, found


__all__ = ["DICE_METHOD", "WACHTER_GROWTH", "WACHTER_LEARNING_RATE", "WACHTER_ROUNDS",
           "WACHTER_STEPS", "default_scales", "dice_counterfactuals", "target_met",
           "wachter_counterfactuals"]
