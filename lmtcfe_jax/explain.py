"""explain(): counterfactual explanations of many states in one compiled program.

Pipeline, each step a pure function over arrays, in the module named::

    arguments ─▶ checked inputs and static ExplainOptions (validation, options)
    states ─▶ reference output (black box or tree) ─▶ per chunk of states (batching):
           candidate leaves, per-leaf lower bounds, exact leaf solves until no leaf
           left can beat the k-th best (branch_and_bound)
           ─▶ black-box verification, correction rounds, target rounds (correction)
           ─▶ Explanation
    the batch split across devices and processes (sharding)
"""

from __future__ import annotations

import enum
import functools
from typing import Callable, Sequence

import flax.struct
import jax
import jax.numpy as jnp

from lmtcfe_jax.batching import MIN_ROWS, map_chunks, pad_rows
from lmtcfe_jax import native
from lmtcfe_jax.branch_and_bound import branch_and_bound
from lmtcfe_jax.compilation import jit
from lmtcfe_jax.correction import CORRECTION_CHUNK, TARGET_CHUNK, black_box_at, call_black_box, confirm, correct, requirement_miss
from lmtcfe_jax.options import ExplainOptions
from lmtcfe_jax.minimal_change import change_margin
from lmtcfe_jax.problem import Weights, in_support, objective_of_error, within_support
from lmtcfe_jax.sharding import across_processes, on_devices
from lmtcfe_jax.solve import SolverOptions, leaf_curvature
from lmtcfe_jax.tree import FlatTree
from lmtcfe_jax.validation import checked_devices, checked_inputs, is_concrete, rows_in_range, valid_problem


class Status(enum.IntEnum):
    """Per-state outcome."""

    OK = 0               # at least one explanation
    NO_IMPROVEMENT = 1   # contrast mode: no changed state beats the state itself
    INFEASIBLE = 2       # no candidate leaf satisfies the constraints
    INVALID_INPUT = 3    # the state (or its target, or the black box at it) is not finite,
                         # or (under jax.jit) a scale or bound is invalid
    UNREACHABLE = 4      # change mode: no candidate leaf can give the asked change
    OUT_OF_RANGE = 5     # the state's problem overflows float32: J would exceed 1e30 with
                         # its state, target or black-box output (validation.FLOAT32_SAFE)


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
      in_support: (B, k) bool, x_cf lies in its leaf's data support (the box of the
        leaf's fitting samples widened by ``support_margin`` feature scales, in a leaf of
        at least ``min_support`` samples; a tree without recorded support counts its leaf
        boxes).
      margin_tree, margin_black_box: (B, k), change mode and the hard target band: by how
        much the tree's (the black box's) output at x_cf exceeds the requirement, in output
        scales (change: the largest of the asked changes' margins; band: the least of the
        outputs' distances inside the band); negative where it falls short. Else None
        (margin_black_box also without a black box).
      margin_output: (B, k) int32, the output whose margin ``margin_tree`` is (change: the
        output whose change holds best; band: the output nearest the band's edge).
      change_met: (B, k) bool, change mode with a black box: the black box at x_cf shows the
        asked change (``margin_black_box >= 0``), else None.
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
    in_support: jax.Array | None = None
    margin_tree: jax.Array | None = None
    margin_black_box: jax.Array | None = None
    margin_output: jax.Array | None = None
    change_met: jax.Array | None = None


def explain(tree: FlatTree, states, *, mode: str = "contrast", target=None,
            black_box: Callable[[jax.Array], jax.Array] | None = None,
            num_explanations: int = 1, candidates: int | str = "all", ordering: str = "tree",
            input_bounds=None, output_bounds=None, immutable=None, feature_scale=None,
            output_scale=None, alpha: float = 1.0, beta: float = 1.0, sparsity: float = 0.0,
            feasibility=None, target_tolerance: float = 0.05, correction_rounds: int = 0,
            target_rounds: int = 0, min_change=None, change_outputs=None, change_direction="either",
            target_band: bool = False, support: str = "leaf", support_margin: float = 0.0, min_support: int = 1,
            state_chunk: int | str = "auto", leaf_chunk: int | str = "auto", solver: SolverOptions = SolverOptions(),
            devices: Sequence[jax.Device] | None = None) -> Explanation:
    r"""Counterfactual explanations of a batch of states through a linear model tree.

    Minimises, over the candidate leaves and the points x' of each leaf's box,

    * contrast ("what if"): :math:`J = \sum_j w_j|x'_j-x_j| - \alpha\sum_i v_i(y'_i-y_i)^2
      + \lambda\|x'-x\|_0`, y the reference output at x;
    * target ("why not Y"): :math:`J = \sum_j w_j|x'_j-x_j| + \beta\sum_i v_i(y'_i-Y_i)^2
      + \lambda\|x'-x\|_0`; with ``target_band=True``, :math:`J = D(x') = \sum_j
      w_j|x'_j-x_j| + \lambda\|x'-x\|_0` subject to :math:`|y'_i - Y_i| \le`
      ``target_tolerance`` output scales in every output (the nearest point in the band);
    * change (minimal-change contrast, "what is the smallest change of state after which
      the controller acts differently"): :math:`J = D(x')` subject to
      :math:`|y'_i - y_i| \ge \delta_i` (``min_change``, in the outputs' units) in at least
      one asked output and direction;

    with y' the leaf's linear model at x', :math:`w_j = 1/\text{feature\_scale}_j`,
    :math:`v_i = 1/\text{output\_scale}_i^2`, subject to the input bounds, output bounds
    and immutable features. In contrast mode a counterfactual must change a feature and
    beat the state itself (J below J(x) in its own leaf, 0 without a black box).

    Args:
      tree: the surrogate.
      states: (B, m) states x.
      mode: "contrast", "target" or "change".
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
        ``objective_black_box``. A round after the first runs only on the states whose
        point moved in the round before (the others would get the same point again).
      target_rounds: target or change mode with a black box: rounds, after the correction
        rounds, for the counterfactuals whose black box still misses the target
        (``target_met`` False) or does not show the asked change (``change_met`` False).
        Each solves the black box's linearisation at x_cf with the target band (target +-
        0.9 ``target_tolerance`` output scales, or the output bounds) as hard bounds, or
        with the asked change (aiming 5% past it), in a trust region around x_cf over the
        input box (0.1 feature scales each
        way at first, doubled after a round that helps, halved after one that does not),
        so a counterfactual may leave its leaf (``leaf`` is then where it lies, and k
        explanations may share one). Throughout the correction, a point meeting the
        target is kept over one with a lower J; between two that miss, the nearer. Like
        Wachter et al.'s raising of the output weight, this trades J for validity.
        Each round runs only on the states still missing.
      state_chunk: states solved together (memory and straggler control); "auto": about
        2^20 / (leaves * m^2), a power of two in 32..256 (the bounds' work per chunk
        stays near cache size: 256 for the pendulum's tree, 32 for the docking vessel's);
        where the bounds are exact and every leaf a candidate (change mode and the
        one-output band without L0), up to 16,384 states in one piece
        (:data:`lmtcfe_jax.options.UNLOOPED_STATES`).
      leaf_chunk: leaf slots per state in a branch-and-bound step (a step solves
        ``state_chunk * leaf_chunk`` leaves, dealt to the states with open leaves);
        "auto": 1 in target mode with one output, no L0 and no output bounds (the bounds
        are exact or nearly so: one solve usually ends a state's search), else 2. Where
        they are exact (also no projection, m <= 12) there is no search: the k best
        leaves by bound are solved.
      solver: :class:`SolverOptions`.
      min_change: change mode: δ, the least change of the output(s) (scalar or (n,), > 0,
        in the outputs' units).
      change_outputs: change mode: the outputs whose change counts (indices; default all).
      change_direction: change mode: "either", "up" or "down", or one of those per output.
      target_band: target mode: the tolerance as a hard constraint, J the distance alone.
      support: "leaf" (anywhere in a leaf's box) or "data": x' also within its leaf's data
        support (the box of the leaf's fitting samples, widened by ``support_margin``
        feature scales), in leaves of at least ``min_support`` fitting samples only.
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
    args, options = checked_inputs(
        tree, states, mode=mode, target=target, black_box=black_box, num_explanations=num_explanations,
        candidates=candidates, ordering=ordering, input_bounds=input_bounds, output_bounds=output_bounds,
        immutable=immutable, feature_scale=feature_scale, output_scale=output_scale, alpha=alpha, beta=beta,
        sparsity=sparsity, feasibility=feasibility, target_tolerance=target_tolerance,
        correction_rounds=correction_rounds, target_rounds=target_rounds, state_chunk=state_chunk,
        leaf_chunk=leaf_chunk, solver=solver, min_change=min_change, change_outputs=change_outputs,
        change_direction=change_direction, target_band=target_band, support=support,
        support_margin=support_margin, min_support=min_support)
    local = checked_devices(devices)
    if devices is None and jax.process_count() > 1 and is_concrete(args[1]):
        return across_processes(_explain, args, options, local)
    return on_devices(_explain, args, options, local, devices is None)


@jit(static_argnames="options")
def _explain(tree, states, target, *problem, options: ExplainOptions) -> Explanation:
    """:func:`_pipeline` over one device's batch, padded to at least
    :data:`lmtcfe_jax.batching.MIN_ROWS` states (a state's bits must not depend on how many
    are explained with it)."""
    B = states.shape[0]
    pad = max(0, MIN_ROWS - B)
    if not pad:
        return _pipeline(tree, states, target, *problem, options=options)
    result = _pipeline(tree, pad_rows(states, pad), None if target is None else pad_rows(target, pad), *problem,
                       options=options)
    return jax.tree_util.tree_map(lambda a: a[:B], result)


def _pipeline(tree, states, target, cons, feature_scale, output_scale, quadratic, sparsity, *,
              options: ExplainOptions) -> Explanation:
    """The pipeline over a batch: reference outputs, branch and bound per chunk of states,
    the black box's verification and correction, then the Explanation."""
    wts = Weights.of_scales(feature_scale, output_scale, quadratic, sparsity)
    if options.support == "data":
        tree = within_support(tree, options.support_margin * feature_scale, options.min_support)
    finite = jnp.all(jnp.isfinite(states), axis=1)
    y_ref, r, finite = _reference(tree, _solved_rows(tree, states, finite), target, finite, options)
    finite = finite & valid_problem(cons, feature_scale, output_scale)
    in_range = finite & rows_in_range(tree, states, r, y_ref, cons, feature_scale, output_scale, quadratic)
    x, r = _searched_rows(tree, states, r, in_range)
    state_leaf = tree.apply(x)
    j_self = _objective_at_state(tree, x, r, state_leaf, wts, quadratic, options.contrast)
    if native.applies(options, tree):
        x_cf, leaf, obj, any_feasible, _ = native.target_search(tree, x, r, cons, wts, options.num_explanations,
                                                                requirement=native.requirement_of(options))
    else:
        search = functools.partial(branch_and_bound, tree, cons=cons, wts=wts,
                                   curvature=leaf_curvature(tree.coef, wts.output), options=options)
        x_cf, leaf, obj, any_feasible = map_chunks(search, (x, r, state_leaf, j_self), options.state_chunk)
    valid = jnp.isfinite(obj) & in_range[:, None]
    status = _status(valid, finite, in_range, any_feasible, options.mode)
    y_cf_bb = None if options.black_box is None else black_box_at(options.black_box, x_cf, valid, x, tree.num_outputs)
    corrections = dict(cons=cons, wts=wts, output_scale=output_scale, options=options)
    if options.correction_rounds:
        x_cf, leaf, valid, y_cf_bb = correct(tree, x, r, x_cf, leaf, valid, y_cf_bb, **corrections,
                                             rounds=options.correction_rounds, chunk=CORRECTION_CHUNK)
    if options.target_rounds:
        x_cf, leaf, valid, y_cf_bb = confirm(tree, x, r, y_ref, x_cf, leaf, valid, y_cf_bb, **corrections,
                                             rounds=options.target_rounds, chunk=TARGET_CHUNK)
    return _explanation(tree, states, x, r, target, y_ref, state_leaf, x_cf, leaf, obj, valid, y_cf_bb,
                        status, cons, wts, feature_scale, output_scale, options)


def _solved_rows(tree, states, usable):
    """The states with the rows not ``usable`` (B,) replaced by the data centre (solved
    there, then reported by their status; no inf or NaN reaches the solver): (B, m)."""
    return jnp.where(usable[:, None], states, (tree.data_lower + tree.data_upper) / 2)


def _searched_rows(tree, states, r, usable):
    """The states and references the search reads: the rows not ``usable`` (B,) replaced
    (:func:`_solved_rows`, r by 0), each branch of a ``lax.cond`` on whether every row is
    usable (the usual case: the states themselves). Arrays of their own: XLA on CPU
    otherwise fuses the per-state checks behind ``usable`` into every per-(state, leaf)
    loop that reads x or r and repeats them for each leaf (the pendulum job's search 2.7x
    slower; ``optimization_barrier`` does not stop it). (B, m), (B, n)."""
    return jax.lax.cond(jnp.all(usable), lambda: (states, r),
                        lambda: (_solved_rows(tree, states, usable), jnp.where(usable[:, None], r, 0.0)))


def _reference(tree, x, target, finite, options):
    """The reference output y at the states (the black box's, else the tree's), r (the
    target in target mode, else y; 0 in invalid rows) and the rows whose y and
    r are finite: (B, n), (B, n), (B,)."""
    y_ref = tree.predict(x) if options.black_box is None else call_black_box(options.black_box, x, tree.num_outputs)
    r = target if options.mode == "target" else y_ref
    finite = finite & jnp.all(jnp.isfinite(y_ref), axis=1) & jnp.all(jnp.isfinite(r), axis=1)
    return y_ref, jnp.where(finite[:, None], r, 0.0), finite


def _objective_at_state(tree, x, r, state_leaf, wts, quadratic, contrast):
    """J(x) in its own leaf, which a contrast counterfactual must beat; +inf in target
    mode: (B,)."""
    self_e = tree.predict_leaf(x, state_leaf) - r
    return jnp.where(contrast, quadratic * jnp.sum(wts.output * self_e * self_e, axis=1), jnp.inf)


def _status(valid, finite, in_range, any_feasible, mode):
    """Each state's :class:`Status` from its explanations' validity: (B,) int32."""
    unexplained = (Status.NO_IMPROVEMENT if mode == "contrast" else Status.UNREACHABLE if mode == "change"
                   else Status.INFEASIBLE)
    explained = jnp.where(valid[:, 0], Status.OK,
                          jnp.where(any_feasible | (mode == "change"), unexplained, Status.INFEASIBLE))
    return jnp.where(~finite, Status.INVALID_INPUT,
                     jnp.where(~in_range, Status.OUT_OF_RANGE, explained)).astype(jnp.int32)


def _explanation(tree, states, x, r, target, y_ref, state_leaf, x_cf, leaf, obj, valid, y_cf_bb, status,
                 cons, wts, feature_scale, output_scale, options) -> Explanation:
    """The Explanation: placeholders in the slots without one, the tree's and the black
    box's outputs and objectives at x_cf."""
    nan = jnp.float32(jnp.nan)
    x_cf = jnp.where(valid[..., None], x_cf, nan)
    leaf = jnp.where(valid, leaf, -1)
    y_cf_tree = jnp.where(valid[..., None], tree.predict_leaf(x_cf, jnp.maximum(leaf, 0)), nan)
    if options.correction_rounds or options.target_rounds:  # the points moved: J under the tree where they are now
        obj = objective_of_error(x_cf - x[:, None, :], y_cf_tree - r[:, None, :], wts)
    obj = jnp.where(valid, obj, jnp.inf)
    changed = valid[..., None] & (jnp.abs(x_cf - states[:, None, :]) > wts.change_tol)
    gap = met = j_bb = None
    if options.black_box is not None:
        y_cf_bb = jnp.where(valid[..., None], y_cf_bb, nan)
        j_bb = jnp.where(valid, objective_of_error(x_cf - x[:, None, :], y_cf_bb - r[:, None, :], wts), jnp.inf)
        gap = jnp.abs(y_cf_tree - y_cf_bb)
        if options.mode == "target":
            met = valid & (requirement_miss(y_cf_bb, target, cons, options, output_scale) == 0)
    margin_tree = margin_bb = margin_output = change_met = None
    if options.distance_only:
        margin_tree, margin_output = _requirement_margin(y_cf_tree - r[:, None, :], cons, options, output_scale)
        margin_tree = jnp.where(valid, margin_tree, -jnp.inf)
        if options.black_box is not None:
            margin_bb = jnp.where(valid, _requirement_margin(y_cf_bb - r[:, None, :], cons, options, output_scale)[0],
                                  -jnp.inf)
            change_met = valid & (margin_bb >= 0) if options.mode == "change" else None
    supported = valid & in_support(tree, x_cf, jnp.maximum(leaf, 0), options.support_margin * feature_scale,
                                   options.min_support)
    return Explanation(
        x_cf=x_cf, y_cf_tree=y_cf_tree, y_cf_black_box=y_cf_bb, fidelity_gap=gap,
        target_met=met, leaf=leaf.astype(jnp.int32), objective=obj, objective_black_box=j_bb, valid=valid,
        changed=changed, status=status, states=states, state_leaf=state_leaf, reference_output=y_ref,
        target=target if options.mode == "target" else None, in_support=supported, margin_tree=margin_tree,
        margin_black_box=margin_bb, margin_output=margin_output, change_met=change_met)


def _requirement_margin(e, cons, options, output_scale):
    """By how much output errors e (B, k, n) exceed the mode's requirement, in output
    scales, and the output it is measured on: (B, k), (B, k) int32."""
    if options.mode == "change":
        return change_margin(e, cons.change_up, cons.change_down, output_scale)
    inside = (cons.band - jnp.abs(e)) / output_scale
    return jnp.min(inside, axis=-1), jnp.argmin(inside, axis=-1).astype(jnp.int32)
