"""The notebooks in notebooks/ run top to bottom at small sizes.

With nbclient, nbformat and ipykernel installed (the test extras) a notebook is executed
in a kernel as Jupyter would; without them its code cells are executed in order in one
namespace (a parameter cell reads the sizes from environment variables either way).

Every notebook gets the same three tests, parametrised over :data:`NOTEBOOKS`: it is a
valid notebook with its walkthrough and no committed outputs; executed with nbclient, its
outputs hold the real results; its code cells run without a kernel."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"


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
            parts.append(out.get("text", ""))
            parts.append(str(out.get("data", {}).get("text/plain", "")))
    return "\n".join(parts)


def _images(nb) -> list:
    return [out for cell in nb["cells"] for out in cell.get("outputs", [])
            if "image/png" in out.get("data", {})]


# ------------------------------------------------------------------------------ pendulum
def _pendulum_outputs(text: str, nb) -> None:
    assert "64 on-policy states" in text and "states/s" in text and "infeasible" in text
    assert "with projection" in text and "without projection" in text
    table = {line[:38].strip(): line[38:].split()[0] for line in text.splitlines()
             if line.startswith(("xy, ", "theta, "))}
    assert table["xy, contrast, with projection"] == "0.00%" and table["theta, target"] == "0.00%"
    assert len(_images(nb)) >= 2


def _pendulum_namespace(printed: str, namespace: dict) -> None:
    assert "states/s" in printed
    rows = {label: infeasible for label, infeasible, _ in namespace["feasibility_table"]}
    assert rows["xy, contrast, with projection"] == 0.0 and rows["xy, target, with projection"] == 0.0
    assert rows["theta, contrast"] == 0.0 and rows["theta, target"] == 0.0
    assert len(namespace["fig"].axes) >= 1


# ------------------------------------------------------------------------------- docking
DOCKING_ROWS = ("contrast", "target", "contrast, d_obs, psi_obs immutable",
                "target, d_obs, psi_obs immutable")


def _docking_outputs(text: str, nb) -> None:
    assert "shipped evaluation, trained policy over 500 episodes: success 99.0%, collision 1.0%" in text
    fresh = re.search(r"fresh evaluation over 4 episodes .*: success ([\d.]+)%, collision ([\d.]+)%", text)
    assert fresh, "the fresh evaluation's line"
    assert float(fresh.group(1)) + float(fresh.group(2)) <= 100.0
    assert "32 on-policy states" in text and "Fidelity on 32 held-out states (312 leaves" in text
    assert text.count("states/s") >= 4 and "pose-consistent" in text
    # the per-configuration summary: every row with its states/s and shares
    table = {}
    for line in text.splitlines():
        label = line[:40].strip()
        if label in DOCKING_ROWS and "%" in line:
            rate, explained, met, *_ = line[40:].split()
            table[label] = (float(rate.replace(",", "")), explained, met)
    assert set(table) == set(DOCKING_ROWS), table
    assert all(rate > 0 for rate, _, _ in table.values())
    assert table["contrast"][2] == "n/a" and table["target"][2].endswith("%")
    # with the obstacle observations immutable they do not change (the summaries' mean |dx|)
    blocks = text.split("--- ")[1:]
    immutable = [b for b in blocks if b.startswith(("contrast, d_obs", "target, d_obs"))]
    assert len(immutable) == 2 and all("d_obs 0 m, psi_obs 0 rad" in b for b in immutable)
    # the Fig. 3-style change tables: 8 state rows, 5 action rows, the target in target mode
    assert "contrast mode, state" in text and "target mode, state" in text
    assert sum(line.startswith("state ") for line in text.splitlines()) >= 16
    assert sum(line.startswith("action  F_bow") for line in text.splitlines()) == 2
    # the pose projection: every counterfactual pose-consistent
    pose_line = next(line for line in text.splitlines() if "corrected, pose-consistent" in line)
    assert pose_line.rstrip().endswith("pose-consistent 100.0%"), pose_line
    assert len(_images(nb)) >= 3          # the harbour and two explanation figures


def _docking_namespace(printed: str, namespace: dict) -> None:
    assert "states/s" in printed and "pose-consistent" in printed
    rows = {row[0]: row for row in namespace["explanation_table"]}
    assert set(rows) == set(DOCKING_ROWS)
    assert all(row[1] > 0 and 0.0 <= row[2] <= 1.0 for row in rows.values())
    assert rows["contrast"][3] is None and 0.0 <= rows["target"][3] <= 1.0
    states = namespace["states"]
    for mode in ("contrast", "target"):
        r = namespace["results"][mode, True]
        valid = np.asarray(r.valid[:, 0])
        np.testing.assert_array_equal(np.asarray(r.x_cf[:, 0, 3:5])[valid], states[valid, 3:5])
    corrections = {label: (met, pose) for label, _, met, pose in namespace["correction_table"]}
    assert corrections["corrected, pose-consistent"][1] == 1.0
    assert corrections["corrected, target rounds"][0] >= corrections["corrected"][0]
    assert len(namespace["fig"].axes) >= 1 and len(namespace["fig2"].axes) >= 1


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


NOTEBOOKS = [
    Notebook("pendulum", {"LMTCFE_NB_STATES": "64", "LMTCFE_NB_EPISODES": "2"},
             ("PendulumEnv", "rollout_returns", "FidelityReport", 'mode in ("contrast", "target")',
              "UnitCircle", "plot_explanations", "LMTCFE_NB_STATES"),
             _pendulum_outputs, _pendulum_namespace),
    Notebook("docking", {"LMTCFE_NB_STATES": "32", "LMTCFE_NB_EPISODES": "4"},
             ('envs.make("docking")', "docking.evaluate", 'load_evaluation("docking")',
              "docking_sampler", "FidelityReport", 'mode in ("contrast", "target")',
              "docking_targets", "immutable in (None, [3, 4])", "docking_pose_feasibility",
              "change_rows", "format_change_table", "plot_explanations", "LMTCFE_NB_STATES",
              "correction_rounds=4", "target_rounds=16", "DockingPose",
              "LMTCFE_NB_EPISODES"),
             _docking_outputs, _docking_namespace),
]
_params = pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[n.name for n in NOTEBOOKS])


def _set_small(monkeypatch, notebook: Notebook) -> None:
    for k, v in notebook.small.items():
        monkeypatch.setenv(k, v)


@_params
def test_notebook_is_valid_and_has_the_walkthrough(notebook):
    nb = json.loads(notebook.path.read_text())
    assert nb["nbformat"] == 4
    code = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    for needle in notebook.needles:
        assert needle in code, needle
    assert sum(c["cell_type"] == "markdown" for c in nb["cells"]) >= 4
    assert all(not c.get("outputs") and c.get("execution_count") is None
               for c in nb["cells"] if c["cell_type"] == "code"), "commit the notebook without outputs"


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
