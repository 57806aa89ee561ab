"""The calibration search: it recovers known parameters, reproduces itself, resumes exactly after a kill,
stops on patience, and flags logs that no setting fits."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest

from sim.robots import make_target_robot
from transfer.calibration import (
    CalibrationConfig,
    build_problem,
    calibrate,
    calibration_from_yaml,
    collect_logs,
)
from transfer.calibration._executors import Executor
from transfer.calibration._problem import CalibrationProblem
from transfer.calibration._search import run_search

ROOT = Path(__file__).resolve().parents[1]
TRUE = {"thrust_gain": 0.27, "added_inertia_roll": 0.5}
"""Known changes of two parameters the logs inform (the `parametric` profile's values)."""

RECOVER = """
parameters:
  thrust_gain: [0.1, 1.0]
  added_inertia_roll: [0.05, 0.8]
search: {sampler: cmaes, seed: 3, trials: 72, batch_size: 6}
held_out: 1
"""
"""Started at the source, this seed's search was still improving at 48 trials (0.65 of the true values'
held-out reduction); at 72 it has converged. Over sampler seeds 0-7 at 72 trials, 6 reach 0.9 and all 8
are within 7.5 % of TRUE (docs/calibration.md, "Where CMA-ES starts")."""

SMALL = """
parameters:
  thrust_gain: [0.1, 1.0]
  servo_gain: [10.0, 80.0]
search: {trials: 16, batch_size: 4, startup_trials: 4, seed: 7}
held_out: 1
"""


@pytest.fixture(scope="module")
def known_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four 10-period episodes of the source with TRUE changed (and the source's sensors)."""
    folder = tmp_path_factory.mktemp("known")
    collect_logs(make_target_robot("identical", hydro_overrides=TRUE), 4, folder, length=10, seed=11)
    return folder / "episodes.parquet"


def test_known_parameters_are_recovered_and_the_held_out_error_falls(
    known_logs: Path, tmp_path: Path
) -> None:
    result = calibrate(known_logs, calibration_from_yaml(RECOVER), tmp_path / "cal")
    a = result.analysis
    for name, value in TRUE.items():
        assert a.identifiable[name], a.rise
        assert abs(a.estimate[name] - value) <= 0.1 * value, (name, a.estimate)
    # on the held-out episode the calibration removes at least 90 % of the error the true values remove
    # (what is left at the truth is sensor noise and the attitude estimator's slow errors)
    truth = result.problem.evaluate([TRUE], result.problem.held_out).objective[0]
    before, after = a.heldout_before.mean(), a.heldout_after.mean()
    assert before - after >= 0.9 * (before - truth), (before, after, truth)
    assert not any(w.startswith("misspecification") for w in a.warnings), a.warnings
    report = (tmp_path / "cal" / "report.md").read_text()
    assert "| thrust_gain | N/(rad*Hz) |" in report and "Held-out error reduction" in report
    for name in ("calibrated.yaml", "params.csv", "heldout.csv", "overlay.png", "overlay.csv", "trials.csv"):
        assert (tmp_path / "cal" / name).stat().st_size > 0


def test_a_structurally_different_target_triggers_the_misspecification_warning(tmp_path: Path) -> None:
    collect_logs("real", 3, tmp_path / "logs", length=6, seed=0)
    result = calibrate(tmp_path / "logs", calibration_from_yaml(SMALL.replace("trials: 16", "trials: 8")),
                       tmp_path / "cal")
    warning = [w for w in result.analysis.warnings if w.startswith("misspecification")]
    assert warning, result.analysis.warnings
    assert "x sensor noise" not in warning[0] and "in units of each signal's sensor noise" in warning[0]
    worst = max(result.analysis.signals_after.values())
    assert worst > 3.0 and f"{worst:.1f}x" in warning[0]


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 8-period episodes of the same robot (the search's mechanics, not its accuracy)."""
    folder = tmp_path_factory.mktemp("short")
    collect_logs(make_target_robot("identical", hydro_overrides=TRUE), 3, folder, length=8, seed=5)
    return folder / "episodes.parquet"


def _problem(known_logs: Path, text: str = SMALL) -> tuple[CalibrationConfig, CalibrationProblem]:
    config = calibration_from_yaml(text)
    return config, build_problem(config, [known_logs])


def _params(storage: str) -> list[tuple[int, str, dict]]:
    study = optuna.load_study(study_name="calibration", storage=storage)
    return [(t.number, t.state.name, t.params) for t in study.trials]


def test_an_interrupted_batch_resumes_with_the_same_trials(short_logs: Path, tmp_path: Path) -> None:
    config, problem = _problem(short_logs, SMALL.replace("trials: 16", "trials: 12"))
    whole = f"sqlite:///{tmp_path / 'whole.db'}"
    run_search(problem, config.search, whole, Executor(problem))

    calls = {"n": 0}

    def dies_in_batch_three(settings: list[dict[str, float]]) -> list[float]:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # killed while the third batch is being evaluated
        return Executor(problem)(settings)

    cut = f"sqlite:///{tmp_path / 'cut.db'}"
    with pytest.raises(KeyboardInterrupt):
        run_search(problem, config.search, cut, dies_in_batch_three)
    states = [s for _, s, _ in _params(cut)]
    assert states.count("RUNNING") == 4 and states.count("COMPLETE") == 8
    run_search(problem, config.search, cut, Executor(problem))
    assert _params(cut) == _params(whole)


def test_a_killed_calibration_resumes_to_the_uninterrupted_best(short_logs: Path, tmp_path: Path) -> None:
    text = SMALL.replace("trials: 16", "trials: 32")
    (tmp_path / "cal.yaml").write_text(text)
    whole = calibrate(short_logs, calibration_from_yaml(text), tmp_path / "whole")
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = (
        "from transfer.calibration import calibrate, load_calibration_config; "
        f"calibrate({str(short_logs)!r}, load_calibration_config({str(tmp_path / 'cal.yaml')!r}), "
        f"{str(out)!r})"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=ROOT)
    db = out / "calibration.db"
    deadline = time.monotonic() + 120
    complete = 0
    while time.monotonic() < deadline and proc.poll() is None:
        # read-only, so that polling never creates the tables the calibration is creating
        try:
            with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
                complete = con.execute("select count(*) from trials where state = 'COMPLETE'").fetchone()[0]
        except sqlite3.Error:  # not there yet
            complete = 0
        if complete >= 5:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the calibration ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 5 <= complete < 32
    resumed = calibrate(short_logs, calibration_from_yaml(text), out)
    assert resumed.resumed and 0 < resumed.summary["trials_this_run"] < 32
    assert resumed.analysis.estimate == whole.analysis.estimate
    assert resumed.summary["best_trial"] == whole.summary["best_trial"]


QUADRATIC = """
import sys, time
from transfer.calibration._config import SearchSection
from transfer.calibration._search import run_search


class Problem:  # what the search reads of a CalibrationProblem: six parameters, the source inside
    names = ("a", "b", "c", "d", "e", "f")
    low, high = (0.1,) * 6, (2.0,) * 6
    log = (False, True, False, True, False, False)

    def start(self):
        return {n: 0.33 + 0.1 * i for i, n in enumerate(self.names)}


def evaluate(settings):
    time.sleep(0.002 * len(settings))
    return [sum((v - 0.7 - 0.05 * i) ** 2 for i, v in enumerate(s.values())) for s in settings]


search = SearchSection(sampler=sys.argv[2], trials=int(sys.argv[3]), batch_size=4, seed=0)
run_search(Problem(), search, sys.argv[1], evaluate)
"""
"""A search whose score costs nothing: its time goes to asking and telling, where a kill is most likely to
land (the store's transactions)."""


def _stored_trials(db: Path) -> int:
    try:  # read-only, so that polling never creates the tables the search is creating
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.1) as con:
            return int(con.execute("select count(*) from trials").fetchone()[0])
    except sqlite3.Error:
        return 0


def _told(storage: str) -> list[tuple[str, dict, float | None, dict]]:
    from transfer.calibration._search import finished_trials

    study = optuna.load_study(study_name="calibration", storage=storage)
    return [(t.state.name, t.params, t.value, t.user_attrs) for t in finished_trials(study)]


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["cmaes", "tpe"])
def test_killed_at_any_moment_the_search_resumes_to_the_same_trials(sampler: str, tmp_path: Path) -> None:
    """SIGKILLs at seeded random moments, so inside ask and tell too: a trial half-written by a kill used to
    shift the later trial numbers, which seed CMA-ES's draws (11 of 28 resumed searches parted from the
    uninterrupted one before proposals were stored whole; one crashed on a trial without its position)."""
    import random

    script = tmp_path / "search.py"
    script.write_text(QUADRATIC)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def start(db: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, str(script), db, sampler, "40"], env=env, cwd=ROOT)

    def searching(db: Path, proc: subprocess.Popen) -> float:
        """Wait until the search has stored a trial (past the store's creation, which is not what is
        tested); the time it took."""
        t0 = time.monotonic()
        while proc.poll() is None and _stored_trials(db) == 0:
            time.sleep(0.01)
        return time.monotonic() - t0

    proc = start(f"sqlite:///{tmp_path / 'whole.db'}")
    searching(tmp_path / "whole.db", proc)
    t0 = time.monotonic()
    assert proc.wait() == 0
    seconds = time.monotonic() - t0  # the search itself
    whole, cut = f"sqlite:///{tmp_path / 'whole.db'}", f"sqlite:///{tmp_path / 'cut.db'}"
    rng = random.Random(sampler)
    for _ in range(5):
        proc = start(cut)
        searching(tmp_path / "cut.db", proc)
        time.sleep(rng.uniform(0.0, seconds))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert start(cut).wait() == 0
    assert _told(cut) == _told(whole)


def test_a_kill_between_a_batchs_stored_proposals_resumes_with_the_same_trials(
    short_logs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config, problem = _problem(short_logs, SMALL.replace("search: {", "search: {sampler: cmaes, "))
    whole = f"sqlite:///{tmp_path / 'whole.db'}"
    run_search(problem, config.search, whole, Executor(problem))
    add_trial = optuna.Study.add_trial
    calls = {"n": 0}

    def dies_at_the_seventh(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        if not isinstance(study._storage, optuna.storages.InMemoryStorage):  # the store, not the copy
            calls["n"] += 1
            if calls["n"] == 7:  # the second batch's third proposal
                raise KeyboardInterrupt
        add_trial(study, trial)

    cut = f"sqlite:///{tmp_path / 'cut.db'}"
    with monkeypatch.context() as m:
        m.setattr(optuna.Study, "add_trial", dies_at_the_seventh)
        with pytest.raises(KeyboardInterrupt):
            run_search(problem, config.search, cut, Executor(problem))
    states = [s for _, s, _ in _params(cut)]
    assert states == ["COMPLETE"] * 4 + ["RUNNING"] * 2  # whole trials only: none half-written
    run_search(problem, config.search, cut, Executor(problem))
    assert _params(cut) == _params(whole)


def test_a_search_killed_inside_an_ask_by_an_older_version_resumes(short_logs: Path, tmp_path: Path) -> None:
    """Searches before proposals were stored whole could leave a trial without some of its parameters or
    its marks: such a store still resumes and completes its budget (its later draws differ from an
    uninterrupted run's: the broken trial took a number)."""
    config, problem = _problem(short_logs)
    storage = f"sqlite:///{tmp_path / 'old.db'}"
    run_search(problem, config.search.model_copy(update={"trials": 4}), storage, Executor(problem))
    study = optuna.load_study(study_name="calibration", storage=storage)
    space = {n: optuna.distributions.FloatDistribution(lo, hi) for n, lo, hi in
             zip(problem.names, problem.low, problem.high, strict=True)}
    half = study.ask({problem.names[0]: space[problem.names[0]]})  # killed after one parameter of two
    assert half.number == 4
    unmarked = study.ask(space)  # all its parameters, none of its marks
    unmarked.set_user_attr("batch_start", 4)  # killed between two marks
    outcome = run_search(problem, config.search.model_copy(update={"trials": 12}), storage, Executor(problem))
    trials = outcome.study.trials
    assert [t.state.name for t in trials].count("COMPLETE") == 12
    assert trials[4].state.name == "FAIL" and trials[4].user_attrs["broken"]
    assert trials[5].state.name == "COMPLETE" and trials[5].user_attrs["position"] == 0


def test_results_do_not_depend_on_the_workers_and_patience_stops(short_logs: Path, tmp_path: Path) -> None:
    config, problem = _problem(short_logs, SMALL.replace("trials: 16", "trials: 8"))
    serial = f"sqlite:///{tmp_path / 'serial.db'}"
    run_search(problem, config.search, serial, Executor(problem))
    from transfer.calibration._config import ExecutionSection
    from transfer.calibration._executors import make_executor

    pool = make_executor(problem, ExecutionSection(executor="process", workers=2))
    try:
        parallel = f"sqlite:///{tmp_path / 'parallel.db'}"
        run_search(problem, config.search, parallel, pool)
    finally:
        pool.close()
    assert _params(parallel) == _params(serial)

    patient = config.search.model_copy(update={"trials": 200, "patience": 4})
    outcome = run_search(problem, patient, f"sqlite:///{tmp_path / 'patience.db'}", Executor(problem))
    assert outcome.stopped == "patience"
    values = [t.value for t in outcome.study.trials]
    best_at = values.index(min(values))
    assert len(values) - 1 - best_at >= 4 and len(values) < 200


def test_cma_es_starts_at_the_source_unless_told_the_middle(short_logs: Path, tmp_path: Path) -> None:
    # ranges whose middle (thrust 0.55, servo 45) is far from the source (0.33, 50) in thrust_gain
    text = SMALL.replace("search: {", "search: {sampler: cmaes, ")
    config, problem = _problem(short_logs, text)
    assert config.search.start == "source"
    low, high = problem.low[0], problem.high[0]

    def thrust_of_cma_proposals(search) -> list[float]:
        outcome = run_search(problem, search, f"sqlite:///{tmp_path / search.start}.db", Executor(problem))
        trials = outcome.study.trials
        assert trials[0].params == problem.start()  # the source is trial 0 either way
        # the first batch is drawn before any trial is finished, so independently; CMA-ES proposes the rest
        return [(t.params["thrust_gain"] - low) / (high - low) for t in trials[4:]]

    source = (problem.start()["thrust_gain"] - low) / (high - low)  # 0.26 of the range
    at_source = thrust_of_cma_proposals(config.search)
    at_middle = thrust_of_cma_proposals(config.search.model_copy(update={"start": "middle"}))
    # twelve draws with a step of a sixth of the range: each mean is nearer its own start than the other
    mean_s, mean_m = sum(at_source) / len(at_source), sum(at_middle) / len(at_middle)
    assert abs(mean_s - source) < abs(mean_s - 0.5), at_source
    assert abs(mean_m - 0.5) < abs(mean_m - source), at_middle
    # the legacy start keeps the hashes of calibrations made before the option; the new one does not
    legacy = config.model_copy(update={"search": config.search.model_copy(update={"start": "middle"})})
    assert "start" not in legacy.identity()["search"] and config.identity()["search"]["start"] == "source"


def test_the_committed_calibrations_keep_their_hashes() -> None:
    """An option added later (``search.start``) leaves the hash of a calibration that says its old value, so
    the committed results still resume and are recognised."""
    import json

    from transfer.calibration import load_calibration_config

    dirs = [d for d in (ROOT / "results" / "calibration").iterdir() if (d / "identity.json").exists()]
    assert dirs
    for d in dirs:
        identity = json.loads((d / "identity.json").read_text())
        config = load_calibration_config(d / "config.yaml")
        assert config.search.start == "middle", d  # what ran before the option existed
        assert config.hash(identity["logs_digest"]) == identity["hash"], d


def test_ray_tasks_give_the_serial_values(short_logs: Path) -> None:
    pytest.importorskip("ray")
    from transfer.calibration._config import ExecutionSection
    from transfer.calibration._executors import make_executor

    _, problem = _problem(short_logs)
    settings = [{"thrust_gain": 0.2 + 0.15 * i, "servo_gain": 20.0 + 10 * i} for i in range(3)]
    ray_tasks = make_executor(problem, ExecutionSection(executor="ray", workers=1))
    try:
        assert ray_tasks(settings) == Executor(problem)(settings)
    finally:
        ray_tasks.close()
