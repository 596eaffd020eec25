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


def peak_fp32_gflops() -> dict:
    """The CPU's peak float32 rate, from /proc/cpuinfo (Linux x86): cores x clock x SIMD
    lanes (16 with AVX-512, 8 with AVX2, else 4) x 2 vector units x 2 (a fused multiply-add
    counts as two operations, as XLA's cost analysis counts a multiply and an add): the
    nominal peak. The clock is the reported one, not a turbo clock; CPUs that run 512-bit
    operations as two 256-bit halves (AMD Zen 4) reach half of it. None where it cannot be
    read."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return {"peak_gflops": None}
    first = text.split("\n\n")[0]
    fields = dict(line.split(":", 1) for line in first.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = fields.get("flags", "").split()
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    if "cpu MHz" not in fields:
        return {"peak_gflops": None}
    ghz = float(fields["cpu MHz"]) / 1e3
    cores = os.cpu_count() or 1
    return {"peak_gflops": round(cores * ghz * lanes * 2 * 2, 1), "cores": cores, "ghz": round(ghz, 3),
            "simd_lanes": lanes}
