"""explain(): counterfactual explanations of many states in one compiled program.

Pipeline, each step a pure function over arrays::

    states ─▶ reference output (black box or tree) ─▶ candidate leaves (ordering)
           ─▶ per-leaf lower bounds, sorted ─▶ solve leaves in chunks until no
              remaining leaf can beat the k-th best (branch and bound, exact)
           ─▶ top-k distinct leaves by J ─▶ black-box verification
           ─▶ (optional) black-box correction rounds, then target rounds on the
              states that miss the target ─▶ Explanation
"""

from __future__ import annotations

import enum
import functools
from typing import Callable, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax.ordering import box_distance, tree_order_key
from lmtcfe_jax.problem import (MAX_PROJECTED_DIM, Constraints, LeafProblem, Weights,
                                feasible_box, leaf_problem, lower_bounds, objective,
                                objective_of_error, refined_lower_bound)
from lmtcfe_jax.solve import SolverOptions, leaf_curvature, output_bounds_met, solve_leaf
from lmtcfe_jax.tree import FlatTree


class Status(enum.IntEnum):
    """Per-state outcome."""

    OK = 0               # at least one explanation
    NO_IMPROVEMENT = 1   # contrast mode: no changed state beats the state itself
    INFEASIBLE = 2       # no candidate leaf satisfies the constraints
    INVALID_INPUT = 3    # the state (or its target, or the black box at it) is not finite


@flax.struct.dataclass
class Explanation:
    """Counterfactual explanations of B states, k per state (best first).

    Slots without an explanation have ``valid`` False, ``leaf`` -1, ``objective`` +inf
    and NaN states and outputs.

    Attributes:
      x_cf: (B, k, m) counterfactual states.
      y_cf_tree: (B, k, n) the tree's output at x_cf.
      y_cf_black_box: (B, k, n) the black box's output at x_cf, or None.
      fidelity_gap: (B, k, n) |y_cf_tree - y_cf_black_box|, or None.
      target_met: (B, k) bool, target mode with a black box: the black box's output at
        x_cf is within ``target_tolerance`` output scales of the target in every output
        (inside the output bounds when those are given), else None.
      leaf: (B, k) int32 leaf of each counterfactual.
      objective: (B, k) J of each counterfactual, with the tree's output at x_cf.
      objective_black_box: (B, k) J with the black box's output at x_cf in place of the
        tree's, or None without a black box.
      valid: (B, k) bool.
      changed: (B, k, m) bool, features that changed.
      status: (B,) int32, a :class:`Status`.
      states: (B, m) the states explained, as given.
      state_leaf: (B,) leaf of each state.
      reference_output: (B, n) y at the states (black box if given, else tree).
      target: (B, n) the target outputs in target mode, else None.
    """

    x_cf: jax.Array
    y_cf_tree: jax.Array
    y_cf_black_box: jax.Array | None
    fidelity_gap: jax.Array | None
    target_met: jax.Array | None
    leaf: jax.Array
    objective: jax.Array
    objective_black_box: jax.Array | None
    valid: jax.Array
    changed: jax.Array
    status: jax.Array
    states: jax.Array
    state_leaf: jax.Array
    reference_output: jax.Array
    target: jax.Array | None


_MODES = ("contrast", "target")
FEASIBILITY_TOLERANCE = 1e-4
# Refined bounds: pairs refined per step, in solve slots (refining one costs about a sixth
# of solving it).
REFINE_SLOTS = 4
TARGET_CHUNK = 32  # states per chunk of the target rounds
TRUST_RADIUS = 0.1  # target_rounds: the first trust region, feature scales each way
_ORDERINGS = ("tree", "box")


def explain(tree: FlatTree, states, *, mode: str = "contrast", target=None,
            black_box: Callable[[jax.Array], jax.Array] | None = None,
            num_explanations: int = 1, candidates: int | str = "all", ordering: str = "tree",
            input_bounds=None, output_bounds=None, immutable=None, feature_scale=None,
            output_scale=None, alpha: float = 1.0, beta: float = 1.0, sparsity: float = 0.0,
            feasibility=None, target_tolerance: float = 0.05, correction_rounds: int = 0,
            target_rounds: int = 0, state_chunk: int | str = "auto", leaf_chunk: int | str = "auto", solver: SolverOptions = SolverOptions(),
            devices: Sequence[jax.Device] | None = None) -> Explanation:
    r"""Counterfactual explanations of a batch of states through a linear model tree.

    Minimises, over the candidate leaves and the points x' of each leaf's box,

    * contrast ("what if"): :math:`J = \sum_j w_j|x'_j-x_j| - \alpha\sum_i v_i(y'_i-y_i)^2
      + \lambda\|x'-x\|_0`, y the reference output at x;
    * target ("why not Y"): :math:`J = \sum_j w_j|x'_j-x_j| + \beta\sum_i v_i(y'_i-Y_i)^2
      + \lambda\|x'-x\|_0`;

    with y' the leaf's linear model at x', :math:`w_j = 1/\text{feature\_scale}_j`,
    :math:`v_i = 1/\text{output\_scale}_i^2`, subject to the input bounds, output bounds
    and immutable features. In contrast mode a counterfactual must change a feature and
    beat the state itself (J below J(x) in its own leaf, 0 without a black box).

    Args:
      tree: the surrogate.
      states: (B, m) states x.
      mode: "contrast" or "target".
      target: (n,) or (B, n) target outputs Y (target mode only).
      black_box: jit-able function (B, m) -> (B, n): gives the reference output y and
        verifies every counterfactual.
      num_explanations: k, the number of distinct leaves' solutions returned per state
        (with ``target_rounds``, points may move to a leaf another one holds).
      candidates: "all" (exact over the tree) or K, the number of leaves taken from
        ``ordering``.
      ordering: "tree" (the paper's tree distance) or "box" (weighted L1 to the box).
      input_bounds: (lower (m,), upper (m,)), default the tree's data bounds. Contrast
        mode needs them finite.
      output_bounds: (lower (n,), upper (n,)) on y', +-inf where open.
      immutable: feature indices or a (m,) bool mask of features that must not change.
      feature_scale, output_scale: (m,), (n,) default the tree's.
      alpha, beta, sparsity: the weights of the output term and of the L0 term.
      feasibility: a projection onto physical constraints between features (e.g.
        :class:`lmtcfe_jax.feasibility.UnitCircle`), applied at every solver step; a
        counterfactual must satisfy it to 1e-4 (its ``residual``).
      target_tolerance: in output scales, for ``target_met``.
      correction_rounds: rounds of black-box correction (needs a ``black_box`` that
        ``jax.jacfwd`` can differentiate). Each round re-solves every counterfactual's leaf
        problem, in the same leaf box, with the black box's linearisation at the
        counterfactual (its output and Jacobian) in place of the leaf's linear model, and
        keeps the new point only where ``objective_black_box`` falls: a Gauss-Newton
        correction of the surrogate's error where it matters. ``objective`` is then no
        longer the tree's optimum; the k explanations are ordered by
        ``objective_black_box``.
      target_rounds: target mode with a black box: rounds, after the correction rounds,
        for the counterfactuals whose black box still misses the target (``target_met``
        False). Each solves the black box's linearisation at x_cf with the target band
        (target +- 0.9 ``target_tolerance`` output scales, or the output bounds) as hard
        bounds, in a trust region around x_cf over the input box (0.1 feature scales each
        way at first, doubled after a round that helps, halved after one that does not),
        so a counterfactual may leave its leaf (``leaf`` is then where it lies, and k
        explanations may share one). Throughout the correction, a point meeting the
        target is kept over one with a lower J; between two that miss, the nearer. Like
        Wachter et al.'s raising of the output weight, this trades J for validity.
        Chunks whose targets are all met skip the round.
      state_chunk: states solved together (memory and straggler control); "auto": about
        2^20 / (leaves * m^2), a power of two in 32..256 (the bounds' work per chunk
        stays near cache size: 256 for the pendulum's tree, 32 for the docking vessel's).
      leaf_chunk: leaf slots per state in a branch-and-bound step (a step solves
        ``state_chunk * leaf_chunk`` leaves, dealt to the states with open leaves);
        "auto": 1 in target mode with one output, no L0 and no output bounds (the bounds
        are exact or nearly so: one solve usually ends a state's search), else 2. Where
        they are exact (also no projection, m <= 12) there is no search: the k best
        leaves by bound are solved.
      solver: :class:`SolverOptions`.
      devices: the devices the batch is split across (``jax.shard_map`` over a 1-D mesh);
        default all local devices, for batches of at least ``state_chunk`` states per
        device. The result equals one device's. Where ``jax.distributed`` is initialised
        (several processes) and ``devices`` is left out, every process passes the same
        whole batch, explains its contiguous share on its local devices, and returns the
        whole Explanation gathered from all processes.

    Returns:
      An :class:`Explanation`. Works inside ``jax.jit`` with these options static and
      ``tree``, ``states``, ``target`` and bounds traced.
    """
    if not isinstance(tree, FlatTree):
        raise TypeError(f"expected tree to be a FlatTree, got {type(tree).__name__}")
    m, n, L = tree.num_features, tree.num_outputs, tree.num_leaves
    if mode not in _MODES:
        raise ValueError(f"unknown mode {mode!r}, expected one of {_MODES}")
    if ordering not in _ORDERINGS:
        raise ValueError(f"unknown ordering {ordering!r}, expected one of {_ORDERINGS}")
    states = _as_float_array("states", states)
    if states.ndim != 2 or states.shape[1] != m:
        raise ValueError(f"expected states of shape (B, {m}), got {states.shape}")
    if states.shape[0] == 0:
        raise ValueError("expected at least one state, got an empty batch")
    B = states.shape[0]
    if candidates == "all":
        num_candidates = L
    elif isinstance(candidates, (int, np.integer)) and not isinstance(candidates, bool) and candidates >= 1:
        num_candidates = min(int(candidates), L)
    else:
        raise ValueError(f"expected candidates to be 'all' or a positive int, got {candidates!r}")
    if not (isinstance(num_explanations, (int, np.integer)) and 1 <= num_explanations <= num_candidates):
        raise ValueError(f"expected num_explanations in 1..{num_candidates} (the candidate leaves), got {num_explanations!r}")
    for name, value in (("alpha", alpha), ("beta", beta), ("sparsity", sparsity),
                        ("target_tolerance", target_tolerance)):
        if not (isinstance(value, (int, float, np.floating)) and np.isfinite(value) and value >= 0):
            raise ValueError(f"expected {name} to be a finite number >= 0, got {value!r}")
    if mode == "target":
        if target is None:
            raise ValueError(f"target mode needs a target of shape ({n},) or ({B}, {n})")
        target = _as_float_array("target", target)
        if target.shape == (n,):
            target = _array_module(target).broadcast_to(target, (B, n))
        if target.shape != (B, n):
            raise ValueError(f"expected target of shape ({n},) or ({B}, {n}), got {target.shape}")
    elif target is not None:
        raise ValueError("target is only used in target mode; pass mode='target'")
    if feasibility is not None and not all(hasattr(feasibility, a) for a in ("project", "residual", "tighten")):
        raise TypeError(f"expected feasibility to have project(), residual() and tighten(), got {type(feasibility).__name__}")
    if black_box is not None and not callable(black_box):
        raise TypeError(f"expected black_box to be a callable (B, m) -> (B, n), got {type(black_box).__name__}")
    if not (isinstance(correction_rounds, (int, np.integer)) and not isinstance(correction_rounds, bool)
            and correction_rounds >= 0):
        raise ValueError(f"expected correction_rounds to be an int >= 0, got {correction_rounds!r}")
    if correction_rounds and black_box is None:
        raise ValueError("correction_rounds corrects the surrogate with the black box: pass black_box")
    if not (isinstance(target_rounds, (int, np.integer)) and not isinstance(target_rounds, bool)
            and target_rounds >= 0):
        raise ValueError(f"expected target_rounds to be an int >= 0, got {target_rounds!r}")
    if target_rounds and (mode != "target" or black_box is None):
        raise ValueError("target_rounds moves counterfactuals to the black box's target: "
                         "pass mode='target' and black_box")

    in_lower, in_upper = _bounds("input_bounds", input_bounds, m, tree.data_lower, tree.data_upper)
    if mode == "contrast" and _is_concrete(in_lower) and not (
            np.all(np.isfinite(in_lower)) and np.all(np.isfinite(in_upper))):
        raise ValueError("contrast mode maximises the output change, so it needs finite input_bounds")
    output_bounded = output_bounds is not None
    out_lower, out_upper = _bounds("output_bounds", output_bounds, n,
                                   np.full(n, -np.inf, np.float32), np.full(n, np.inf, np.float32))
    cons = Constraints(in_lower, in_upper, out_lower, out_upper, _immutable_mask(immutable, m))
    f_scale = _scale("feature_scale", feature_scale, m, tree.feature_scale)
    o_scale = _scale("output_scale", output_scale, n, tree.output_scale)
    if state_chunk == "auto":
        state_chunk = auto_state_chunk(L, m)
    if leaf_chunk == "auto":
        leaf_chunk = 1 if (mode == "target" and n == 1 and sparsity == 0 and output_bounds is None) else 2
    for name, value in (("state_chunk", state_chunk), ("leaf_chunk", leaf_chunk)):
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"expected {name} to be 'auto' or an int >= 1, got {value!r}")
    state_chunk = max(1, min(int(state_chunk), B))
    devices_default = devices is None
    static = dict(
        black_box=black_box, contrast=mode == "contrast", output_bounded=output_bounded,
        sparse=sparsity > 0, feasibility=feasibility, num_explanations=int(num_explanations),
        num_candidates=num_candidates, ordering=ordering, target_tolerance=float(target_tolerance),
        correction_rounds=int(correction_rounds), target_rounds=int(target_rounds), state_chunk=state_chunk, leaf_chunk=int(leaf_chunk), solver=solver)
    args = (tree, states, target, cons, f_scale, o_scale,
            np.float32(-alpha if mode == "contrast" else beta), np.float32(sparsity))
    devices = tuple(jax.local_devices() if devices is None else devices)
    if devices_default and jax.process_count() > 1 and _is_concrete(states):
        return _across_processes(args, static, devices)
    return _on_devices(args, static, devices, devices_default)


def auto_state_chunk(num_leaves: int, num_features: int) -> int:
    """``state_chunk="auto"``: states per chunk sized to the bounds' work (a power of two
    in 32..256; 256 for the pendulum's tree, 32 for the docking vessel's)."""
    return int(np.clip(2 ** np.floor(np.log2(2 ** 20 / (num_leaves * max(num_features, 2) ** 2))), 32, 256))


def _on_devices(args, static, devices, devices_default):
    """_explain of the batch split across ``devices`` (one program per device)."""
    states, target = args[1], args[2]
    B = states.shape[0]
    if len(devices) == 1 or (devices_default and B < len(devices) * static["state_chunk"]):
        return _explain(*args, **static)  # small batches: splitting costs more than it saves
    # Split the batch across the devices; rows are independent, so the result equals one
    # device's. The batch is padded to a multiple of the device count, then cut back.
    pad = -B % len(devices)
    run = _sharded_program(devices, target is not None, **static)
    result = run(args[0], _pad_rows(states, pad), None if target is None else _pad_rows(target, pad),
                 *args[3:])
    return jax.tree_util.tree_map(lambda a: a[:B], result)


def _across_processes(args, static, devices):
    """With jax.distributed initialised: each process explains its contiguous share of the
    batch (which every process passes whole) on its local devices, and the shares are
    gathered, so every process returns the whole Explanation."""
    from jax.experimental import multihost_utils

    states, target = args[1], args[2]
    B, count, index = states.shape[0], jax.process_count(), jax.process_index()
    share = -(-B // count)
    pad = share * count - B

    def mine(a):
        return None if a is None else _pad_rows(a, pad)[index * share:(index + 1) * share]

    local = _on_devices((args[0], mine(states), mine(target)) + args[3:], static, devices, True)
    gathered = multihost_utils.process_allgather(local, tiled=True)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a[:B]), gathered)


@functools.lru_cache(maxsize=32)
def _sharded_program(devices: tuple, has_target: bool, **static):
    """_explain over a 1-D mesh of ``devices``, compiled once per options and devices."""
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    rows, whole = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
    specs = (whole, rows, rows if has_target else None) + (whole,) * 5
    # check_vma off: the solver's loops start from constants that are not per-shard typed.
    return jax.jit(jax.shard_map(functools.partial(_explain, **static), mesh=mesh,
                                 in_specs=specs, out_specs=rows, check_vma=False))


@functools.partial(jax.jit, static_argnames=(
    "black_box", "contrast", "output_bounded", "sparse", "feasibility", "num_explanations", "num_candidates",
    "ordering", "target_tolerance", "correction_rounds", "target_rounds", "state_chunk", "leaf_chunk", "solver"))
def _explain(tree, states, target, cons, feature_scale, output_scale, quadratic, sparsity, *,
             black_box, contrast, output_bounded, sparse, feasibility, num_explanations,
             num_candidates, ordering, target_tolerance, correction_rounds, target_rounds, state_chunk,
             leaf_chunk, solver) -> Explanation:
    B, m = states.shape
    wts = Weights.of_scales(feature_scale, output_scale, quadratic, sparsity)
    finite = jnp.all(jnp.isfinite(states), axis=1)
    # Non-finite rows are solved at the data centre, then reported as invalid.
    x = jnp.where(finite[:, None], states, (tree.data_lower + tree.data_upper) / 2)
    state_leaf = tree.apply(x)
    y_ref = tree.predict(x) if black_box is None else _call_black_box(black_box, x, tree.num_outputs)
    r = y_ref if contrast else target
    finite = finite & jnp.all(jnp.isfinite(y_ref), axis=1) & jnp.all(jnp.isfinite(r), axis=1)
    r = jnp.where(finite[:, None], r, 0.0)
    curvature = leaf_curvature(tree.coef, wts.output)

    # J(x) in its own leaf: a contrast counterfactual must beat it.
    self_e = tree.predict_leaf(x, state_leaf) - r
    j_self = jnp.where(contrast, quadratic * jnp.sum(wts.output * self_e * self_e, axis=1), jnp.inf)

    solve_chunk = functools.partial(
        _solve_chunk, tree, cons=cons, wts=wts, curvature=curvature,
        num_explanations=num_explanations, num_candidates=num_candidates, ordering=ordering,
        leaf_chunk=leaf_chunk, solver=solver,
        contrast=contrast, output_bounded=output_bounded, sparse=sparse, feasibility=feasibility)
    x_cf, leaf, obj, any_feasible = _map_chunks(solve_chunk, (x, r, state_leaf, j_self), state_chunk)

    valid = jnp.isfinite(obj) & finite[:, None]
    status = jnp.where(~finite, Status.INVALID_INPUT,
                       jnp.where(valid[:, 0], Status.OK,
                                 jnp.where(any_feasible & contrast, Status.NO_IMPROVEMENT,
                                           Status.INFEASIBLE))).astype(jnp.int32)
    y_cf_bb = gap = met = j_bb = None
    if black_box is not None:
        y_cf_bb = _black_box_at(black_box, x_cf, valid, x, tree.num_outputs)
    correct = functools.partial(
        _correct_chunk, tree, black_box=black_box, by_target=target_rounds > 0, cons=cons, wts=wts,
        solver=solver, contrast=contrast, output_bounded=output_bounded, sparse=sparse,
        feasibility=feasibility, output_scale=output_scale, target_tolerance=target_tolerance)
    if correction_rounds:
        x_cf, leaf, valid, y_cf_bb = _map_chunks(functools.partial(correct, rounds=correction_rounds, target_rounds=0),
                                                 (x, r, x_cf, leaf, valid, y_cf_bb), state_chunk)
    if target_rounds:
        # Only the states with no explanation meeting the target, gathered into small
        # chunks (a round is skipped in a chunk once all its targets are met).
        met = _target_miss(y_cf_bb, target, cons, output_bounded, output_scale, target_tolerance) == 0
        missed = jnp.any(valid, axis=1) & ~jnp.any(valid & met, axis=1)
        x_cf, leaf, valid, y_cf_bb = _map_selected_chunks(
            functools.partial(correct, rounds=0, target_rounds=target_rounds),
            (x, r), (x_cf, leaf, valid, y_cf_bb), missed, TARGET_CHUNK)
    nan = jnp.float32(jnp.nan)
    x_cf = jnp.where(valid[..., None], x_cf, nan)
    leaf = jnp.where(valid, leaf, -1)
    y_cf_tree = jnp.where(valid[..., None], tree.predict_leaf(x_cf, jnp.maximum(leaf, 0)), nan)
    if correction_rounds or target_rounds:  # the points moved: J under the tree where they are now
        obj = objective_of_error(x_cf - x[:, None, :], y_cf_tree - r[:, None, :], wts)
    obj = jnp.where(valid, obj, jnp.inf)
    changed = valid[..., None] & (jnp.abs(x_cf - states[:, None, :]) > wts.change_tol)
    if black_box is not None:
        y_cf_bb = jnp.where(valid[..., None], y_cf_bb, nan)
        j_bb = jnp.where(valid, objective_of_error(x_cf - x[:, None, :], y_cf_bb - r[:, None, :], wts), jnp.inf)
        gap = jnp.abs(y_cf_tree - y_cf_bb)
        if not contrast:
            met = valid & (_target_miss(y_cf_bb, target, cons, output_bounded, output_scale, target_tolerance) == 0)
    return Explanation(
        x_cf=x_cf, y_cf_tree=y_cf_tree, y_cf_black_box=y_cf_bb, fidelity_gap=gap,
        target_met=met, leaf=leaf.astype(jnp.int32), objective=obj, objective_black_box=j_bb, valid=valid,
        changed=changed, status=status, states=states, state_leaf=state_leaf, reference_output=y_ref,
        target=None if contrast else target)


def _candidate_leaves(tree, x, state_leaf, cons, wts, num_candidates, ordering):
    """(B, K) leaves to search per state, nearest first by the chosen ordering."""
    L = tree.num_leaves
    if num_candidates == L:
        return jnp.broadcast_to(jnp.arange(L, dtype=jnp.int32), (x.shape[0], L))
    if ordering == "tree":
        key = jnp.where(tree.leaf_mask[None, :], tree_order_key(tree, state_leaf),
                        jnp.iinfo(jnp.int32).max)
    else:
        boxes = jax.vmap(lambda l, xi: feasible_box(tree, l, xi, cons), (0, None))
        lower, upper, ok = jax.vmap(lambda xi: boxes(jnp.arange(L), xi))(x)
        key = jnp.where(ok, box_distance(x, lower, upper, wts.feature), jnp.inf)
    # top_k keeps the lower index first among equal keys.
    _, idx = jax.lax.top_k(-key.astype(jnp.float32), num_candidates)
    return idx.astype(jnp.int32)


def _solve_chunk(tree, x, r, state_leaf, j_self, *, cons, wts, curvature, num_explanations,
                 num_candidates, ordering, leaf_chunk, solver, contrast, output_bounded, sparse,
                 feasibility):
    """Branch and bound over the candidate leaves of S states at once. A state's leaf is
    open while unsolved with a lower bound on J below the state's k-th best J. Each step
    solves S * ``leaf_chunk`` open (state, leaf) pairs, each state's in order of bound,
    dealt round-robin over the states with open leaves (up to 4 * ``leaf_chunk`` each), so
    a state with many open leaves takes the slots others no longer need. In target mode with
    several outputs (:func:`refined_bounds`) a state's leaves beyond its ``leaf_chunk``
    lowest bounds are solved only once their bound is refined (dealt the same way,
    REFINE_SLOTS times as many per step) and still open: docking, 7.3 leaves solved per
    state before, 3.0 after. The result equals
    solving every candidate. x: (S, m), r: (S, n), state_leaf, j_self: (S,).
    Returns x_cf (S, k, m), leaf (S, k), J (S, k), any leaf feasible (S,)."""
    S, m = x.shape
    cand = _candidate_leaves(tree, x, state_leaf, cons, wts, num_candidates, ordering)  # (S, K)
    K = cand.shape[1]
    k = num_explanations
    slots = S * min(leaf_chunk, K)
    depth = min(K, 4 * leaf_chunk)    # the most leaves one state takes in a step
    boxes = jax.vmap(jax.vmap(feasible_box, (None, 0, None, None)), (None, 0, 0, None))
    lower, upper, feasible = boxes(tree, cand, x, cons)                   # (S, K, m), (S, K)
    if feasibility is not None:
        lower, upper = feasibility.tighten(lower, upper)
        feasible = feasible & jnp.all(lower <= upper, axis=-1)
    if K == tree.num_leaves:  # all leaves, in order: no per-state copies
        coef, intercept = tree.coef, tree.intercept
    else:
        coef, intercept = tree.coef[cand], tree.intercept[cand]
    bound = lower_bounds(x, r, lower, upper, coef, intercept, feasible, cons, wts, contrast)
    # In contrast mode nothing at or above J(x) counts.
    ceiling = jnp.where(contrast, j_self, jnp.inf)
    problem = jax.vmap(leaf_problem, (None, 0, 0, 0, None))
    solve_one = functools.partial(solve_leaf, opts=solver, contrast=contrast,
                                  output_bounded=output_bounded, sparse=sparse, feasibility=feasibility)
    solve = jax.vmap(solve_one, (0, None, 0))
    objectives = jax.vmap(objective, (0, 0, None))
    if exact_bounds(contrast, r.shape[1], m, output_bounded, sparse, feasibility):
        # Each bound is its leaf's optimum (shrunk by 1e-6): no search, solve the k best.
        position = _lowest(bound) if k == 1 else jax.lax.top_k(-bound, k)[1]   # (S, k)
        owner, position = jnp.repeat(jnp.arange(S), k), position.reshape(-1)
        leaves = cand[owner, position]
        sub = problem(tree, leaves, x[owner], r[owner], cons)
        x_new = solve(sub, wts, curvature[leaves])
        j = objectives(sub, x_new, wts)
        ok = sub.feasible & jnp.isfinite(bound[owner, position]) & _usable(sub, x_new, x[owner], wts, contrast, None)
        neg, top = jax.lax.top_k(-jnp.where(ok, j, jnp.inf).reshape(S, k), k)
        best_x = jnp.take_along_axis(x_new.reshape(S, k, m), top[..., None], axis=1)
        return (best_x, jnp.take_along_axis(leaves.reshape(S, k), top, axis=1), -neg,
                jnp.isfinite(jnp.min(bound, axis=1)))
    state_ids = jnp.arange(S)
    never = jnp.iinfo(jnp.int32).max

    def threshold(best_j):
        return jnp.minimum(best_j[:, k - 1], ceiling)

    def deal(eligible, best_j, count, per_state):
        """Up to ``count`` open pairs among ``eligible`` (S, K) bounds (+inf: not eligible),
        each state's in order of bound, dealt round-robin: every state's first open leaf,
        then every state's second, ... (at most ``per_state`` each). The (owner, position)
        pairs are distinct, picked or not. Returns picked, owner, offset (its rank among the
        state's), position (its column in cand)."""
        neg_bound, nearest = jax.lax.top_k(-eligible, per_state)          # (S, per_state), by bound
        open_count = jnp.sum(-neg_bound < threshold(best_j)[:, None], axis=1)
        offsets = jnp.arange(per_state)
        key = jnp.where(offsets[None, :] < open_count[:, None], offsets[None, :] * S + state_ids[:, None], never)
        neg_key, flat = jax.lax.top_k(-key.reshape(-1), count)
        owner, offset = flat // per_state, flat % per_state
        return neg_key > -never, owner, offset, nearest[owner, offset]

    def solve_step(remaining, best_j, best_x, best_leaf, eligible):
        picked, owner, offset, position = deal(eligible, best_j, slots, depth)
        leaves = cand[owner, position]
        sub = _tightened(problem(tree, leaves, x[owner], r[owner], cons), feasibility)
        x_new = solve(sub, wts, curvature[leaves])
        usable = _usable(sub, x_new, x[owner], wts, contrast, feasibility)
        x_new = jnp.where(usable[:, None], x_new, sub.x)
        j = objectives(sub, x_new, wts)
        ok = picked & sub.feasible & jnp.isfinite(remaining[owner, position]) & usable & (j < ceiling[owner])
        j = jnp.where(ok, j, jnp.inf)
        # Each state's new solutions, merged with its k best.
        new_j = jnp.full((S, depth), jnp.inf).at[owner, offset].min(j)
        new_x = jnp.zeros((S, depth, m), x.dtype).at[owner, offset].set(x_new)
        new_leaf = jnp.full((S, depth), -1, jnp.int32).at[owner, offset].set(leaves)
        neg, top = jax.lax.top_k(-jnp.concatenate([best_j, new_j], axis=1), k)
        best_x = jnp.take_along_axis(jnp.concatenate([best_x, new_x], axis=1), top[..., None], axis=1)
        best_leaf = jnp.take_along_axis(jnp.concatenate([best_leaf, new_leaf], axis=1), top, axis=1)
        # Unpicked pairs keep their bound.
        remaining = remaining.at[owner, position].set(jnp.where(picked, jnp.inf, remaining[owner, position]))
        return remaining, -neg, best_x, best_leaf

    def is_open(bounds, best_j):
        return jnp.any(bounds < threshold(best_j)[:, None])

    init = (bound, jnp.full((S, k), jnp.inf), jnp.zeros((S, k, m), x.dtype), jnp.full((S, k), -1, jnp.int32))
    if not refined_bounds(solver, contrast, r.shape[1], m, output_bounded, sparse, feasibility):
        _, best_j, best_x, best_leaf = jax.lax.while_loop(
            lambda carry: is_open(carry[0], carry[1]), lambda carry: solve_step(*carry, carry[0]), init)
        return best_x, best_leaf, best_j, jnp.isfinite(jnp.min(bound, axis=1))

    # Each step solves open leaves whose bound is refined (to begin with, each state's
    # leaf_chunk lowest bounds: those are solved first whatever their refined bound), then
    # refines up to REFINE_SLOTS times the solve slots of the open leaves not yet refined.
    refine_bound = jax.vmap(refined_lower_bound, (0, None, None))
    refine_depth = min(K, REFINE_SLOTS * depth)

    def refine_step(remaining, unrefined, best_j, waiting):
        picked, owner, _, position = deal(waiting, best_j, min(REFINE_SLOTS * slots, S * refine_depth), refine_depth)
        sub = problem(tree, cand[owner, position], x[owner], r[owner], cons)
        old = remaining[owner, position]
        tighter = jnp.where(picked, jnp.maximum(old, refine_bound(sub, wts, solver.refine_sweeps)), old)
        return (remaining.at[owner, position].set(tighter),
                unrefined.at[owner, position].set(unrefined[owner, position] & ~picked))

    def body(carry):
        remaining, unrefined, best_j, best_x, best_leaf = carry
        ready = jnp.where(unrefined, jnp.inf, remaining)
        remaining, best_j, best_x, best_leaf = jax.lax.cond(
            is_open(ready, best_j), solve_step, lambda *a: a[:4], remaining, best_j, best_x, best_leaf, ready)
        waiting = jnp.where(unrefined, remaining, jnp.inf)
        remaining, unrefined = jax.lax.cond(is_open(waiting, best_j), refine_step, lambda a, b, *_: (a, b),
                                            remaining, unrefined, best_j, waiting)
        return remaining, unrefined, best_j, best_x, best_leaf

    _, first = jax.lax.top_k(-bound, min(leaf_chunk, K))
    unrefined = jnp.ones_like(feasible).at[state_ids[:, None], first].set(False)
    _, _, best_j, best_x, best_leaf = jax.lax.while_loop(
        lambda carry: is_open(carry[0], carry[2]), body, (init[0], unrefined) + init[1:])
    return best_x, best_leaf, best_j, jnp.isfinite(jnp.min(bound, axis=1))


def _lowest(bound: jax.Array) -> jax.Array:
    """Column of each row's lowest value, the first among equals (top_k's choice): (S, K)
    -> (S, 1). As a min and a masked index min: XLA's top_k, and its argmin (a two-operand
    reduction), were slower (pendulum explain: 10% with top_k)."""
    columns = jnp.arange(bound.shape[1])
    first = jnp.min(jnp.where(bound == jnp.min(bound, axis=1, keepdims=True), columns, bound.shape[1] - 1), axis=1)
    return first[:, None]


def refined_bounds(solver, contrast, n, m, output_bounded, sparse, feasibility) -> bool:
    """Whether the branch and bound refines open leaves' bounds with
    :func:`lmtcfe_jax.problem.refined_lower_bound` before solving them: target mode with
    several outputs, no output bounds, L0 or feasibility projection, m up to the projection
    bound's limit."""
    return (solver.refine_sweeps > 0 and not contrast and n > 1 and m <= MAX_PROJECTED_DIM
            and not output_bounded and not sparse and feasibility is None)


def exact_bounds(contrast, n, m, output_bounded, sparse, feasibility) -> bool:
    """Whether :func:`lower_bounds` gives each leaf's optimum itself (target mode, one
    output, no L0, output bounds or feasibility projection): then one solve per
    explanation, no branch and bound."""
    return (not contrast and n == 1 and m <= MAX_PROJECTED_DIM and not output_bounded and not sparse
            and feasibility is None)


def _tightened(sub: LeafProblem, feasibility) -> LeafProblem:
    """Leaf problems with their boxes tightened to the feasibility set's bounding box."""
    if feasibility is None:
        return sub
    lower, upper = feasibility.tighten(sub.lower, sub.upper)
    return sub._replace(lower=lower, upper=upper,
                        feasible=sub.feasible & jnp.all(lower <= upper, axis=-1))


def _usable(sub: LeafProblem, x_new, x, wts, contrast, feasibility):
    """Solver points x_new (..., m) of the states x (..., m) that meet the output bounds and
    the feasibility projection and, in contrast mode, change a feature: (...) bool."""
    e = sub.e0 + jnp.einsum("...nm,...m->...n", sub.coef, x_new - sub.x)
    met = output_bounds_met
    for _ in range(x_new.ndim - 1):
        met = jax.vmap(met, (0, None, 0))
    ok = met(sub, wts, e) & jnp.all(jnp.isfinite(x_new), axis=-1)
    if feasibility is not None:
        ok = ok & (feasibility.residual(x_new) <= FEASIBILITY_TOLERANCE)
    if contrast:
        ok = ok & jnp.any(jnp.abs(x_new - x) > wts.change_tol, axis=-1)
    return ok


def _target_miss(y, target, cons, output_bounded, output_scale, target_tolerance):
    """Target mode: how far outputs y (B, k, n) miss, in output scales (0 where met): the
    output bounds (with 1e-5 output scales of slack) when those are given, else
    ``target_tolerance`` output scales around the target (B, n): (B, k)."""
    if output_bounded:
        slack = 1e-5 * output_scale
        outside = jnp.maximum(cons.output_lower - slack - y, y - cons.output_upper - slack)
    else:
        outside = jnp.abs(y - target[:, None, :]) - target_tolerance * output_scale
    return jnp.max(jnp.maximum(outside, 0.0) / output_scale, axis=-1)


def _correct_chunk(tree, x, r, x_cf, leaf, valid, y_bb, *, black_box, rounds, target_rounds, by_target, cons,
                   wts, solver, contrast, output_bounded, sparse, feasibility, output_scale, target_tolerance):
    """Black-box correction of S states' k counterfactuals: ``rounds`` Gauss-Newton rounds
    in the leaf box (``correction_rounds``), then ``target_rounds`` trust-region rounds on
    those that miss the target, from the counterfactuals and from the state (see
    ``target_rounds``). x: (S, m), r: (S, n), x_cf: (S, k, m), leaf, valid: (S, k), y_bb:
    (S, k, n) the black box at x_cf. Returns x_cf, leaf, valid, y_bb, best first by the
    black-box objective (with ``by_target``, those meeting the target first)."""
    S, k, m = x_cf.shape
    n = r.shape[1]
    per_slot = jax.vmap(leaf_problem, (None, 0, None, None, None))
    sub = _tightened(jax.vmap(per_slot, (None, 0, 0, 0, None))(tree, jnp.maximum(leaf, 0), x, r, cons),
                     feasibility)
    jacobian = jax.vmap(jax.jacfwd(lambda z: _call_black_box(black_box, z[None], n)[0]))
    band = 0.9 * target_tolerance * output_scale   # a margin for the linearisation's error
    lo_in = jnp.where(cons.immutable, x, cons.input_lower)[:, None, :]
    hi_in = jnp.where(cons.immutable, x, cons.input_upper)[:, None, :]

    def black_box_objective(z, y, valid):
        return jnp.where(valid, objective_of_error(z - x[:, None, :], y - r[:, None, :], wts), jnp.inf)

    def miss(y):  # in target mode r is the target
        if not by_target:
            return jnp.zeros(y.shape[:2])
        return _target_miss(y, r, cons, output_bounded, output_scale, target_tolerance)

    def linearised(sub, x_cf, y_bb, valid):  # the slots' problems with the black box's linearisation
        slots = x_cf.shape[1]
        slope = jacobian(jnp.where(valid[..., None], x_cf, x[:, None, :]).reshape(S * slots, m))
        slope = slope.reshape(S, slots, n, m)
        e0 = y_bb - r[:, None, :] - jnp.einsum("sknm,skm->skn", slope, x_cf - x[:, None, :])
        curvature = leaf_curvature(slope.reshape(S * slots, n, m), wts.output).reshape(S, slots)
        return sub._replace(coef=slope, e0=e0), curvature

    def step(carry, sub, valid, problem, curvature, bounded, move):
        """Solve, then keep the new point where it misses the target by less or, missing it
        by as much, has a lower black-box J (and where ``move``)."""
        x_cf, y_bb, j_bb = carry
        solve_one = functools.partial(solve_leaf, opts=solver, contrast=contrast,
                                      output_bounded=bounded, sparse=sparse, feasibility=feasibility)
        x_new = jax.vmap(jax.vmap(solve_one, (0, None, 0)), (0, None, 0))(problem, wts, curvature)
        # A point short of an unreachable band still counts where it misses by less.
        usable = move & valid & _usable(problem._replace(e_lower=sub.e_lower, e_upper=sub.e_upper), x_new,
                                        x[:, None, :], wts, contrast, feasibility)
        x_new = jnp.where(usable[..., None], x_new, x_cf)
        y_new = _black_box_at(black_box, x_new, valid, x, n)
        j_new = jnp.where(usable, black_box_objective(x_new, y_new, valid), jnp.inf)
        miss_new, miss_old = miss(y_new), miss(y_bb)
        better = usable & ((miss_new < miss_old) | ((miss_new == miss_old) & (j_new < j_bb)))
        return (jnp.where(better[..., None], x_new, x_cf), jnp.where(better[..., None], y_new, y_bb),
                jnp.where(better, j_new, j_bb)), better

    def correction_round(carry, _):
        problem, curvature = linearised(sub, *carry[:2], valid)
        return step(carry, sub, valid, problem, curvature, output_bounded, True)[0], None

    carry = (x_cf, y_bb, black_box_objective(x_cf, y_bb, valid))
    carry, _ = jax.lax.scan(correction_round, carry, None, length=rounds)
    if target_rounds:
        # One more track per state, from the state itself: a counterfactual may sit where
        # the black box cannot reach the target nearby, and the state is the other start.
        first = valid[:, :1]
        y_x = _black_box_at(black_box, x[:, None, :], first, x, n)
        carry = (jnp.concatenate([carry[0], x[:, None, :]], axis=1), jnp.concatenate([carry[1], y_x], axis=1),
                 jnp.concatenate([carry[2], black_box_objective(x[:, None, :], y_x, first)], axis=1))
        sub_all = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, a[:, :1]], axis=1), sub)
        valid_all = jnp.concatenate([valid, first], axis=1)
        leaf = jnp.concatenate([leaf, leaf[:, :1]], axis=1)

        def target_round(state, _):
            # The band as output bounds (unless output bounds are given), and a trust
            # region around each point over the whole input box in place of the leaf box.
            # Skipped where every state has a point that meets its target.
            carry, radius = state
            missed = miss(carry[1]) > 0
            missed = missed & jnp.all(missed[:, :k], axis=1, keepdims=True)  # nothing met yet

            def run(_):
                problem, curvature = linearised(sub_all, *carry[:2], valid_all)
                reach = radius[..., None] / wts.feature
                e_lower, e_upper = (problem.e_lower, problem.e_upper) if output_bounded else (
                    jnp.maximum(problem.e_lower, -band), jnp.minimum(problem.e_upper, band))
                problem = _tightened(problem._replace(lower=jnp.clip(carry[0] - reach, lo_in, hi_in),
                                                      upper=jnp.clip(carry[0] + reach, lo_in, hi_in),
                                                      e_lower=e_lower, e_upper=e_upper), feasibility)
                new, better = step(carry, sub_all, valid_all, problem, curvature, True, missed)
                return new, jnp.where(missed, jnp.where(better, 2.0 * radius, 0.5 * radius), radius)

            return jax.lax.cond(jnp.any(missed & valid_all), run, lambda _: state, None), None

        (carry, _), _ = jax.lax.scan(target_round, (carry, jnp.full((S, k + 1), TRUST_RADIUS)), None,
                                     length=target_rounds)
        valid = valid_all
        # Points may have left their leaf.
        leaf = jnp.where(valid, tree.apply(carry[0].reshape(-1, m)).reshape(S, k + 1), leaf)
    x_cf, y_bb, j_bb = carry
    order = jnp.lexsort((j_bb, jnp.where(valid, miss(y_bb), jnp.inf)), axis=1)[:, :k]
    pick = lambda a: jnp.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)
    return pick(x_cf), pick(leaf), pick(valid), pick(y_bb)


def _black_box_at(black_box, x_cf, use, x, n):
    """The black box at x_cf (B, k, m) where ``use`` (B, k), at the state x (B, m) elsewhere
    (so it never sees a placeholder): (B, k, n)."""
    B, k, m = x_cf.shape
    safe = jnp.where(use[..., None], x_cf, x[:, None, :]).reshape(B * k, m)
    return _call_black_box(black_box, safe, n).reshape(B, k, n)


def _pad_rows(a, pad):
    return jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0) if pad else a


def _map_chunks(fn, args, chunk):
    """fn over the leading axis in chunks of ``chunk`` rows (padded), sequentially."""
    B = args[0].shape[0]
    num = -(-B // chunk)
    pad = num * chunk - B
    padded = [_pad_rows(a, pad).reshape((num, chunk) + a.shape[1:]) for a in args]
    out = jax.lax.map(lambda xs: fn(*xs), tuple(padded))
    return jax.tree_util.tree_map(lambda a: a.reshape((num * chunk,) + a.shape[2:])[:B], out)


def _map_selected_chunks(fn, inputs, outputs, selected, chunk):
    """fn(*inputs, *outputs) -> outputs on the rows where ``selected`` (B,), gathered into
    chunks of ``chunk`` rows so the work follows how many are selected; the other rows
    keep ``outputs``."""
    B = selected.shape[0]
    order = jnp.argsort(~selected, stable=True)                     # the selected rows first
    num = -(-B // chunk)
    pad = num * chunk - B
    gather = lambda a: _pad_rows(a[order], pad).reshape((num, chunk) + a.shape[1:])
    ins, outs = [gather(a) for a in inputs], [gather(a) for a in outputs]
    count = -(-jnp.sum(selected) // chunk)

    def body(state):
        i, outs = state
        take = lambda a: jax.lax.dynamic_index_in_dim(a, i, keepdims=False)
        new = fn(*[take(a) for a in ins], *[take(a) for a in outs])
        return i + 1, [jax.lax.dynamic_update_index_in_dim(a, b, i, 0) for a, b in zip(outs, new)]

    _, outs = jax.lax.while_loop(lambda state: state[0] < count, body, (jnp.int32(0), outs))
    back = jnp.argsort(order)
    return tuple(a.reshape((num * chunk,) + a.shape[2:])[:B][back] for a in outs)


def _call_black_box(black_box, x, n):
    y = jnp.asarray(black_box(x), jnp.float32)
    if y.ndim == 1 and n == 1:
        y = y[:, None]
    if y.shape != (x.shape[0], n):
        raise ValueError(f"expected black_box to map ({x.shape[0]}, {x.shape[1]}) states to "
                         f"({x.shape[0]}, {n}) outputs, got {y.shape}")
    return y


def _is_concrete(a) -> bool:
    return not isinstance(a, jax.core.Tracer)


def _as_float_array(name, a):
    if isinstance(a, jax.core.Tracer):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise TypeError(f"expected {name} to be a float array, got dtype {a.dtype}")
        return a.astype(jnp.float32)
    arr = np.asarray(a)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"expected {name} to be a numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float32, copy=False)


def _array_module(a):
    """jax.numpy for traced arrays, NumPy for concrete ones: explain() prepares concrete
    inputs on the host, where each small jax.numpy call would cost a dispatch."""
    return jnp if isinstance(a, jax.core.Tracer) else np


def _bounds(name, bounds, size, default_lower, default_upper):
    if bounds is None:
        return default_lower, default_upper  # the tree's, float32
    if not (isinstance(bounds, (tuple, list)) and len(bounds) == 2):
        raise ValueError(f"expected {name} as a pair (lower ({size},), upper ({size},))")
    lower, upper = (_as_float_array(name, b) for b in bounds)
    if lower.shape == ():
        lower = _array_module(lower).full(size, lower)
    if upper.shape == ():
        upper = _array_module(upper).full(size, upper)
    if lower.shape != (size,) or upper.shape != (size,):
        raise ValueError(f"expected {name} lower and upper of shape ({size},), got {lower.shape} and {upper.shape}")
    if _is_concrete(lower) and _is_concrete(upper):
        lo, hi = np.asarray(lower), np.asarray(upper)
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError(f"{name} contain NaN")
        if np.any(lo > hi):
            raise ValueError(f"{name}: lower exceeds upper at index {np.flatnonzero(lo > hi).tolist()}")
    return lower, upper


def _scale(name, scale, size, default):
    if scale is None:
        return default
    scale = _as_float_array(name, scale)
    if scale.shape != (size,):
        raise ValueError(f"expected {name} of shape ({size},), got {scale.shape}")
    if _is_concrete(scale) and not np.all(np.isfinite(scale) & (np.asarray(scale) > 0)):
        raise ValueError(f"expected {name} to be positive and finite, got {np.asarray(scale)}")
    return scale


def _immutable_mask(immutable, m) -> np.ndarray:
    if immutable is None:
        return np.zeros(m, bool)
    arr = np.asarray(immutable)
    if arr.dtype == bool:
        if arr.shape != (m,):
            raise ValueError(f"expected an immutable mask of shape ({m},), got {arr.shape}")
        return arr
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer) or np.any((arr < 0) | (arr >= m)):
        raise ValueError(f"expected immutable feature indices in 0..{m - 1} or a ({m},) bool mask, got {immutable!r}")
    mask = np.zeros(m, bool)
    mask[arr] = True
    return mask
