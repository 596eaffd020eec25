"""explain() split across 4 host devices, and across 2 processes with jax.distributed,
gives exactly the one-device result (bit for bit: every chunk of ``state_chunk`` states is
solved by the same compiled program, whichever device runs it)."""

import os
import socket
import subprocess
import sys
import textwrap

PROBLEM = textwrap.dedent("""
    import jax, numpy as np
    from lmtcfe_jax import explain
    from lmtcfe_jax.synthetic import fit_tree, make_function
    f = make_function(3, 2, seed=6)
    tree = fit_tree(f, 3, 32, num_samples=4000, seed=6)
    states = np.random.default_rng(7).uniform(-1, 1, (203, 3)).astype(np.float32)
    states[5] = np.nan
    # state_chunk=32: batches of 4 x 32 states or more are split across the devices.
    CASES = (dict(mode="contrast", black_box=f, num_explanations=2, state_chunk=32),
             dict(mode="target", target=[0.3, -0.2], sparsity=0.1, state_chunk=32))
    FIELDS = ("x_cf", "objective", "leaf", "status", "y_cf_tree", "valid")
""")

DEVICES = PROBLEM + textwrap.dedent("""
    assert len(jax.local_devices()) == 4, jax.local_devices()
    for kwargs in CASES:
        one = explain(tree, states, devices=jax.local_devices()[:1], **kwargs)
        four = explain(tree, states, **kwargs)
        for name in FIELDS:
            a, b = np.asarray(getattr(one, name)), np.asarray(getattr(four, name))
            assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), name
    print("identical")
""")

# One process of a jax.distributed run over the CPU (gloo collectives): both processes
# pass the whole batch; each must get the whole one-process result back.
PROCESS = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
""") + PROBLEM + textwrap.dedent("""
    assert jax.process_count() == 2
    for i, kwargs in enumerate(CASES):
        both = explain(tree, states, **kwargs)
        np.savez(f"{sys.argv[3]}/process{sys.argv[2]}_case{i}.npz",
                 **{name: np.asarray(getattr(both, name)) for name in FIELDS})
    print("done")
""")

SINGLE = PROBLEM + textwrap.dedent("""
    import sys
    for i, kwargs in enumerate(CASES):
        one = explain(tree, states, **kwargs)
        got = [np.load(f"{sys.argv[1]}/process{p}_case{i}.npz") for p in (0, 1)]
        for name in FIELDS:
            a = np.asarray(getattr(one, name))
            for g in got:
                assert a.shape == g[name].shape and np.array_equal(a, g[name], equal_nan=True), name
    print("identical")
""")


def _cpu_env(**extra):
    return dict(os.environ, JAX_PLATFORMS="cpu", **extra)


def test_four_devices_equal_one():
    env = _cpu_env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    done = subprocess.run([sys.executable, "-c", DEVICES], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and "identical" in done.stdout, done.stderr[-3000:]


def test_two_processes_equal_one(tmp_path):
    with socket.socket() as probe:   # a free port for the coordinator
        probe.bind(("localhost", 0))
        address = f"localhost:{probe.getsockname()[1]}"
    procs = [subprocess.Popen([sys.executable, "-c", PROCESS, address, str(i), str(tmp_path)], env=_cpu_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outputs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outputs):
        assert p.returncode == 0 and "done" in out, err[-3000:]
    done = subprocess.run([sys.executable, "-c", SINGLE, str(tmp_path)], env=_cpu_env(),
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and "identical" in done.stdout, done.stderr[-3000:]
