"""lmtcfe_jax.compilation.jit: the library's programs compile without YNNPACK fusions when
they are programs of their own, and still trace inside other programs (where jax refuses
compiler options)."""

import jax
import jax.numpy as jnp
import numpy as np

from lmtcfe_jax import COMPILER_OPTIONS
from lmtcfe_jax.compilation import jit


def leaf_outputs(coef, x):
    """(S, L): each state's output in each leaf, a sum over a small last axis (the pattern
    jax >= 0.10 hands to YNNPACK on CPU)."""
    return jnp.sum(coef[None] * x[:, None, :], axis=-1)


def arrays():
    coef = jax.random.normal(jax.random.PRNGKey(0), (312, 6))
    x = jax.random.normal(jax.random.PRNGKey(1), (512, 6))
    return coef, x


def test_the_options_leave_no_ynnpack_fusion():
    compiled = jax.jit(leaf_outputs, compiler_options=COMPILER_OPTIONS).lower(*arrays()).compile()
    assert "__ynn_fusion" not in compiled.as_text()


def test_a_library_program_runs_on_its_own_and_inside_jit_vmap_and_grad():
    coef, x = arrays()
    program = jit(leaf_outputs)
    alone = np.asarray(program(coef, x))
    np.testing.assert_allclose(alone, np.asarray(leaf_outputs(coef, x)), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(program)(coef, x)), alone, rtol=1e-6, atol=1e-6)
    rows = jax.vmap(program, in_axes=(None, 0))(coef, x[:, None, :])[:, 0]
    np.testing.assert_allclose(np.asarray(rows), alone, rtol=1e-6, atol=1e-6)
    gradient = jax.grad(lambda c: jnp.sum(program(c, x)))(coef)
    np.testing.assert_allclose(np.asarray(gradient), np.broadcast_to(np.asarray(jnp.sum(x, 0)), coef.shape),
                               rtol=1e-4, atol=1e-4)


def test_static_arguments_pass_through():
    program = jit(lambda x, power: x ** power, static_argnames="power")
    assert float(program(jnp.float32(3.0), power=2)) == 9.0


def test_explain_inside_a_users_jit_equals_explain_on_its_own():
    """The hard band's pure-JAX search inside a user's jax.jit gives explain()'s own optima:
    with the library's compiler options on jax 0.10.2 (which warns without them: there 294
    of these 512 states got others, its XLA:CPU miscomputing the leaves' sums in YNNPACK
    fusions), and without them on the other versions."""
    import pytest

    from lmtcfe_jax import explain, policies
    from lmtcfe_jax.compilation import MISCOMPILING_JAX
    from lmtcfe_jax.solve import SolverOptions
    from conftest import random_states

    tree, _ = policies.load_surrogate("docking")
    states = random_states(tree, 512, 0)
    y = np.asarray(tree.predict(states))
    target = (y + np.random.default_rng(0).normal(size=y.shape) * np.asarray(tree.output_scale)).astype(np.float32)
    kwargs = dict(mode="target", target_band=True, target_tolerance=0.2, solver=SolverOptions(native=False))
    alone = explain(tree, states, target=target, **kwargs)
    users = lambda s, t: explain(tree, s, target=t, **kwargs)
    if jax.__version__ == MISCOMPILING_JAX:
        with pytest.warns(RuntimeWarning, match="jax-ml/jax#39103"):
            jax.jit(users).lower(states, target)
        inside = jax.jit(users, compiler_options=COMPILER_OPTIONS)(states, target)
    else:
        inside = jax.jit(users)(states, target)
    assert np.isfinite(np.asarray(alone.objective[:, 0])).mean() > 0.5
    np.testing.assert_allclose(np.asarray(inside.objective), np.asarray(alone.objective), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(inside.status), np.asarray(alone.status))
