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
    from transfer.study._reuse import unit_identity

    table = load_study(ROOT / "studies" / "table1.yaml")
    seven = load_study(ROOT / "studies" / "seven_tasks.yaml", overrides={"target.profile": "real"})
    assert all(unit_identity(table, t) == unit_identity(seven, t) for t in table.tasks)
    source = seven.with_overrides({"target.profile": "identical"})
    assert unit_identity(table, 1) != unit_identity(source, 1)
    other = seven.with_overrides({"learning.bootstrap_hold": 12})
    assert unit_identity(table, 1) != unit_identity(other, 1)
    longer = table.with_overrides({"robot.episode_length": 30})
    assert unit_identity(longer, 1) != unit_identity(seven, 1)


@pytest.fixture(scope="module")
def more_setups(runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A slice of one more setup over both seeds, run apart from the slices of the first two setups."""
    out = tmp_path_factory.mktemp("setups") / "sim-all"
    study = load_study(SMOKE, overrides={"output": str(out), "seeds": [0, 1],
                                         "setups": ["SIM-ALL/SIM-FROM-SIM"]})
    run_study(study, progress=False, report=False)
    return out


def test_slices_of_other_setups_merge_into_the_union(runs: dict[str, Path], more_setups: Path,
                                                     tmp_path: Path) -> None:
    """Slices that differ in their setups merge: each target run from its slice, each shared unit (random
    episodes, simulated runs) from the first slice that has it, with the others' copies compared."""
    out = merge_results([runs["seed0"], runs["seed1"], more_setups], tmp_path / "merged", report=False)
    more = [*SETUPS, "SIM-ALL/SIM-FROM-SIM"]
    whole = load_study(SMOKE, overrides={"seeds": [0, 1], "setups": more})
    merged = ResultsStore(out)
    assert merged.study().hash() == whole.hash()
    assert [s.name for s in merged.study().setups] == more
    rec = _records(out)
    assert set(rec["unit"]) == {u.id for u in plan_units(whole)}
    new = rec[rec["setup"] == "SIM-ALL/SIM-FROM-SIM"].reset_index(drop=True)
    theirs = _records(more_setups)
    theirs = theirs[theirs["setup"] == "SIM-ALL/SIM-FROM-SIM"].reset_index(drop=True)
    pd.testing.assert_frame_equal(new, theirs)
    pd.testing.assert_frame_equal(rec[rec["unit"].isin(set(_records(runs["whole"])["unit"]))]
                                  .reset_index(drop=True), _records(runs["whole"]))
    manifest = json.loads((out / "manifest.json").read_text())
    shared = {s["unit"]: s for s in manifest["shared"]}
    assert set(shared) == {"sim-from-sim_task1_seed0", "sim-from-sim_task1_seed1",
                           "source-rand_task1_seed0", "source-rand_task1_seed1"}
    assert all(s["records_agree"] and s["also_in"] == [str(more_setups)] for s in shared.values())
    assert shared["sim-from-sim_task1_seed1"]["taken_from"] == str(runs["seed1"])


def test_a_shared_unit_with_other_records_is_named(runs: dict[str, Path], more_setups: Path,
                                                   tmp_path: Path) -> None:
    """Another CPU's round-off gives a shared simulated run other records: the merge keeps the first slice's
    and says which units differ."""
    other = _copy(more_setups, tmp_path / "other-cpu")
    rec = pd.read_parquet(other / "records.parquet")
    rec.loc[rec["unit"] == "sim-from-sim_task1_seed0", "episode_loss"] += 1e-9
    rec.to_parquet(other / "records.parquet")
    res = CliRunner().invoke(app, ["merge", str(runs["seed0"]), str(runs["seed1"]), str(other),
                                   "-o", str(tmp_path / "merged")])
    assert res.exit_code == 0, res.output
    assert "note: 1 shared unit(s) have other records" in res.output
    assert "sim-from-sim_task1_seed0" in res.output
    manifest = json.loads((tmp_path / "merged" / "manifest.json").read_text())
    agree = {s["unit"]: s["records_agree"] for s in manifest["shared"]}
    assert agree["sim-from-sim_task1_seed0"] is False and agree["sim-from-sim_task1_seed1"] is True
    merged = pd.read_parquet(tmp_path / "merged" / "records.parquet")
    kept = merged[merged["unit"] == "sim-from-sim_task1_seed0"]["episode_loss"].to_numpy()
    first = _records(runs["seed0"])
    assert (kept == first[first["unit"] == "sim-from-sim_task1_seed0"]["episode_loss"].to_numpy()).all()


def test_a_merge_into_a_named_study_takes_its_units_from_other_studies(runs: dict[str, Path], tmp_path: Path,
                                                                       ) -> None:
    """``--study``: the merge is the named study; slices of other studies give the units they compute the
    same way, the rest of theirs is left out; a slice that computes them otherwise, or gives nothing, is
    refused and nothing is written."""
    named = tmp_path / "tabula-rasa.yaml"
    data = yaml.safe_load(SMOKE.read_text())
    data.update(name="tabula_rasa", setups=["REAL-RAND/RAND"], seeds=[0, 1])
    named.write_text(yaml.safe_dump(data))
    out = tmp_path / "merged"
    res = CliRunner().invoke(app, ["merge", str(runs["seed0"]), str(runs["seed1"]), "-o", str(out),
                                   "--study", str(named)])
    assert res.exit_code == 0, res.output
    study = load_study(named)
    merged = ResultsStore(out)
    assert merged.study().name == "tabula_rasa" and merged.study().hash() == study.hash()
    assert set(_records(out)["unit"]) == {u.id for u in plan_units(study)}
    manifest = json.loads((out / "manifest.json").read_text())
    # each seed's REAL-RAND/SIM-FROM-SIM run, and the simulated run and random episodes it alone reads
    assert [m["units_left_out"] for m in manifest["merged_from"]] == [3, 3]
    with pytest.raises(ResultsError, match=r"task 1's units differently .*target_iterations: 3 against 2"):
        merge_results([runs["seed0"]], tmp_path / "other", study=study.with_overrides(
            {"learning.target_iterations": 3, "seeds": [0]}))
    with pytest.raises(ResultsError, match="has none of the merged study's units"):
        merge_results([runs["seed0"], runs["seed1"]], tmp_path / "other", study=study.with_overrides(
            {"seeds": [0]}))
    with pytest.raises(ResultsError, match=r"leave 2 unit\(s\) .* e.g. target-rand_task1_seed1"):
        merge_results([runs["seed0"]], tmp_path / "other", study=study)
    assert not (tmp_path / "other").exists()
    res = CliRunner().invoke(app, ["merge", str(runs["seed0"]), "-o", str(tmp_path / "other"),
                                   "--set", "seeds=[0]"])
    assert res.exit_code == 2 and "give --study FILE" in res.output
