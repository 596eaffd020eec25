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
