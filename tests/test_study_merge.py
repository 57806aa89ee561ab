"""Slices of one study, run apart and merged (``transfer.study.merge_results``, ``swimgait merge``), give the
records, hash and Table I of the whole study run at once; bad merges are refused and write nothing. A study
that overlaps finished ones takes their units over (``run_study(reuse=...)``, ``swimgait run --reuse``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from transfer.cli import app
from transfer.report import table1
from transfer.study import (
    ResultsError,
    ResultsStore,
    load_study,
    merge_results,
    plan_units,
    run_study,
    study_status,
)
from transfer.study._reuse import reuse_units

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"
TIMING = ["fit_seconds", "optimise_seconds", "episode_seconds"]
SETUPS = ["REAL-RAND/RAND", "REAL-RAND/SIM-FROM-SIM"]  # a target run and a shared simulated run per seed


def _run(base: Path, name: str, seeds: list[int]) -> Path:
    out = base / name
    study = load_study(SMOKE, overrides={"output": str(out), "seeds": seeds, "setups": SETUPS})
    run_study(study, progress=False, report=True)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("merge")
    return {"seed0": _run(base, "seed0", [0]), "seed1": _run(base, "seed1", [1]),
            "whole": _run(base, "whole", [0, 1])}


def _records(root: Path) -> pd.DataFrame:
    return ResultsStore(root).records().drop(columns=TIMING)


def test_merged_slices_equal_the_whole_study(runs: dict[str, Path], tmp_path: Path) -> None:
    out = merge_results([runs["seed1"], runs["seed0"]], tmp_path / "merged")
    merged, whole = ResultsStore(out), ResultsStore(runs["whole"])
    assert merged.study().hash() == whole.study().hash()
    assert merged.study().seeds == (0, 1)
    pd.testing.assert_frame_equal(_records(out), _records(runs["whole"]))
    pd.testing.assert_frame_equal(table1(merged.records()).summary, table1(whole.records()).summary)
    assert (out / "report" / "table1.md").exists() and not (out / "units").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert [m["seeds"] for m in manifest["merged_from"]] == [[1], [0]]
    assert "===== slice" in (out / "run.log").read_text()
    # every report command reads it; merging again replaces the earlier merge
    res = CliRunner().invoke(app, ["table", str(out)])
    assert res.exit_code == 0, res.output
    status = study_status(out)  # no units/ folder: judged by the records
    assert status["done"].all() and len(status) == len(plan_units(whole.study()))
    slices = [str(runs["seed0"]), str(runs["seed1"])]
    res = CliRunner().invoke(app, ["merge", *slices, "-o", str(out), "--units"])
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in (out / "units").iterdir())
    assert "seeds [0, 1]" in res.output
    assert names == sorted(p.name for p in (runs["whole"] / "units").iterdir())


def test_nothing_runs_into_a_merged_directory(runs: dict[str, Path], tmp_path: Path) -> None:
    out = merge_results([runs["seed0"], runs["seed1"]], tmp_path / "merged", report=False)
    before = sorted(p.name for p in out.iterdir())
    study = load_study(SMOKE, overrides={"output": str(out), "seeds": [0, 1], "setups": SETUPS})
    with pytest.raises(ResultsError, match="is a merge of 2 slices"):
        run_study(study, progress=False)
    assert sorted(p.name for p in out.iterdir()) == before
    with pytest.raises(ResultsError, match="itself a merge"):
        merge_results([out], tmp_path / "again")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_bad_merges_are_refused_and_write_nothing(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "merged"
    with pytest.raises(ResultsError, match="two slices"):
        merge_results([runs["seed0"], _copy(runs["seed0"], tmp_path / "again0")], out)
    other = _copy(runs["seed1"], tmp_path / "other")
    data = yaml.safe_load((other / "study.yaml").read_text())
    data["learning"]["target_iterations"] = 3
    (other / "study.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ResultsError, match=r"different studies .*learning.target_iterations: 2 against 3"):
        merge_results([runs["seed0"], other], out)
    unfinished = _copy(runs["seed1"], tmp_path / "unfinished")
    (unfinished / "units" / "target_REAL-RAND__RAND_task1_seed1" / "done.json").unlink()
    with pytest.raises(ResultsError, match="not finished: 1 of its .* units .*swimgait run --resume"):
        merge_results([runs["seed0"], unfinished], out)
    # a slice committed without its units/ folder is judged by its records
    short = _copy(runs["seed1"], tmp_path / "short")
    shutil.rmtree(short / "units")
    rec = pd.read_parquet(short / "records.parquet")
    rec[(rec["kind"] != "target") | (rec["iteration"] < 2)].to_parquet(short / "records.parquet")
    with pytest.raises(ResultsError, match="not finished"):
        merge_results([runs["seed0"], short], out)
    status = study_status(short).set_index("unit")["done"]
    assert not status["target_REAL-RAND__RAND_task1_seed1"] and status["target-rand_task1_seed1"]
    assert not out.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    res = CliRunner().invoke(app, ["merge", str(runs["seed0"]), str(runs["seed1"]), "-o", str(kept)])
    assert res.exit_code == 2 and "not a merge" in res.output
    assert [p.name for p in kept.iterdir()] == ["notes.txt"]


def test_a_slice_without_units_merges_from_its_records(runs: dict[str, Path], tmp_path: Path) -> None:
    bare = _copy(runs["seed1"], tmp_path / "bare")
    shutil.rmtree(bare / "units")
    out = merge_results([runs["seed0"], bare], tmp_path / "merged", report=False)
    pd.testing.assert_frame_equal(_records(out), _records(runs["whole"]))


def test_a_study_takes_over_the_units_another_computed(runs: dict[str, Path], tmp_path: Path) -> None:
    """A study with one more setup than the slices copies their units in (``--reuse``) and runs only the new
    setup's; the copied units' records are the ones the whole study computed."""
    more = [*SETUPS, "SIM-ALL/SIM-FROM-SIM"]
    study = load_study(SMOKE, overrides={"output": str(tmp_path / "more"), "seeds": [0, 1], "setups": more})
    run = run_study(study, progress=False, reuse=[runs["seed0"], runs["seed1"]])
    whole = ResultsStore(runs["whole"]).records()
    assert set(run.reused) == set(whole["unit"]) and len(run.reused) == 10
    assert sorted(run.completed) == ["target_SIM-ALL__SIM-FROM-SIM_task1_seed0",
                                     "target_SIM-ALL__SIM-FROM-SIM_task1_seed1"]
    assert {str(p) for p in run.reused.values()} == {str(runs["seed0"]), str(runs["seed1"])}
    rec = ResultsStore(run.results).records().drop(columns=TIMING)
    pd.testing.assert_frame_equal(rec[rec["unit"].isin(set(whole["unit"]))].reset_index(drop=True),
                                  _records(runs["whole"]))
    log = (run.results / "run.log").read_text()
    assert "reuse: unit target_REAL-RAND__RAND_task1_seed1 copied from" in log


def test_units_of_another_computation_are_not_taken(runs: dict[str, Path], tmp_path: Path) -> None:
    other = load_study(SMOKE, overrides={"seeds": [0], "setups": SETUPS, "learning.target_iterations": 3})
    store = ResultsStore(tmp_path / "other")
    assert reuse_units(other, store, [runs["seed0"]]) == {}
    assert not (tmp_path / "other").exists()
    with pytest.raises(ResultsError, match="not a directory"):
        reuse_units(other, store, [tmp_path / "missing"])


def test_table1s_tabula_rasa_units_are_the_seven_tasks_units_on_real() -> None:
    """``studies/table1.yaml`` and ``studies/seven_tasks.yaml`` on the ``real`` target (as
    ``bench/seven_tasks.py`` runs it) compute the same REAL-RAND/RAND units, so either reuses the other's;
    on another target, or with another learner, they do not."""
    from transfer.study._reuse import _unit_identity

    table = load_study(ROOT / "studies" / "table1.yaml")
    seven = load_study(ROOT / "studies" / "seven_tasks.yaml", overrides={"target.profile": "real"})
    assert all(_unit_identity(table, t) == _unit_identity(seven, t) for t in table.tasks)
    source = seven.with_overrides({"target.profile": "identical"})
    assert _unit_identity(table, 1) != _unit_identity(source, 1)
    other = seven.with_overrides({"learning.bootstrap_hold": 12})
    assert _unit_identity(table, 1) != _unit_identity(other, 1)
    longer = table.with_overrides({"robot.episode_length": 30})
    assert _unit_identity(longer, 1) != _unit_identity(seven, 1)
