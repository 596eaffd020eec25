"""The notebooks in notebooks/ walk through the applications' defaults.

Each is committed executed (outputs and figures embedded, so that it reads without being
run); the tests check the committed outputs, execute it again at small sizes with
nbclient, nbformat and ipykernel (the test extras) as Jupyter would, and, without them,
execute its code cells in order in one namespace (a parameter cell reads the sizes from
environment variables either way).

What every notebook must show, in its outputs: the run summary of the application's
default job (validity by the policy, fidelity gap, support, feasibility, features changed,
L1, distinct counterfactuals / distinct states), one explanation with the policy's action
at the state and at the counterfactual (called in the notebook) showing the asked change,
its figure, and the paper's objective (``mode="contrast"``) measured next to the defaults:
fewer distinct counterfactuals and a larger fidelity gap."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NUMBER = r"[-+]?\d[\d,]*\.?\d*"


def _has_nbclient() -> bool:
    try:
        import ipykernel  # noqa: F401
        import nbclient  # noqa: F401
        import nbformat  # noqa: F401
    except ImportError:
        return False
    return True


def _outputs_text(nb) -> str:
    parts = []
    for cell in nb["cells"]:
        for out in cell.get("outputs", []):
            text = out.get("text", "")
            parts.append("".join(text) if isinstance(text, list) else text)
            plain = out.get("data", {}).get("text/plain", "")
            parts.append("".join(plain) if isinstance(plain, list) else str(plain))
    return "\n".join(parts)


def _images(nb) -> list:
    return [out for cell in nb["cells"] for out in cell.get("outputs", [])
            if "image/png" in out.get("data", {})]


def _numbers(line: str) -> list[float]:
    return [float(v.replace(",", "")) for v in re.findall(NUMBER, line)]


def _row(text: str, label: str) -> list[float]:
    """The numbers of the comparison table's row ``label`` (the label's own digits left out)."""
    line = next((ln for ln in text.splitlines() if ln.startswith(label)), None)
    assert line is not None, f"the comparison row {label!r}"
    return _numbers(line[len(label):])


def _summaries(text: str) -> list[str]:
    """The printed run summaries (format_summary's blocks), in order."""
    blocks = text.split("first call (compile + run)")[1:]
    assert len(blocks) == 2, "two run summaries: the defaults and the paper's objective"
    for b in blocks:
        for field in ("explain (second call)", "valid:", "fidelity gap |tree - black box| at x_cf",
                      "in the surrogate's data support", "features changed",
                      "L1 distance (feature scales)", "distinct counterfactuals / distinct states",
                      "feasible"):
            assert field in b, field
    return blocks


def _share(block: str, field: str) -> float:
    line = next(ln for ln in block.splitlines() if field in ln)
    return float(re.search(r"([\d.]+)%", line.split(field, 1)[1]).group(1)) / 100


# ------------------------------------------------------------------------------ pendulum
def _pendulum_outputs(text: str, nb) -> None:
    assert "pendulum, view theta (theta, theta_dot), change mode" in text
    assert "surrogate: 220 leaves" in text
    for key, value in (("mode", "change"), ("min_change", "0.5"), ("support", "data"),
                       ("output_bounds", "[-2.0, 2.0]"), ("correction_rounds", "4")):
        assert re.search(rf"^\s+{key}\s+{re.escape(value)}\s*$", text, re.M), key
    defaults, paper = _summaries(text)
    assert "valid: the black box shows the change" in defaults
    assert _share(defaults, "valid: the black box shows the change") >= 0.95
    assert _share(defaults, "in the surrogate's data support") >= 0.95
    assert _share(defaults, "feasible (|x²+y²-1| <= 0.001)") == 1.0
    # the chosen explanation: the policy's torques, called in the notebook, show the change
    policy_line = next(ln for ln in text.splitlines() if ln.strip().startswith("policy's torque"))
    u, u_cf, change = _numbers(policy_line)
    assert abs(u_cf - u) >= 0.5 and np.isclose(change, u_cf - u, atol=2e-4)
    assert any(ln.strip().startswith("tree's torque") for ln in text.splitlines())
    assert re.search(r"state \d+: had theta", text)
    # the defaults next to the paper's objective: valid, gap, support, L1, distinct cf, states
    d = _row(text, "defaults (change, 0.5 N·m)")
    p = _row(text, "paper (contrast)")
    assert len(d) == len(p) == 6
    assert d[5] == p[5]                        # the same distinct states
    assert d[4] > 3 * p[4] and p[4] <= 5       # the paper's objective: a handful of counterfactuals
    assert p[1] > 10 * d[1]                    # ... and a far larger fidelity gap
    assert "the paper's counterfactuals, most frequent first" in text
    assert len(_images(nb)) >= 2


def _pendulum_namespace(printed: str, namespace: dict) -> None:
    assert "states/s" in printed
    summary, paper = namespace["summary"], namespace["paper_summary"]
    assert summary["valid_by_black_box_share"] >= 0.95 and summary["feasible_share"] == 1.0
    assert abs(namespace["u_cf"] - namespace["u"]) >= 0.5
    assert summary["distinct_counterfactuals"] > 3 * paper["distinct_counterfactuals"]
    assert paper["median_fidelity_gap"][0] > 10 * summary["median_fidelity_gap"][0]
    assert len(namespace["fig"].axes) >= 1 and len(namespace["fig2"].axes) >= 1


# ------------------------------------------------------------------------------- docking
def _docking_outputs(text: str, nb) -> None:
    assert "docking, view pose (x_berth, y_berth, psi_berth, u, v, r) -> 5 thruster commands, change mode" in text
    assert "surrogate: 312 leaves" in text
    assert "min_change         F_bow 2 N, F_port 5 N, alpha_port 0.3 rad, F_stbd 5 N, alpha_stbd 0.3 rad" in text
    defaults, paper = _summaries(text)
    assert _share(defaults, "valid: the black box shows the change") >= 0.9
    assert _share(defaults, "and hull clear") >= 0.9
    # the chosen explanation: the policy's five commands at both points, one changed by δ
    lines = text.splitlines()
    head = next(k for k, ln in enumerate(lines) if ln.split()[:3] == ["command", "policy", "at"])
    shown = 0
    for ln in lines[head + 1:head + 6]:
        a, a_cf, change, delta, _ = _numbers(ln)
        assert np.isclose(change, a_cf - a, atol=2e-3)
        shown += abs(change) >= delta
    assert shown >= 1
    assert re.search(r"the policy changes \w+", text)
    assert "hull at the counterfactual: clear" in text
    assert sum(ln.strip().startswith(("d_obs", "psi_obs")) and "(from the pose)" in ln for ln in lines) == 2
    # the defaults next to the paper's objective: valid, gap, support, hull clear, L1, distinct cf, states
    d = _row(text, "defaults (change)")
    p = _row(text, "paper (contrast)")
    assert len(d) == len(p) == 7
    assert d[6] == p[6]
    assert d[5] > 3 * p[5] and p[5] <= 5
    assert p[1] > 10 * d[1]
    assert len(_images(nb)) >= 3          # the chosen explanation, four defaults, four paper


def _docking_namespace(printed: str, namespace: dict) -> None:
    assert "states/s" in printed
    summary, paper = namespace["summary"], namespace["paper_summary"]
    assert summary["valid_by_black_box_share"] >= 0.9 and summary["collision_free_share"] >= 0.9
    a, a_cf = namespace["a"], namespace["a_cf"]
    assert np.any(np.abs(a_cf - a) >= np.asarray(namespace["DOCKING_MIN_CHANGE"]))
    assert summary["distinct_counterfactuals"] > 3 * paper["distinct_counterfactuals"]
    assert paper["median_fidelity_gap"][0] > 10 * summary["median_fidelity_gap"][0]
    for name in ("fig", "fig2", "fig3"):
        assert len(namespace[name].axes) >= 1


# ------------------------------------------------------------------------------ the tests
@dataclasses.dataclass(frozen=True)
class Notebook:
    name: str
    small: dict[str, str]                          # environment: the small sizes
    needles: tuple[str, ...]                       # in the code: the walkthrough's steps
    check_outputs: Callable[[str, dict], None]     # (outputs' text, executed notebook)
    check_namespace: Callable[[str, dict], None]   # (printed text, namespace)

    @property
    def path(self) -> Path:
        return NOTEBOOK_DIR / f"{self.name}.ipynb"


_COMMON = ("app.prepare(config)", "job.explain_kwargs", "summarise(", "job.summary_extra",
           "format_summary", "describe(", "plot_explanations", 'mode="contrast"', 'support="leaf"',
           "LMTCFE_NB_STATES")
NOTEBOOKS = [
    Notebook("pendulum", {"LMTCFE_NB_STATES": "64"},
             _COMMON + ('apps.get("pendulum")', "apps.load_pendulum", "policy(o[None])",
                        "tree.predict"),
             _pendulum_outputs, _pendulum_namespace),
    Notebook("docking", {"LMTCFE_NB_STATES": "48"},
             _COMMON + ('apps.get("docking")', "apps.load_docking", "DOCKING_MIN_CHANGE",
                        "policy(o[None])", "tree.predict", "view.to_observation",
                        "docking_pose_clearance", "view=view"),
             _docking_outputs, _docking_namespace),
]
_params = pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[n.name for n in NOTEBOOKS])


def _set_small(monkeypatch, notebook: Notebook) -> None:
    for k, v in notebook.small.items():
        monkeypatch.setenv(k, v)


@_params
def test_notebook_is_valid_and_has_the_walkthrough(notebook):
    """The committed notebook: its walkthrough's steps, executed in order, no errors, and its
    committed outputs (read without running it) hold the real results and figures."""
    nb = json.loads(notebook.path.read_text())
    assert nb["nbformat"] == 4
    code_cells = [c for c in nb["cells"] if c["cell_type"] == "code"]
    code = "\n".join("".join(c["source"]) for c in code_cells)
    for needle in notebook.needles:
        assert needle in code, needle
    assert sum(c["cell_type"] == "markdown" for c in nb["cells"]) >= 4
    assert [c.get("execution_count") for c in code_cells] == list(range(1, len(code_cells) + 1)), \
        "commit the notebook executed top to bottom"
    assert not any(out.get("output_type") == "error" for c in code_cells for out in c.get("outputs", []))
    notebook.check_outputs(_outputs_text(nb), nb)


@_params
@pytest.mark.skipif(not _has_nbclient(), reason="nbclient/ipykernel not installed")
def test_notebook_executes_with_nbclient(notebook, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    _set_small(monkeypatch, notebook)
    nb = nbformat.read(notebook.path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(notebook.path.parent)}}).execute()
    notebook.check_outputs(_outputs_text(nb), nb)


@_params
@pytest.mark.skipif(_has_nbclient(), reason="executed with nbclient above")
def test_notebook_code_cells_run_in_order(notebook, monkeypatch, tmp_path, capsys):
    """The same cells without a kernel: exec'd in one namespace."""
    _set_small(monkeypatch, notebook)
    monkeypatch.chdir(tmp_path)
    nb = json.loads(notebook.path.read_text())
    namespace: dict = {"__name__": "__notebook__"}
    for i, cell in enumerate(c for c in nb["cells"] if c["cell_type"] == "code"):
        exec(compile("".join(cell["source"]), f"<{notebook.name} cell {i}>", "exec"), namespace)
    notebook.check_namespace(capsys.readouterr().out, namespace)
