"""Smoke runs of benchmarks/scaling.py --quick and benchmarks/million_states.py on a few
thousand states, as subprocesses writing into a tmp dir (never the committed results)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from lmtcfe_jax import Status

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STATUSES = {s.name.lower() for s in Status}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both scripts at once (each is mostly single-threaded compilation)."""
    tmp = tmp_path_factory.mktemp("bench")
    scaling_out, million_out = tmp / "scaling.json", tmp / "million_states.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = {
        "scaling": subprocess.Popen(
            [sys.executable, os.path.join(ROOT, "benchmarks", "scaling.py"), "--quick",
             "--out", str(scaling_out)], cwd=tmp, env=env, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True),
        "million": subprocess.Popen(
            [sys.executable, os.path.join(ROOT, "benchmarks", "million_states.py"),
             "--states", "2000", "--chunk", "1000", "--out", str(million_out)], cwd=tmp, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True),
    }
    outputs = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{name} failed:\n{stderr[-4000:]}"
        outputs[name] = stdout
    return {"dir": tmp, "scaling_out": scaling_out, "million_out": million_out, **outputs}


@pytest.mark.slow
def test_scaling_quick(runs):
    data = json.loads(runs["scaling_out"].read_text())
    assert set(data) == {"meta", "rows"}
    rows = data["rows"]
    assert {r["sweep"] for r in rows} == {"batch", "leaves", "dims"}
    printed = [json.loads(line) for line in runs["scaling"].splitlines() if line.startswith("{")]
    assert printed == rows
    for r in rows:
        assert not r.get("skipped")
        assert r["states_per_s"] > 0 and r["steady_s"] > 0 and r["repeats"] >= 1
        assert r["first_call_s"] >= r["steady_s"] and r["compile_s"] > 0
        assert len(r["load_avg"]) == 3
        assert set(r["status_counts"]) == STATUSES
        assert sum(r["status_counts"].values()) == r["states"]
        assert abs(r["states_per_s"] - r["states"] / r["steady_s"]) <= 1e-3 * r["states_per_s"] + 0.1
    assert [r["x"] for r in rows if r["sweep"] == "batch"] == [1, 16]
    stem = runs["scaling_out"].with_suffix("")
    md = stem.with_suffix(".md").read_text()
    assert md.count("## States/s against") == 3
    assert stem.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_million_states_small(runs):
    row = json.loads(runs["million_out"].read_text())
    printed = [json.loads(line) for line in runs["million"].splitlines() if line.startswith("{")]
    assert printed == [row]
    assert row["states"] == row["states_requested"] == 2000
    assert row["chunks"] == 2 and row["chunk"] == 1000 and row["sampled_not_counted"] == 0
    assert set(row["status_counts"]) == STATUSES
    assert sum(row["status_counts"].values()) == row["states"]
    assert row["settings"]["mode"] == "change" and row["settings"]["candidates"] == "all"   # the docking job's default
    assert len(row["rss_after_chunk_mb"]) == 2
    assert row["peak_rss_mb"] >= max(row["rss_after_chunk_mb"]) * 0.99
    assert row["states_per_s"] > 0 and row["wall_s"] > 0
    assert 0.0 <= row["explained_share"] <= 1.0
    assert len(row["mean_fidelity_gap"]) == row["outputs"] == 5
    assert len(row["load_avg_start"]) == 3
