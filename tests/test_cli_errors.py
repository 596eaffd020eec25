"""`lmtcfe explain` fails early and in one line, and writes its outputs as one set (issue
18, items 4 and 6): every setting, file and the output folder are checked before the
rollout; an error is one line on stderr with exit status 2; an interrupted (a real SIGINT)
or failed run leaves the previous run's results as they were and no half-written set."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lmtcfe_jax import cli
from lmtcfe_jax.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
SMALL_SYNTHETIC = "leaves: 16\nfit_rounds: 0\nfit_samples: 3000\nstates: 64\nexamples: 0\n"


def _bad_inputs(tmp: Path):
    """(arguments, message) of runs that must fail before the rollout."""
    (tmp / "latin1.yaml").write_bytes("states: 3\n# caf\xe9\n".encode("latin-1"))
    (tmp / "a_file").write_text("not a folder")
    return [
        (["--config", str(tmp / "latin1.yaml")], "latin1.yaml is not UTF-8 text"),
        (["--set", f"policy={tmp / 'nope.npz'}"], "policy: no such file"),
        (["--set", f"surrogate={tmp}"], "surrogate: .* is not a file"),
        (["--out", str(tmp / "a_file")], "the output folder exists and is not a folder"),
        (["--out", str(tmp / "a_file" / "below")], "cannot write the output folder"),
        (["--out", str(tmp / "{nope}")], r"out: unknown placeholder \{nope\} .* known: .*\{mode\}"),
        (["--out", str(tmp / "{")], "is not a valid folder template"),
        (["--candidates", "-3"], "candidates: expected 'all' or a positive integer"),
        (["--set", "output_bounds=[2, -2]"], "output_bounds: lower 2.0 exceeds upper"),
        (["--num-explanations", "500"], r"num_explanations in 1\.\.220"),
    ]


@pytest.mark.parametrize("application", ["pendulum", "docking"])
def test_bad_settings_files_and_folders_fail_before_the_rollout(application, tmp_path, capsys):
    for arguments, message in _bad_inputs(tmp_path):
        if application == "docking" and "output_bounds" in arguments[-1]:
            arguments, message = ["--set", "output_bounds=[2, -2]"], "output_bounds: expected null or 'actuators'"
        if application == "docking" and "500" in arguments:
            message = r"num_explanations in 1\.\.312"
        with pytest.raises(SystemExit, match=message):
            cli_main(["explain", application, "--states", "8", "--no-progress", *arguments])
        assert "rolling out" not in capsys.readouterr().out, arguments
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "latin1.yaml"]   # no partial folder


@pytest.mark.skipif(os.geteuid() == 0 if hasattr(os, "geteuid") else True,
                    reason="needs a user who cannot write a read-only folder (not root, POSIX)")
def test_a_read_only_output_folder_fails_before_the_rollout(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        with pytest.raises(SystemExit, match="cannot write the output folder"):
            cli_main(["explain", "--states", "8", "--out", str(locked / "run")])
        with pytest.raises(SystemExit, match="cannot write the output folder"):
            cli_main(["explain", "--states", "8", "--out", str(locked)])
    finally:
        locked.chmod(0o755)
    assert "rolling out" not in capsys.readouterr().out


def _command(*arguments):
    return [sys.executable, "-m", "lmtcfe_jax.cli", "explain", *arguments, "--no-progress"]


def test_the_command_prints_one_line_and_exits_2():
    done = subprocess.run(_command("--candidates", "-3"), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "error: candidates: expected 'all' or a positive integer (a number of leaves), got -3"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _partial_folders(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if ".partial-" in p.name]


def _sigint_as_in_a_terminal():
    """The child's SIGINT unblocked and at its default, as a command typed in a terminal
    has it: a child inherits its parent's blocked and ignored signals (a Python started
    with SIGINT ignored keeps ignoring it), and under the full suite's pytest-xdist workers
    this test once saw the run ignore the SIGINT and finish (exit 0)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
def test_an_interrupted_run_leaves_the_previous_results(tmp_path):
    """A real SIGINT to `python -m lmtcfe_jax.cli` while it explains: exit 130, the
    previous run's results byte for byte, no partial folder beside them."""
    cfg = tmp_path / "small.yaml"
    cfg.write_text(SMALL_SYNTHETIC)
    out = tmp_path / "out"
    first = subprocess.run(_command("synthetic", "--config", str(cfg), "--out", str(out)), cwd=ROOT,
                           capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    before = _snapshot(out)
    assert {"results.npz", "summary.json"} <= set(before)

    run = subprocess.Popen(_command("synthetic", "--config", str(cfg), "--seed", "1", "--out", str(out)),
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           preexec_fn=_sigint_as_in_a_terminal)
    try:
        for line in run.stdout:   # mid-run: the explanation has started
            if line.startswith("explaining"):
                break
        assert _partial_folders(tmp_path), "the run stages its outputs beside --out from the start"
        run.send_signal(signal.SIGINT)
        stderr = run.communicate(timeout=300)[1]
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    assert _snapshot(out) == before
    assert not _partial_folders(tmp_path)


def test_a_failed_write_leaves_the_previous_set_and_a_finished_run_replaces_it_whole(tmp_path, monkeypatch):
    cfg = tmp_path / "small.yaml"
    cfg.write_text(SMALL_SYNTHETIC)
    out = tmp_path / "out"
    out.mkdir()
    (out / "figure.png").write_bytes(b"a previous run's figure")   # of the previous set
    (out / "notes.txt").write_text("the user's own file")        # not of any set
    previous = _snapshot(out)
    write_results = cli.write_results

    def results_then_a_full_disk(out_dir, *args):
        write_results(out_dir, *args)
        raise OSError(28, "No space left on device", os.path.join(out_dir, "summary.json"))

    monkeypatch.setattr(cli, "write_results", results_then_a_full_disk)
    with pytest.raises(SystemExit, match="No space left on device"):
        cli_main(["explain", "synthetic", "--config", str(cfg), "--out", str(out)])
    assert _snapshot(out) == previous and not _partial_folders(tmp_path)

    monkeypatch.setattr(cli, "write_results", write_results)
    assert cli_main(["explain", "synthetic", "--config", str(cfg), "--out", str(out)]) == 0
    assert sorted(_snapshot(out)) == ["notes.txt", "results.npz", "summary.json"]   # the stale figure gone
    assert (out / "notes.txt").read_text() == "the user's own file"
    assert not _partial_folders(tmp_path)
