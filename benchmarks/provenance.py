"""What a benchmark ran on: the library's commit and the machine's load."""

from __future__ import annotations

import os
import subprocess


def library_info() -> dict:
    """Which lmtcfe_jax ran: its path, the commit of the git tree it lives in and whether
    lmtcfe_jax/ differs from that commit (others may be editing the working tree)."""
    import lmtcfe_jax
    pkg = os.path.dirname(os.path.abspath(lmtcfe_jax.__file__))
    info = {"path": pkg, "commit": None, "modified": None}
    try:
        git = ["git", "-C", os.path.dirname(pkg)]
        info["commit"] = subprocess.run(git + ["rev-parse", "HEAD"], capture_output=True, text=True,
                                        check=True).stdout.strip()
        info["modified"] = bool(subprocess.run(git + ["status", "--porcelain", "--", pkg],
                                               capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        pass
    return info


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages."""
    return [round(v, 2) for v in os.getloadavg()]


def use_host_devices(argv: list[str]) -> None:
    """``--host-devices N`` in ``argv``: expose the CPU as N XLA devices (one per core to
    use; ``explain`` splits a batch across them). XLA reads this once: call it before jax
    is imported."""
    if "--host-devices" in argv:
        count = argv[argv.index("--host-devices") + 1]
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={count}"
