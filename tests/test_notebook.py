"""notebooks/analysis.ipynb runs top to bottom on a small results directory (so it cannot rot)."""

from __future__ import annotations

from pathlib import Path

import pytest

from transfer.study import load_study, run_study

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "analysis.ipynb"


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.getbasetemp() / "smoke-full"  # shared with the engine and CLI tests
    run_study(load_study(ROOT / "studies" / "smoke.yaml", overrides={"output": str(out)}), progress=False)
    return out


def test_analysis_notebook_executes(results: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("SWIMGAIT_RESULTS", str(results))
    monkeypatch.setenv("SWIMGAIT_FIGURES", str(tmp_path))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(str(o.get("data", {}).get("text/markdown", "")) for o in outputs)
    assert "Table I" in text and "REAL-RAND" in text
    assert (tmp_path / "learning_curves.png").exists()
    assert (tmp_path / "trajectories_task1.png").exists()
