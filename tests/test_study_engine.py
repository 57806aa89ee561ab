"""The study engine end to end on the smoke study (studies/smoke.yaml): real swimmer, real PILCO.

One uninterrupted process-pool run is shared by the tests of this module; the others compare against it:
a run killed mid-way and resumed, a Ray run, and a single-robot run must all give identical records.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from transfer.report import table1
from transfer.study import (
    ResultsError,
    ResultsStore,
    StudyError,
    load_study,
    plan_units,
    resume_study,
    run_study,
    study_from_yaml,
)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"
TIMING = ["fit_seconds", "optimise_seconds", "episode_seconds"]


def smoke_results(tmp_path_factory: pytest.TempPathFactory, name: str = "smoke-full", **overrides) -> Path:
    """Run (or find, already finished) the smoke study in the session's temporary folder."""
    out = tmp_path_factory.getbasetemp() / name
    study = load_study(SMOKE, overrides={"output": str(out), **overrides})
    run_study(study, progress=False, report=True)
    return out


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return smoke_results(tmp_path_factory)


def _records(root: Path, like: Path | None = None) -> pd.DataFrame:
    """A results directory's records without wall times (only the units of ``like``, if given)."""
    rec = ResultsStore(root).records().drop(columns=TIMING)
    if like is not None:
        units = set(ResultsStore(like).records()["unit"])
        rec = rec[rec["unit"].isin(units)].reset_index(drop=True)
    return rec


def test_smoke_study_records_every_setup(full: Path) -> None:
    study = load_study(SMOKE)
    store = ResultsStore(full)
    units = plan_units(study)
    assert all(store.is_done(u.id) for u in units)
    rec = store.records()
    target = rec[rec["kind"] == "target"]
    n = study.learning.target_iterations
    for setup in study.setups:
        its = sorted(target.loc[target["setup"] == setup.name, "iteration"])
        # iteration 0 only for a non-random initial policy, then 1..N
        assert its == ([0] if setup.policy != "RAND" else []) + list(range(1, n + 1)), setup.name
    # shared simulated runs ran once per (task, seed), with their own iterations
    sims = rec[rec["kind"].isin(["sim-from-sim", "sim-from-real"])]
    planned_sims = {u.kind for u in units if u.kind.startswith("sim-")}
    assert set(sims["kind"]) == planned_sims
    assert (sims.groupby("kind")["iteration"].max() == study.learning.sim_iterations).all()
    assert (sims.groupby(["kind", "task", "seed"]).size() == study.learning.sim_iterations).all()
    # the outputs promised: episode logs, policies, GP data, checkpoints, report
    unit = store.unit_dir(units[-1].id)
    for name in ("records.parquet", "experience.parquet", "learner.ckpt", "done.json"):
        assert (unit / name).exists(), name
    assert sorted(p.name for p in (unit / "episodes").iterdir())[-1] == f"iter_{n:03d}.parquet"
    for sim in (u for u in units if u.kind.startswith("sim-")):
        assert (store.unit_dir(sim.id) / "policy.json").exists()
        assert (store.unit_dir(sim.id) / "gp").is_dir()
    for name in ("table1.md", "table1.csv", "table1_per_seed.csv", "learning_curves.png"):
        assert (full / "report" / name).exists(), name
    assert (full / "run.log").read_text().count("finished") >= len(units)
    assert target["episode_loss"].notna().all() and (target["episode_loss"] >= 0).all()


def test_every_learning_iteration_keeps_what_the_search_predicted(full: Path) -> None:
    from sim.robots import make_source_robot

    study = study_from_yaml((full / "study.yaml").read_text(), check_output=False)
    T = study.robot.episode_length
    names = list(make_source_robot().state_space.names)
    folders = sorted((full / "units").glob("target_*"))
    assert folders
    for folder in folders:
        for k in range(1, study.learning.target_iterations + 1):
            frame = pd.read_parquet(folder / "predictions" / f"iter_{k:03d}.parquet")
            assert list(frame["entry"].unique()) == names
            assert list(frame["step"].unique()) == list(range(T + 1)) and len(frame) == (T + 1) * len(names)
            assert (frame["sd"] >= 0).all() and frame["mean"].notna().all()
            assert (frame.loc[frame["step"] == T, "sd"] > 0).any()  # the prediction is uncertain


def test_rerun_skips_finished_work(full: Path) -> None:
    study = load_study(SMOKE, overrides={"output": str(full)})
    before = (full / "records.parquet").read_bytes()
    run = run_study(study, progress=False)
    assert run.completed == [] and len(run.skipped) == len(plan_units(study))
    assert _records(full).equals(pd.read_parquet(full / "records.parquet").drop(columns=TIMING))
    assert (full / "records.parquet").read_bytes() == before


def test_another_study_into_the_same_directory_is_refused(full: Path) -> None:
    other = load_study(SMOKE, overrides={"output": str(full), "learning.target_iterations": 3})
    before = {p: p.stat().st_mtime_ns for p in full.rglob("*") if p.is_file()}
    with pytest.raises(ResultsError, match="holds another study"):
        run_study(other, progress=False)
    after = {p: p.stat().st_mtime_ns for p in full.rglob("*") if p.is_file()}
    assert before == after


def _wait_for_target_iteration(root: Path, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    """Wait until some target learning run has recorded an iteration but the study is not finished."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the study finished (rc {proc.returncode}) before it could be killed")
        for prog in (root / "units").glob("target_*/progress.json"):
            try:
                done = int(prog.read_text().split('"done":')[1].split(",")[0])
            except (IndexError, ValueError, OSError):
                continue
            if done >= 1 and not (prog.parent / "done.json").exists():
                return
        time.sleep(0.05)
    raise AssertionError("no target iteration appeared in time")


@pytest.mark.slow
def test_kill_and_resume_gives_the_same_table(full: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "transfer.cli",
        "run",
        str(SMOKE),
        "--output",
        str(out),
        "--no-progress",
        "--no-report",
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        _wait_for_target_iteration(out, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the engine and its workers, at once, mid-iteration
        proc.wait()
    study = load_study(SMOKE)
    store = ResultsStore(out)
    assert not all(store.is_done(u.id) for u in plan_units(study)), "the kill came too late"
    run = resume_study(out, progress=False)
    assert run.skipped, "finished units must not run again"
    got, want = _records(out), _records(full)
    pd.testing.assert_frame_equal(got, want)
    pd.testing.assert_frame_equal(
        table1(store.records()).summary, table1(ResultsStore(full).records()).summary
    )


@pytest.mark.slow
def test_ray_gives_the_same_records_as_the_process_pool(full: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    # tabula rasa and MIXED-ALL/SIM-FROM-REAL: random, simulated and target units, and an iteration 0
    out = tmp_path / "ray"
    study = load_study(SMOKE, overrides={"output": str(out), "setups": [1, 6]})
    run_study(study, executor="ray", workers=2, progress=False)
    assert len(_records(out)) > 0
    pd.testing.assert_frame_equal(_records(out), _records(full, like=out))


@pytest.mark.slow
def test_a_local_ray_cluster_gets_time_to_start_on_a_busy_machine(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ray's own 30 s wait for its GCS server to start fails on a loaded 2-core machine: a local cluster
    gets ``LOCAL_START_WAIT_S``, an explicit setting in the environment wins, a remote one is left alone."""
    from transfer._ray import LOCAL_START_WAIT_S, init_ray

    calls: list[dict] = []

    class Recorder:  # stands in for the ray module: records what init is given
        @staticmethod
        def init(**kwargs) -> None:
            calls.append({**kwargs, "wait": os.environ.get("RAY_gcs_server_port_wait_time_s")})

    monkeypatch.setenv("RAY_gcs_server_port_wait_time_s", "0")  # (so the test's end restores the original)
    monkeypatch.delenv("RAY_gcs_server_port_wait_time_s")
    init_ray(Recorder, "10.0.0.1:6379", 2)
    assert calls[-1]["wait"] is None and calls[-1]["num_cpus"] is None
    init_ray(Recorder, None, 2)
    assert calls[-1]["wait"] == str(LOCAL_START_WAIT_S) and calls[-1]["num_cpus"] == 2
    monkeypatch.setenv("RAY_gcs_server_port_wait_time_s", "300")
    init_ray(Recorder, None, 2)
    assert calls[-1]["wait"] == "300"


def test_a_local_ray_cluster_that_fails_to_start_is_tried_once_more() -> None:
    """A local start that fails (on a loaded machine Ray's GCS server once never wrote its port file) is
    shut down and tried again; a second failure is raised, and a remote cluster's error is never retried."""
    from transfer._ray import LOCAL_START_TRIES, init_ray

    class FlakyRay:  # stands in for the ray module: its first ``fails`` starts raise
        def __init__(self, fails: int, error: type[Exception] = RuntimeError) -> None:
            self.fails, self.inits, self.shutdowns, self.error = fails, 0, 0, error

        def init(self, **kwargs) -> None:
            self.inits += 1
            if self.inits <= self.fails:
                raise self.error("Timed out waiting for file gcs_server_port")

        def shutdown(self) -> None:
            self.shutdowns += 1

    once = FlakyRay(fails=1)
    init_ray(once, None, 2)
    assert (once.inits, once.shutdowns) == (2, 1)
    raylet = FlakyRay(fails=1, error=Exception)  # "The current node timed out during startup"
    init_ray(raylet, None, 2)
    assert (raylet.inits, raylet.shutdowns) == (2, 1)
    always = FlakyRay(fails=LOCAL_START_TRIES)
    with pytest.raises(RuntimeError, match="gcs_server_port"):
        init_ray(always, None, 2)
    assert always.inits == LOCAL_START_TRIES
    remote = FlakyRay(fails=1)
    with pytest.raises(RuntimeError):
        init_ray(remote, "10.0.0.1:6379", 2)
    assert remote.inits == 1


def test_single_robot_mode_queues_target_episodes(full: Path, tmp_path: Path) -> None:
    from transfer.report import robot_utilisation

    out = tmp_path / "one-robot"
    study = load_study(SMOKE, overrides={"output": str(out), "target.single_robot": True, "setups": [1, 4]})
    run_study(study, progress=False)
    pd.testing.assert_frame_equal(_records(out), _records(full, like=out))
    log = pd.read_parquet(out / "robot.parquet")
    n_target_episodes = int((ResultsStore(out).records()["domain"] == "target").sum())
    assert len(log) == n_target_episodes
    spans = log.sort_values("start")[["start", "end"]].to_numpy()
    assert (spans[1:, 0] >= spans[:-1, 1]).all(), "the one robot ran two episodes at once"
    util = robot_utilisation(out)
    assert util is not None and 0 < util["utilisation"] <= 1 and util["episodes"] == n_target_episodes


def test_a_tasks_own_learning_options_reach_only_its_units(tmp_path: Path) -> None:
    """``task_learning`` changes the learner of its task's units and nothing else: the task's random
    episodes are drawn its way, the other task's are the plain study's, which ``--reuse`` then takes over."""
    import numpy as np

    from sim.logs import read_episodes
    from sim.plc import plc_command_space
    from transfer.study._reuse import reuse_units

    base = {"setups": ["REAL-RAND/RAND"], "tasks": [1, 2], "target.profile": "real"}
    own = load_study(SMOKE, overrides={**base, "output": str(tmp_path / "own"),
                                       "task_learning": {2: {"bootstrap_commands": "binary"}}})
    run_study(own, progress=False)
    space = plc_command_space(own.robot.active_flippers)

    def commands(task: int) -> np.ndarray:
        folder = tmp_path / "own" / "units" / f"target-rand_task{task}_seed0"
        return np.concatenate([e.commands for e in read_episodes(folder / "episodes.parquet")])

    two, one = commands(2), commands(1)
    assert np.all((two == space.low) | (two == space.high))  # binary: every entry at a bound
    assert not np.any((one == space.low) | (one == space.high))  # uniform within the bounds
    plain = load_study(SMOKE, overrides={**base, "output": str(tmp_path / "plain")})
    taken = reuse_units(plain, ResultsStore(tmp_path / "plain"), [tmp_path / "own"])
    assert set(taken) == {u.id for u in plan_units(plain) if u.task == 1} and len(taken) == 2


def test_failing_unit_is_reported_and_others_kept(tmp_path: Path) -> None:
    out = tmp_path / "fail"
    study = load_study(
        SMOKE,
        overrides={
            "output": str(out),
            "setups": ["REAL-RAND/RAND"],
            "target.profile": "real",
            "target.overrides": {"sensor_overrides": {"latency": 5.0}},
        },
    )
    with pytest.raises(StudyError, match="failed") as info:
        run_study(study, progress=False)
    assert "target-rand_task1_seed0" in str(info.value)
    assert "latency" in (out / "units" / "target-rand_task1_seed0" / "error.txt").read_text()
    assert "skipped" in (out / "run.log").read_text()


def test_missing_robot_factory_fails_before_writing(tmp_path: Path) -> None:
    from sim.errors import ConfigError

    out = tmp_path / "imp"
    study = load_study(SMOKE, overrides={"output": str(out), "target": {"import": "no_such_module:make"}})
    with pytest.raises(ConfigError, match="no_such_module"):
        run_study(study, progress=False, allow_import=True)
    assert not out.exists()
