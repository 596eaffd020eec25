"""notebooks/pendulum.ipynb runs top to bottom at small sizes.

With nbclient, nbformat and ipykernel installed (the test extras) the notebook is executed
in a kernel as Jupyter would; without them its code cells are executed in order in one
namespace (a parameter cell reads the sizes from environment variables either way)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "pendulum.ipynb"
SMALL = {"LMTCFE_NB_STATES": "64", "LMTCFE_NB_EPISODES": "2"}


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


def test_notebook_is_valid_and_has_the_walkthrough():
    nb = json.loads(NOTEBOOK.read_text())
    assert nb["nbformat"] == 4
    code = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    for needle in ("PendulumEnv", "rollout_returns", "FidelityReport", 'mode in ("contrast", "target")',
                   "UnitCircle", "plot_explanations", "LMTCFE_NB_STATES"):
        assert needle in code, needle
    assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code"), \
        "commit the notebook without outputs"


@pytest.mark.skipif(not _has_nbclient(), reason="nbclient/ipykernel not installed")
def test_notebook_executes_with_nbclient(monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    for k, v in SMALL.items():
        monkeypatch.setenv(k, v)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    text = _outputs_text(nb)
    assert "64 on-policy states" in text and "states/s" in text and "infeasible" in text
    assert "with projection" in text and "without projection" in text
    table = {line[:38].strip(): line[38:].split()[0] for line in text.splitlines()
             if line.startswith(("xy, ", "theta, "))}
    assert table["xy, contrast, with projection"] == "0.00%" and table["theta, target"] == "0.00%"
    images = [out for cell in nb["cells"] for out in cell.get("outputs", [])
              if "image/png" in out.get("data", {})]
    assert len(images) >= 2


@pytest.mark.skipif(_has_nbclient(), reason="executed with nbclient above")
def test_notebook_code_cells_run_in_order(monkeypatch, tmp_path, capsys):
    """The same cells without a kernel: exec'd in one namespace."""
    for k, v in SMALL.items():
        monkeypatch.setenv(k, v)
    monkeypatch.chdir(tmp_path)
    nb = json.loads(NOTEBOOK.read_text())
    namespace: dict = {"__name__": "__notebook__"}
    for i, cell in enumerate(c for c in nb["cells"] if c["cell_type"] == "code"):
        exec(compile("".join(cell["source"]), f"<cell {i}>", "exec"), namespace)
    printed = capsys.readouterr().out
    assert "states/s" in printed
    rows = {label: infeasible for label, infeasible, _ in namespace["feasibility_table"]}
    assert rows["xy, contrast, with projection"] == 0.0 and rows["xy, target, with projection"] == 0.0
    assert rows["theta, contrast"] == 0.0 and rows["theta, target"] == 0.0
    assert len(namespace["fig"].axes) >= 1
