"""notebooks/analysis.ipynb runs top to bottom on the committed results and on a fresh smoke study (so it
cannot rot), writes its figures outside the results, and shows what the command line does not."""

from __future__ import annotations

from pathlib import Path

import pytest

from transfer.study import load_study, run_study

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "analysis.ipynb"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.getbasetemp() / "smoke-full"  # shared with the engine and CLI tests
    run_study(load_study(ROOT / "studies" / "smoke.yaml", overrides={"output": str(out)}), progress=False)
    return out


def _files(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def _execute(results: Path, figures: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("SWIMGAIT_RESULTS", str(results))
    monkeypatch.setenv("SWIMGAIT_FIGURES", str(figures))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    before = _files(results)
    client.execute()
    assert _files(results) == before, "the notebook wrote into the results directory"
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    return "".join(
        str(o.get("text", "")) + str(o.get("data", {}).get("text/markdown", ""))
        + str(o.get("data", {}).get("text/plain", ""))
        for o in outputs
    )


def test_the_notebook_runs_on_a_fresh_study(smoke: Path, tmp_path: Path, monkeypatch) -> None:
    text = _execute(smoke, tmp_path, monkeypatch)
    assert "Table I" in text and "REAL-RAND" in text
    assert "share_over_3" in text  # the model's calibration: predictions were recorded
    for name in ("learning_curves", "trajectories_task1", "setups_task1", "paired_differences",
                 "predicted_against_actual"):
        assert (tmp_path / f"{name}.png").exists(), name


@pytest.mark.parametrize("name", ["quickstart", "table1-reduced", "table1"])
def test_the_notebook_runs_on_the_committed_results(name: str, tmp_path: Path, monkeypatch) -> None:
    text = _execute(ROOT / "results" / name, tmp_path, monkeypatch)
    assert "Table I" in text and (tmp_path / "learning_curves.png").exists()
    # the calibration section, on the committed results/calibration/parametric
    assert "thrust_gain" in text and "% lower" in text and (tmp_path / "calibration_overlay.png").exists()
    if name == "table1-reduced":  # records only: it says what it cannot draw
        assert "keeps no episode logs" in text
