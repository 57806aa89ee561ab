"""The results directory and the executors, without learning (fast)."""

from __future__ import annotations

import os
from concurrent.futures import wait
from pathlib import Path

import pandas as pd
import pytest

from transfer.study import ResultsError, ResultsStore, make_executor, study_from_yaml
from transfer.study._executors import probe
from transfer.study._store import atomic_write, write_parquet


def test_claim_new_then_resume(tmp_path: Path) -> None:
    study = study_from_yaml("tasks: [1]\nseeds: 1")
    store = ResultsStore(tmp_path / "r")
    assert store.claim(study.hash(), study.to_yaml(), study.name) is False
    assert (tmp_path / "r" / "study.yaml").read_text() == study.to_yaml()
    assert store.claim(study.hash(), study.to_yaml(), study.name) is True  # same study: resume


def test_another_study_is_refused_and_nothing_changes(tmp_path: Path) -> None:
    a = study_from_yaml("tasks: [1]\nseeds: 1")
    b = study_from_yaml("tasks: [1]\nseeds: 2")
    store = ResultsStore(tmp_path / "r")
    store.claim(a.hash(), a.to_yaml(), "a")
    before = {p: p.read_bytes() for p in (tmp_path / "r").iterdir()}
    with pytest.raises(ResultsError, match="holds another study") as info:
        store.claim(b.hash(), b.to_yaml(), "b")
    assert "--output" in str(info.value)
    assert {p: p.read_bytes() for p in (tmp_path / "r").iterdir()} == before


def test_foreign_directory_is_refused(tmp_path: Path) -> None:
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "notes.txt").write_text("mine")
    study = study_from_yaml("tasks: [1]")
    with pytest.raises(ResultsError, match="not a swimgait results directory"):
        ResultsStore(tmp_path / "r").claim(study.hash(), study.to_yaml(), study.name)
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["notes.txt"]


def test_atomic_write_leaves_old_file_on_failure(tmp_path: Path) -> None:
    path = tmp_path / "x.parquet"
    write_parquet(path, pd.DataFrame({"a": [1, 2]}))

    def broken(p: Path) -> None:
        p.write_text("half")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(path, broken)
    assert pd.read_parquet(path)["a"].tolist() == [1, 2]
    assert [p.name for p in tmp_path.iterdir()] == ["x.parquet"]  # no temporary left behind


@pytest.mark.parametrize("kind", ["serial", "process", "ray"])
def test_executors_run_functions_with_one_thread(kind: str) -> None:
    if kind == "ray":
        pytest.importorskip("ray")
    ex = make_executor(kind, workers=2, threads_per_worker=1)
    try:
        futures = [ex.submit(probe, float(v)) for v in range(4)]
        wait(futures)
        out = [f.result() for f in futures]
    finally:
        ex.shutdown()
    assert [o["square"] for o in out] == [0.0, 1.0, 4.0, 9.0]
    assert all(o["threads"] == 1 for o in out)
    if kind == "process":
        assert all(o["pid"] != os.getpid() for o in out)


def test_unknown_executor_and_stray_address() -> None:
    from sim.errors import ConfigError

    with pytest.raises(ConfigError, match="valid executors"):
        make_executor("dask", 2)
    with pytest.raises(ConfigError, match="--executor ray"):
        make_executor("process", 2, address="ray://x:1")
