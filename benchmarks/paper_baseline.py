"""The paper's method, faithfully and plainly: one state at a time in NumPy and SciPy.

Gjærum et al., Algorithm 1 ("CFEs from LMTs") with Algorithm 2 ("Leaf node ordering"):
order all leaves from the state's own leaf outwards (its leaf, then the leaves under its
parent, then under its grandparent, ..., each subtree traversed depth-first, left first),
then for each of the first ``num_explanations`` leaves minimise the objective with
``scipy.optimize.minimize(method="SLSQP")`` subject to the leaf's split constraints, the
input bounds and any output bounds, and ask the black box for the action at the result.

The objective is the library's (see :mod:`lmtcfe_jax.problem`):
``J = sum_j w_j |x'_j - x_j| + q sum_i v_i (y'_i - r_i)^2 + sparsity * ||x' - x||_0``
with q = -alpha, r = y in contrast mode and q = +beta, r = Y in target mode.

Run it alone, on the comparison's states, with
``python benchmarks/compare.py --methods paper [--states 100]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

CHANGE_TOLERANCE = 1e-6  # in feature scales, as the library counts a changed feature


@dataclass(frozen=True)
class PaperTree:
    """The tree as plain NumPy arrays (float64 models), with parent links."""

    feature: np.ndarray     # (N,) split feature
    threshold: np.ndarray   # (N,) go left iff x[feature] <= threshold
    left: np.ndarray        # (N,) children; a leaf points to itself
    right: np.ndarray
    parent: np.ndarray      # (N,) -1 at the root
    node_leaf: np.ndarray   # (N,) leaf index of a leaf node, -1 for a branch
    leaf_node: np.ndarray   # (L,) node of each leaf
    coef: np.ndarray        # (L, n, m)
    intercept: np.ndarray   # (L, n)
    feature_scale: np.ndarray
    output_scale: np.ndarray

    @classmethod
    def from_flat(cls, tree) -> "PaperTree":
        """From a :class:`lmtcfe_jax.FlatTree` (padding nodes and leaves dropped)."""
        real = np.asarray(tree.leaf_mask)
        left, right = np.asarray(tree.left), np.asarray(tree.right)
        num_nodes = int(np.asarray(tree.leaf_node)[real].max()) + 1
        parent = np.full(num_nodes, -1)
        for node in range(num_nodes):
            if left[node] != node:
                parent[left[node]] = node
                parent[right[node]] = node
        return cls(feature=np.asarray(tree.feature)[:num_nodes], threshold=np.asarray(tree.threshold)[:num_nodes],
                   left=left[:num_nodes], right=right[:num_nodes], parent=parent,
                   node_leaf=np.asarray(tree.node_leaf)[:num_nodes],
                   leaf_node=np.asarray(tree.leaf_node)[real],
                   coef=np.asarray(tree.coef, np.float64)[real],
                   intercept=np.asarray(tree.intercept, np.float64)[real],
                   feature_scale=np.asarray(tree.feature_scale, np.float64),
                   output_scale=np.asarray(tree.output_scale, np.float64))

    def is_leaf(self, node: int) -> bool:
        return self.left[node] == node

    def leaf_of(self, x: np.ndarray) -> int:
        node = 0
        while not self.is_leaf(node):
            node = self.left[node] if x[self.feature[node]] <= self.threshold[node] else self.right[node]
        return int(self.node_leaf[node])

    def leaf_order(self, leaf: int) -> list[int]:
        """Algorithm 2: the state's leaf, then each ancestor's subtree depth-first, left
        first, from the parent up to (and including) the root, so every leaf appears."""
        order, seen = [leaf], {leaf}
        node = self.parent[self.leaf_node[leaf]]
        while node >= 0:
            stack = [node]
            while stack:
                current = stack.pop()
                if self.is_leaf(current):
                    found = int(self.node_leaf[current])
                    if found not in seen:
                        seen.add(found)
                        order.append(found)
                else:
                    stack.extend((self.right[current], self.left[current]))
            node = self.parent[node]
        return order

    def leaf_box(self, leaf: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        """The leaf's constraints from its path: x_j <= t on a left turn, x_j > t on a right
        turn (closed one float32 step above t, so the point maps to the leaf)."""
        lower, upper = np.full(m, -np.inf), np.full(m, np.inf)
        node = self.leaf_node[leaf]
        while self.parent[node] >= 0:
            up = self.parent[node]
            j, t = self.feature[up], float(self.threshold[up])
            if self.left[up] == node:
                upper[j] = min(upper[j], t)
            else:
                lower[j] = max(lower[j], float(np.nextafter(np.float32(t), np.float32(np.inf))))
            node = up
        return lower, upper


@dataclass(frozen=True)
class Problem:
    """What is asked of every state: the mode's weights and the constraints."""

    quadratic: float            # q: -alpha (contrast) or +beta (target)
    sparsity: float
    input_lower: np.ndarray
    input_upper: np.ndarray
    output_lower: np.ndarray | None = None
    output_upper: np.ndarray | None = None

    @classmethod
    def of(cls, mode: str, input_bounds, *, alpha=1.0, beta=1.0, sparsity=0.0, output_bounds=None):
        lo, hi = (np.asarray(b, np.float64) for b in input_bounds)
        out_lo, out_hi = (None, None) if output_bounds is None else (np.asarray(b, np.float64) for b in output_bounds)
        return cls(-alpha if mode == "contrast" else beta, sparsity, lo, hi, out_lo, out_hi)


def objective(tree: PaperTree, problem: Problem, leaf: int, x, r, x_new) -> float:
    """J at x_new with the leaf's linear model."""
    y_new = tree.coef[leaf] @ x_new + tree.intercept[leaf]
    return objective_of_output(tree, problem, x, r, x_new, y_new)


def objective_of_output(tree: PaperTree, problem: Problem, x, r, x_new, y_new) -> float:
    """J at x_new given the output there (the tree's or the black box's)."""
    dx = np.abs(np.asarray(x_new, np.float64) - x)
    e = np.asarray(y_new, np.float64) - r
    changed = np.sum(dx > CHANGE_TOLERANCE * tree.feature_scale)
    return float(np.sum(dx / tree.feature_scale) + problem.quadratic * np.sum(e * e / tree.output_scale ** 2)
                 + problem.sparsity * changed)


def solve_leaf(tree: PaperTree, problem: Problem, leaf: int, x: np.ndarray, r: np.ndarray):
    """minimize J subject to the leaf's constraints with SLSQP, from x clipped into the
    leaf. Returns (x', J) or None where the leaf is empty or SLSQP ends infeasible."""
    m = x.size
    lower, upper = tree.leaf_box(leaf, m)
    lower, upper = np.maximum(lower, problem.input_lower), np.minimum(upper, problem.input_upper)
    if np.any(lower > upper):
        return None
    coef, intercept = tree.coef[leaf], tree.intercept[leaf]
    w, v = 1.0 / tree.feature_scale, 1.0 / tree.output_scale ** 2

    def fun(x_new):
        return objective(tree, problem, leaf, x, r, x_new)

    def jac(x_new):
        e = coef @ x_new + intercept - r
        return w * np.sign(x_new - x) + 2.0 * problem.quadratic * coef.T @ (v * e)

    constraints = []
    if problem.output_lower is not None:
        finite_lo, finite_hi = np.isfinite(problem.output_lower), np.isfinite(problem.output_upper)
        constraints = [
            {"type": "ineq", "fun": lambda z: (coef @ z + intercept - problem.output_lower)[finite_lo],
             "jac": lambda z: coef[finite_lo]},
            {"type": "ineq", "fun": lambda z: (problem.output_upper - coef @ z - intercept)[finite_hi],
             "jac": lambda z: -coef[finite_hi]},
        ]
    start = np.clip(x, lower, upper)
    result = minimize(fun, start, jac=jac, method="SLSQP", bounds=list(zip(lower, upper)),
                      constraints=constraints, options={"maxiter": 200, "ftol": 1e-10})
    x_new = np.clip(result.x, lower, upper)
    if constraints and any(np.any(c["fun"](x_new) < -1e-6) for c in constraints):
        return None
    return x_new, fun(x_new)


@dataclass
class StateResult:
    x_cf: np.ndarray        # (k, m), NaN where a leaf gave nothing
    objective: np.ndarray   # (k,), inf where a leaf gave nothing
    leaf: np.ndarray        # (k,) leaves solved, in order
    y_black_box: np.ndarray  # (k, n)


def explain_state(tree: PaperTree, problem: Problem, x, r, black_box, num_explanations: int) -> StateResult:
    """Algorithm 1 for one state: the first ``num_explanations`` leaves of its ordering,
    each solved, each result given to the black box."""
    x, r = np.asarray(x, np.float64), np.asarray(r, np.float64)
    m, n = x.size, tree.coef.shape[1]
    leaves = tree.leaf_order(tree.leaf_of(x))[:num_explanations]
    x_cf = np.full((len(leaves), m), np.nan)
    obj = np.full(len(leaves), np.inf)
    y_bb = np.full((len(leaves), n), np.nan)
    for i, leaf in enumerate(leaves):
        solved = solve_leaf(tree, problem, leaf, x, r)
        if solved is None:
            continue
        x_cf[i], obj[i] = solved
        y_bb[i] = black_box(x_cf[i])
    return StateResult(x_cf, obj, np.asarray(leaves), y_bb)


def explain_states(tree: PaperTree, problem: Problem, states, references, black_box, num_explanations):
    """The paper's method over a batch, one state after another."""
    return [explain_state(tree, problem, x, r, black_box, num_explanations)
            for x, r in zip(states, references)]


def numpy_black_box(batched):
    """One state (m,) -> its action (n,) through a jitted batched black box."""
    return lambda x: np.asarray(batched(np.asarray(x, np.float32)[None]))[0].astype(np.float64)
