"""explain() split across 4 host devices gives exactly the one-device result."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    from lmtcfe_jax import explain
    from lmtcfe_jax.synthetic import fit_tree, make_function
    assert len(jax.local_devices()) == 4, jax.local_devices()
    f = make_function(3, 2, seed=6)
    tree = fit_tree(f, 3, 32, num_samples=4000, seed=6)
    states = np.random.default_rng(7).uniform(-1, 1, (203, 3)).astype(np.float32)
    states[5] = np.nan
    for kwargs in (dict(mode="contrast", black_box=f, num_explanations=2),
                   dict(mode="target", target=[0.3, -0.2], sparsity=0.1)):
        one = explain(tree, states, devices=jax.local_devices()[:1], **kwargs)
        four = explain(tree, states, **kwargs)
        for name in ("x_cf", "objective", "leaf", "status", "y_cf_tree", "valid"):
            a, b = np.asarray(getattr(one, name)), np.asarray(getattr(four, name))
            assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), name
    print("identical")
""")


def test_four_devices_equal_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and "identical" in done.stdout, done.stderr[-3000:]
