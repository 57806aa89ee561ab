"""Setups beyond the paper's Table I (calibrated simulators, simulator prior means): names, plans, errors,
and a tiny study run end to end, killed twice (mid-calibration, mid-way through a prior-mean target run) and
resumed to the uninterrupted run's records."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from sim.errors import ConfigError
from transfer.report import table1, write_report
from transfer.study import (
    PAPER_SETUPS,
    ResultsError,
    ResultsStore,
    StudyError,
    Unit,
    load_study,
    plan_units,
    resume_study,
    run_study,
    study_from_yaml,
)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"
TIMING = ["fit_seconds", "optimise_seconds", "episode_seconds"]
CALIBRATION = {
    "config": str(ROOT / "calibrations" / "six.yaml"),
    "parameters": {"thrust_gain": [0.4, 2.0]},  # the source's 0.33 left out: the fit must move the simulator
    "search": {"trials": 12},
    "held_out": 1,
}
"""Six parameters, twelve CMA-ES trials in batches of four: a calibration of a few seconds (the study file's
values, overridden inline)."""

SETUPS = [
    "REAL-RAND/RAND",
    "SIM-CAL-RAND/SIM-CAL-FROM-SIM",
    "SIM-CAL-ALL/RAND",
    "MIXED-CAL-ALL/SIM-CAL-FROM-REAL",
    "REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-CAL-PRIOR",
    "REAL-RAND/RAND/GP-SIM-PRIOR",
]
"""Every new experience, policy and prior mean at least once, and tabula rasa to compare with."""


def _study_text(**extra) -> str:
    data = yaml.safe_load(SMOKE.read_text())
    data.update({"setups": SETUPS, "calibration": CALIBRATION, **extra})
    return yaml.safe_dump(data)


def _valid(text: str) -> None:
    study_from_yaml(text, source="ok.yaml")


def _error(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        study_from_yaml(text, source="bad.yaml")
    return str(info.value)


# ---------------------------------------------------------------------------------------------------------
# names and plans
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("setup", "kinds"),
    [
        ("SIM-CAL-RAND/RAND", ["target-rand", "calibration", "cal-rand"]),
        ("SIM-CAL-ALL/SIM-CAL-FROM-SIM", ["target-rand", "calibration", "cal-rand", "cal-from-sim"]),
        ("MIXED-CAL-ALL/SIM-CAL-FROM-REAL", ["target-rand", "calibration", "cal-from-real"]),
        ("REAL-RAND/SIM-CAL-FROM-SIM", ["target-rand", "calibration", "cal-rand", "cal-from-sim"]),
        ("REAL-RAND/RAND/GP-SIM-PRIOR", ["target-rand", "source-rand", "sim-from-sim", "prior-sim"]),
        (
            "REAL-RAND/RAND/GP-SIM-CAL-PRIOR",
            ["target-rand", "calibration", "cal-rand", "cal-from-sim", "prior-cal"],
        ),
        (
            "REAL-RAND/SIM-FROM-REAL/GP-SIM-CAL-PRIOR",
            ["target-rand", "sim-from-real", "calibration", "cal-rand", "cal-from-sim", "prior-cal"],
        ),
    ],
)
def test_each_new_setup_plans_the_shared_units_it_reads(setup: str, kinds: list[str]) -> None:
    study = study_from_yaml(
        f"tasks: [1, 3]\nseeds: 2\nsetups: [{setup}]\ncalibration: {json.dumps(CALIBRATION)}"
    )
    units = plan_units(study)
    assert [u.kind for u in units] == [k for k in kinds for _ in range(4)] + ["target"] * 4
    seen: set[str] = set()
    for unit in units:
        assert set(unit.deps) <= seen, unit.id
        seen.add(unit.id)
    target = next(u for u in units if u.kind == "target")
    assert target.id == f"target_{study.setups[0].slug}_task1_seed0"
    assert Unit.from_dict(target.to_dict()) == target


def test_shared_units_are_planned_once_for_all_setups_and_seeds_are_paired() -> None:
    study = study_from_yaml(
        f"tasks: [1, 3]\nseeds: 2\nsetups: [1, 2, 3, 4, 5, 6, {', '.join(SETUPS[1:])}]\n"
        f"calibration: {json.dumps(CALIBRATION)}"
    )
    units = plan_units(study)
    ids = [u.id for u in units]
    assert len(ids) == len(set(ids))
    kinds = [u.kind for u in units]
    for kind in (
        "target-rand",
        "source-rand",
        "sim-from-sim",
        "sim-from-real",
        "calibration",
        "cal-rand",
        "cal-from-sim",
        "cal-from-real",
        "prior-sim",
        "prior-cal",
    ):
        assert kinds.count(kind) == 4, kind
    assert kinds.count("target") == 11 * 4
    # the paper's units keep their seeds (the committed results' records depend on them)
    pinned = {
        "target-rand": 3880960535,
        "source-rand": 3380181280,
        "sim-from-sim": 660833127,
        "sim-from-real": 924093704,
        "target": 3454791285,
    }
    for kind, seed in pinned.items():
        assert next(u for u in units if u.kind == kind and u.task == 1 and u.seed == 0).learner_seed() == seed
    # a calibrated run shares its uncalibrated twin's seed: the same random commands, other physics
    for cal, twin in (
        ("cal-rand", "source-rand"),
        ("cal-from-sim", "sim-from-sim"),
        ("cal-from-real", "sim-from-real"),
    ):
        assert Unit(cal, 3, 1).learner_seed() == Unit(twin, 3, 1).learner_seed()
    # every target unit of one (task, seed) shares the learner seed: paired comparisons
    assert len({u.learner_seed() for u in units if u.kind == "target" and u.task == 3 and u.seed == 1}) == 1
    # each calibration's search seed differs across (task, seed) and repeats for the same one
    seeds = {(t, s): study.calibration_config(t, s).search.seed for t in (1, 3) for s in (0, 1)}
    assert len(set(seeds.values())) == 4 and study.calibration_config(3, 1).search.seed == seeds[(3, 1)]


def test_names_round_trip_and_old_hashes_stay() -> None:
    study = study_from_yaml(_study_text())
    assert [s.name for s in study.setups] == SETUPS
    assert [s.paper_row for s in study.setups] == [1, None, None, None, None, None]
    again = study_from_yaml(study.to_yaml())
    assert again == study and again.hash() == study.hash()
    # a calibration no setup uses does not change a study's identity; one that is used does
    plain = study_from_yaml("tasks: [1]\n")
    assert study_from_yaml(f"tasks: [1]\ncalibration: {json.dumps(CALIBRATION)}\n").hash() == plain.hash()
    used = study_from_yaml(
        f"tasks: [1]\nsetups: [1, SIM-CAL-RAND/RAND]\ncalibration: {json.dumps(CALIBRATION)}"
    )
    more = {**CALIBRATION, "search": {"trials": 13}}
    other = study_from_yaml(f"tasks: [1]\nsetups: [1, SIM-CAL-RAND/RAND]\ncalibration: {json.dumps(more)}")
    assert used.hash() != other.hash()
    where = {**CALIBRATION, "execution": {"workers": 2}, "description": "another text"}
    same = study_from_yaml(f"tasks: [1]\nsetups: [1, SIM-CAL-RAND/RAND]\ncalibration: {json.dumps(where)}")
    assert same.hash() == used.hash()
    # the file's values are read in: the same values inline hash the same
    inline = {**yaml.safe_load((ROOT / "calibrations" / "six.yaml").read_text()), "held_out": 1}
    inline["search"] = {**inline["search"], "trials": 12}
    inline["parameters"] = {**inline["parameters"], "thrust_gain": [0.4, 2.0]}
    assert (
        study_from_yaml(
            f"tasks: [1]\nsetups: [1, SIM-CAL-RAND/RAND]\ncalibration: {json.dumps(inline)}"
        ).hash()
        == used.hash()
    )
    # a prior mean is written as the third part, or as a field
    field = study_from_yaml("setups: [{experience: REAL-RAND, policy: RAND, prior: GP-SIM-PRIOR}]")
    assert field.setups[0].name == "REAL-RAND/RAND/GP-SIM-PRIOR"


def test_bad_names_and_combinations_are_clear_errors() -> None:
    msg = _error("setups: [REAL-RAND/RAND/GP-PRIOR]\n")
    assert "bad.yaml:1" in msg and "setups[0].prior" in msg and "'GP-SIM-PRIOR' or 'GP-SIM-CAL-PRIOR'" in msg
    msg = _error("setups: [SIM-CALIBRATED-RAND/RAND]\n")
    assert "setups[0].experience" in msg and "'SIM-CAL-RAND'" in msg and "'MIXED-CAL-ALL'" in msg
    msg = _error("setups: [REAL-RAND/SIM-CAL-FROM-CAL]\n")
    assert "'SIM-CAL-FROM-SIM' or 'SIM-CAL-FROM-REAL'" in msg
    msg = _error("setups: [REAL-RAND/RAND/GP-SIM-PRIOR/X]\n")
    assert "EXPERIENCE/POLICY[/PRIOR]" in msg and "GP-SIM-CAL-PRIOR" in msg and "SIM-CAL-FROM-REAL" in msg
    msg = _error("setups:\n  - 1\n  - SIM-ALL/RAND/GP-SIM-PRIOR\n")
    assert (
        "bad.yaml:3" in msg
        and "REAL-RAND seed experience only" in msg
        and "REAL-RAND/RAND/GP-SIM-PRIOR" in msg
    )
    msg = _error("setups: [1, SIM-CAL-RAND/RAND]\n")
    assert "calibration:" in msg and "SIM-CAL-RAND/RAND" in msg and "calibrations/six.yaml" in msg


def test_bad_calibration_sections_are_clear_errors() -> None:
    head = "setups: [SIM-CAL-RAND/RAND]\ncalibration:\n"
    msg = _error(head + "  config: no/such/file.yaml\n")
    assert "bad.yaml:2" in msg and "no/such/file.yaml" in msg and "cannot read" in msg
    six = CALIBRATION["config"]
    msg = _error(head + f"  config: {six}\n  search: {{trails: 3}}\n")
    assert "bad.yaml:4" in msg and "calibration.search.trails" in msg and "trials" in msg
    _valid(head + f"  config: {six}\n")  # six.yaml holds two of the five REAL-RAND episodes out
    msg = _error(head + f"  config: {six}\n  held_out: 2\nlearning: {{bootstrap_episodes: 2}}\n")
    assert "calibration.held_out" in msg and "held_out < 2" in msg
    msg = _error(head + f"  config: {six}\n  robot: {{active_flippers: [back_left]}}\n")
    assert "bad.yaml:4" in msg and "calibration.robot.active_flippers" in msg and "back_right" in msg
    msg = _error(head + f"  config: {six}\n  source: {{hydro: {{thrust_gain: 0.5}}}}\n")
    assert "calibration.source.hydro" in msg and "study's source" in msg
    msg = _error(head + "  parameters: {thrust_gian: [0.1, 1.0]}\n")
    assert "bad.yaml:3" in msg and "thrust_gian" in msg and "thrust_gain" in msg


@pytest.mark.parametrize(
    "setup", ["REAL-RAND/RAND/GP-SIM-PRIOR", "REAL-RAND/SIM-CAL-FROM-REAL", "SIM-ALL/SIM-FROM-SIM"]
)
def test_a_simulator_with_another_state_layout_is_refused_at_validation(setup: str) -> None:
    cal = f"calibration: {json.dumps(CALIBRATION)}\n"
    msg = _error(f"setups:\n  - 1\n  - {setup}\nsource: {{kwargs: {{encoders_in_state: false}}}}\n{cal}")
    assert "bad.yaml:3" in msg and f"setups[1]: {setup}" in msg
    assert "back_left_encoder" in msg and "encoders_in_state" in msg
    # tabula rasa alone transfers nothing, and the same layout on both sides is fine
    _valid("setups: [1]\nsource: {kwargs: {encoders_in_state: false}}\n")
    _valid(
        f"setups: [{setup}]\nsource: {{kwargs: {{velocity_in_state: true}}}}\n"
        f"target: {{overrides: {{velocity_in_state: true}}}}\n{cal}"
    )


def test_a_prior_for_another_layout_than_an_imported_target_fails_before_it_learns(tmp_path: Path) -> None:
    """An imported robot's layout is known only when it is built: the target unit refuses the prior mean."""
    out = tmp_path / "imported"
    study = load_study(
        SMOKE,
        overrides={
            "output": str(out),
            "setups": ["REAL-RAND/RAND/GP-SIM-PRIOR"],
            "target": {"import": "sim.robots:make_target_robot", "kwargs": {"phases_in_state": False}},
        },
    )
    with pytest.raises(StudyError, match="failed"):
        run_study(study, progress=False, allow_import=True, executor="serial")
    error = (out / "units" / "target_REAL-RAND__RAND__GP-SIM-PRIOR_task1_seed0" / "error.txt").read_text()
    assert "ConfigError" in error and "prior mean GP-SIM-PRIOR" in error and "back_left_encoder" in error
    assert ResultsStore(out).is_done("prior-sim_task1_seed0")


# ---------------------------------------------------------------------------------------------------------
# a tiny study end to end
# ---------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def beyond(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("beyond")
    (folder / "beyond.yaml").write_text(_study_text())
    out = folder / "full"
    run_study(load_study(folder / "beyond.yaml", overrides={"output": str(out)}), progress=False, report=True)
    return out


def _records(root: Path) -> pd.DataFrame:
    return ResultsStore(root).records().drop(columns=TIMING)


def test_the_new_setups_run_and_record_like_the_papers(beyond: Path) -> None:
    study = study_from_yaml((beyond / "study.yaml").read_text(), check_output=False)
    store = ResultsStore(beyond)
    units = plan_units(study)
    assert all(store.is_done(u.id) for u in units)
    rec = store.records()
    target = rec[rec["kind"] == "target"]
    n = study.learning.target_iterations
    for setup in study.setups:
        its = sorted(target.loc[target["setup"] == setup.name, "iteration"])
        assert its == ([0] if setup.policy != "RAND" else []) + list(range(1, n + 1)), setup.name
    sims = rec[rec["kind"].isin(["cal-from-sim", "cal-from-real"])]
    assert (sims.groupby("kind").size() == study.learning.sim_iterations).all() and len(sims)
    for kind in ("cal-from-sim", "cal-from-real"):
        assert (store.unit_dir(f"{kind}_task1_seed0") / "policy.json").exists()
    assert target["episode_loss"].notna().all() and (target["episode_loss"] >= 0).all()


def test_the_calibrated_simulator_is_the_calibration_units_result(beyond: Path) -> None:
    from transfer.calibration import read_calibrated
    from transfer.study._worker import read_episodes

    cal_dir = beyond / "units" / "calibration_task1_seed0" / "calibration"
    calibrated = read_calibrated(cal_dir / "calibrated.yaml")
    assert set(calibrated) == set(
        yaml.safe_load((ROOT / "calibrations" / "six.yaml").read_text())["parameters"]
    )
    trials = json.loads((cal_dir / "summary.json").read_text())["trials"]
    assert trials == CALIBRATION["search"]["trials"]
    # fitted to this (task, seed)'s REAL-RAND episodes, all but the held-out one
    identity = json.loads((cal_dir / "identity.json").read_text())
    assert identity["logs"] == [str(beyond / "units" / "target-rand_task1_seed0" / "episodes.parquet")]
    assert 0.4 <= calibrated["thrust_gain"] <= 2.0
    # every calibrated unit ran the calibrated simulator: the episode logs record its HydroParams
    for unit, n in (
        ("cal-rand_task1_seed0", 2),
        ("cal-from-sim_task1_seed0", 4),
        ("cal-from-real_task1_seed0", 2),
    ):
        name = "episodes.parquet" if unit.startswith("cal-rand") else "experience.parquet"
        simulated = [
            e for e in read_episodes(beyond / "units" / unit / name) if e.metadata["robot"] == "source"
        ]
        assert len(simulated) == n, unit  # (cal-from-real's experience starts with the REAL-RAND episodes)
        for ep in simulated:
            assert {k: ep.metadata[f"hydro.{k}"] for k in calibrated} == pytest.approx(calibrated), unit
    # the twins: same random commands, the simulator's parameters the only difference
    cal = read_episodes(beyond / "units" / "cal-rand_task1_seed0" / "episodes.parquet")
    src = read_episodes(beyond / "units" / "source-rand_task1_seed0" / "episodes.parquet")
    np.testing.assert_array_equal(cal[0].commands, src[0].commands)
    assert src[0].metadata["hydro.thrust_gain"] == 0.33 != calibrated["thrust_gain"]
    assert not np.allclose(cal[0].states[1:], src[0].states[1:])


def test_a_prior_mean_setup_learns_the_residual_of_its_prior(beyond: Path) -> None:
    from dynamics_models import GPDynamicsModel
    from transfer.study._worker import read_episodes

    for setup, prior_unit, data_unit in (
        ("REAL-RAND__RAND__GP-SIM-PRIOR", "prior-sim_task1_seed0", "sim-from-sim_task1_seed0"),
        (
            "REAL-RAND__SIM-CAL-FROM-REAL__GP-SIM-CAL-PRIOR",
            "prior-cal_task1_seed0",
            "cal-from-sim_task1_seed0",
        ),
    ):
        prior = json.loads((beyond / "units" / prior_unit / "prior.json").read_text())
        n_data = sum(ep.length for ep in read_episodes(beyond / "units" / data_unit / "experience.parquet"))
        assert len(prior["state"]["train_inputs"]) == n_data
        gp = json.loads(
            (beyond / "units" / f"target_{setup}_task1_seed0" / "gp" / "iter_002.json").read_text()
        )
        assert gp["prior_kind"] == "gp" and gp["prior"] == prior  # exactly the prior unit's GP
        model = GPDynamicsModel.from_dict(gp)
        assert model.prior_mean is not None
        same_options = {k: v for k, v in GPDynamicsModel.from_dict(prior).options.items() if k != "seed"}
        assert {k: v for k, v in model.options.items() if k != "seed"} == same_options  # the target's GP's
    # without a prior mean the GP has none
    gp = json.loads(
        (beyond / "units" / "target_REAL-RAND__RAND_task1_seed0" / "gp" / "iter_002.json").read_text()
    )
    assert gp["prior_kind"] == "none"


def test_the_report_puts_the_papers_setups_first_and_compares_with_tabula_rasa(beyond: Path) -> None:
    table, paths = write_report(beyond, n_boot=100)
    names = list(table.summary["setup"])
    assert names == SETUPS  # tabula rasa (the paper's) first, then the new ones in the study's order
    assert list(table.summary["prior"]) == ["", "", "", "", "GP-SIM-CAL-PRIOR", "GP-SIM-PRIOR"]
    md = paths["markdown"].read_text()
    for name in SETUPS:
        assert f"| {name} |" in md
    # the order holds whatever the order of the study: new setups given first still come after the paper's
    shuffled = table1(ResultsStore(beyond).records(), setups=SETUPS[::-1], n_boot=100)
    assert list(shuffled.summary["setup"]) == ["REAL-RAND/RAND"] + SETUPS[:0:-1]


def test_the_report_says_how_each_calibration_went_and_a_merge_keeps_it(beyond: Path, tmp_path: Path) -> None:
    from transfer.report import calibration_outcomes
    from transfer.study import merge_results

    outcomes = calibration_outcomes(beyond).set_index("unit")
    unit = beyond / "units" / "calibration_task1_seed0" / "calibration"
    summary = json.loads((unit / "summary.json").read_text())
    row = outcomes.loc["calibration_task1_seed0"]
    assert (row["task"], row["seed"], row["trials"]) == (1, 0, summary["trials"])
    assert row["train_after"] == summary["best_value"] <= row["train_before"] == summary["train_before"]
    assert row["source_kept"] == (summary["best_trial"] == 0)
    calibrated = yaml.safe_load((unit / "calibrated.yaml").read_text())["hydro"]
    assert {k: row[f"estimate.{k}"] for k in calibrated} == pytest.approx(calibrated)
    _, paths = write_report(beyond, n_boot=50)
    page = paths["calibrations"].read_text()
    assert "| 1 | 0 |" in page and f"{len(outcomes)} calibrations" in page
    # a merge keeps no units, and still reports the calibrations, from its slices
    merged = merge_results([beyond], tmp_path / "merged")
    assert not (merged / "units").exists()
    again = calibration_outcomes(merged).set_index("unit")
    pd.testing.assert_frame_equal(again, outcomes, check_dtype=False)
    assert (merged / "report" / "calibrations.md").read_text() == page
    # a study without calibrated setups has no such page
    study = study_from_yaml(_study_text(), check_output=False)
    plain = study.with_overrides({"setups": [s.name for s in study.setups if not s.calibrated]})
    out = merge_results([beyond], tmp_path / "plain", study=plain)
    assert calibration_outcomes(out) is None and not (out / "report" / "calibrations.md").exists()


def test_the_paired_difference_to_tabula_rasa() -> None:
    """Five (task, seed) pairs: the paired mean difference, with its bootstrap interval."""
    rows = []
    for task in (1, 3):
        for seed in range(3):
            if task == 3 and seed == 2:
                continue
            base = 10.0 + task + seed
            for setup, loss in (("REAL-RAND/RAND", base), ("REAL-RAND/RAND/GP-SIM-PRIOR", base - 1 - seed)):
                rows.append(
                    {
                        "unit": f"target_{setup}_{task}_{seed}",
                        "kind": "target",
                        "setup": setup,
                        "task": task,
                        "seed": seed,
                        "iteration": 1,
                        "episode_loss": loss,
                    }
                )
    s = table1(pd.DataFrame(rows), n_boot=200).summary.set_index("setup")
    d = np.array([-1.0, -2.0, -3.0, -1.0, -2.0])
    assert s.loc["REAL-RAND/RAND/GP-SIM-PRIOR", "diff"] == pytest.approx(d.mean())
    lo, hi = s.loc["REAL-RAND/RAND/GP-SIM-PRIOR", ["diff_lo", "diff_hi"]]
    assert d.min() <= lo < d.mean() < hi <= d.max()
    assert s.loc["REAL-RAND/RAND/GP-SIM-PRIOR", "p_improve"] == 1.0
    assert np.isnan(s.loc["REAL-RAND/RAND", "diff"]) and np.isnan(
        s.loc["REAL-RAND/RAND/GP-SIM-PRIOR", "paper_row"]
    )


def _kill_when(out: Path, proc: subprocess.Popen, ready, what: str, timeout: float = 300.0) -> None:
    deadline = time.time() + timeout
    try:
        while time.time() < deadline:
            if proc.poll() is not None:
                raise AssertionError(f"the study finished (rc {proc.returncode}) before {what}")
            if ready():
                return
            time.sleep(0.02)
        raise AssertionError(f"{what} did not happen in time")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the engine and its workers at once
        proc.wait()


def _completed_trials(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.1) as con:
            return int(con.execute("select count(*) from trials where state = 'COMPLETE'").fetchone()[0])
    except sqlite3.Error:
        return 0


def _mid_prior_run(out: Path) -> bool:
    unit = out / "units" / "target_REAL-RAND__SIM-CAL-FROM-REAL__GP-SIM-CAL-PRIOR_task1_seed0"
    try:
        done = json.loads((unit / "progress.json").read_text())["done"]
    except (OSError, ValueError, KeyError):
        return False
    return done >= 2 and not (unit / "done.json").exists()  # iteration 0 and 1 recorded, 2 not yet


@pytest.mark.slow
def test_killed_mid_calibration_and_mid_prior_run_resumes_to_the_same_records(beyond: Path) -> None:
    out = beyond.parent / "killed"
    cmd = [
        sys.executable,
        "-m",
        "transfer.cli",
        "run",
        str(beyond.parent / "beyond.yaml"),
        "--output",
        str(out),
        "--no-progress",
        "--no-report",
    ]

    def start() -> subprocess.Popen:
        return subprocess.Popen(
            cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )

    cal = out / "units" / "calibration_task1_seed0"
    db = cal / "calibration" / "calibration.db"
    _kill_when(out, start(), lambda: 4 <= _completed_trials(db) < 12, "a calibration batch was told")
    assert not (cal / "done.json").exists(), "the kill came too late"
    _kill_when(out, start(), lambda: _mid_prior_run(out), "a prior-mean target run was half done")
    study = study_from_yaml((out / "study.yaml").read_text(), check_output=False)
    assert not all(ResultsStore(out).is_done(u.id) for u in plan_units(study))
    run = resume_study(out, progress=False)
    assert "calibration_task1_seed0" in run.skipped and run.completed
    pd.testing.assert_frame_equal(_records(out), _records(beyond))
    from transfer.calibration import read_calibrated

    calibrated = "calibration_task1_seed0/calibration/calibrated.yaml"  # (its header names its folder)
    assert read_calibrated(out / "units" / calibrated) == read_calibrated(beyond / "units" / calibrated)
    for rel in ("prior-cal_task1_seed0/prior.json", "prior-sim_task1_seed0/prior.json"):
        assert (out / "units" / rel).read_bytes() == (beyond / "units" / rel).read_bytes(), rel
    assert json.loads((cal / "calibration" / "summary.json").read_text())["resumed"] is True
    pd.testing.assert_frame_equal(
        table1(ResultsStore(out).records()).summary, table1(ResultsStore(beyond).records()).summary
    )


def test_the_shipped_beyond_table1_study_plans_every_setup(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)  # it names calibrations/six.yaml relative to the working directory
    study = load_study(ROOT / "studies" / "beyond_table1.yaml")
    assert study.tasks == (1, 3, 4, 6) and len(study.seeds) >= 5 and study.target.profile == "real"
    assert [(s.experience, s.policy) for s in study.setups[:6]] == list(PAPER_SETUPS)
    assert all(s.prior is None for s in study.setups[:6]) and len(study.setups) > 6
    units = plan_units(study)
    kinds = {u.kind for u in units}
    assert {"calibration", "cal-rand", "cal-from-sim", "cal-from-real", "prior-sim", "prior-cal"} <= kinds
    per_pair = len(study.tasks) * len(study.seeds)
    assert sum(u.kind == "calibration" for u in units) == per_pair
    assert sum(u.kind == "target" for u in units) == len(study.setups) * per_pair


def test_reuse_takes_no_calibrated_unit_of_another_calibration(beyond: Path, tmp_path: Path) -> None:
    """``--reuse`` of a finished study whose calibration differs takes over only the units that do not read
    the calibrated simulator (``transfer.study._reuse``)."""
    from transfer.study._reuse import reuse_units

    other = {**CALIBRATION, "search": {"trials": 8}}
    study = study_from_yaml(_study_text(calibration=other), check_output=False)
    taken = reuse_units(study, ResultsStore(tmp_path / "other"), [beyond])
    plain = {u.id for u in plan_units(study)
             if u.kind in ("target-rand", "source-rand", "sim-from-sim", "prior-sim")
             or (u.kind == "target" and not u.setup.calibrated)}
    assert set(taken) == plain and len(plain) == 6
    same = study_from_yaml(_study_text(), check_output=False)
    everything = {u.id for u in plan_units(same)}
    assert set(reuse_units(same, ResultsStore(tmp_path / "same"), [beyond])) == everything


def test_a_study_on_another_target_reuses_only_the_simulators_units(beyond: Path, tmp_path: Path) -> None:
    """The simulator's random episodes, its run from them and the prior fitted to it never touch the
    target: run under another target they give the same records, so ``--reuse`` takes exactly those."""
    from transfer.study._reuse import SOURCE_ONLY_KINDS, reuse_units

    text = _study_text(setups=["REAL-RAND/RAND/GP-SIM-PRIOR"], target={"profile": "parametric"})
    other = study_from_yaml(text, check_output=False)
    assert other.target.profile == "parametric"
    (tmp_path / "other.yaml").write_text(text)
    ran = tmp_path / "ran"
    run_study(load_study(tmp_path / "other.yaml", overrides={"output": str(ran)}), progress=False)
    mine, theirs = _records(ran), _records(beyond)
    source_only = mine[mine["kind"].isin(SOURCE_ONLY_KINDS)].reset_index(drop=True)
    assert set(source_only["kind"]) == {"source-rand", "sim-from-sim"} and len(source_only)
    pd.testing.assert_frame_equal(
        source_only, theirs[theirs["kind"].isin(SOURCE_ONLY_KINDS)].reset_index(drop=True)
    )
    # ... while what reads the target differs (the random episodes on the target, the run on it)
    target = mine[mine["kind"] == "target-rand"]["episode_loss"].to_numpy()
    assert not (target == theirs[theirs["kind"] == "target-rand"]["episode_loss"].to_numpy()).all()

    taken = reuse_units(other, ResultsStore(tmp_path / "reused"), [beyond])
    assert set(taken) == {u.id for u in plan_units(other) if u.kind in SOURCE_ONLY_KINDS} and len(taken) == 3


def test_results_written_under_other_defaults_are_neither_reused_nor_resumed(
    beyond: Path, tmp_path: Path
) -> None:
    """A results directory whose study.yaml, read by this version, no longer gives the hash it was written
    under (an option added since, with a new default that is not what ran) is refused by ``--reuse`` and
    ``--resume``, naming the file; nothing is copied or run."""
    import shutil

    from transfer.study import resume_study
    from transfer.study._reuse import reuse_units

    old = tmp_path / "old"
    shutil.copytree(beyond, old)
    # what a calibration made before search.start existed looks like: CMA-ES at the ranges' middle, said
    # explicitly, under the hash that leaves the legacy value out
    text = (old / "study.yaml").read_text()
    assert "start: source" in text
    (old / "study.yaml").write_text(text.replace("start: source", "start: middle"))
    legacy = ResultsStore(old).study()
    manifest = json.loads((old / "manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**manifest, "hash": legacy.hash()}))
    assert ResultsStore(old).check_study_file() == legacy
    # ...and the same directory as an older swimgait wrote it, without the option at all
    (old / "study.yaml").write_text(text.replace("    start: source\n", ""))
    assert ResultsStore(old).study().hash() != legacy.hash()
    study = study_from_yaml(_study_text(), check_output=False)
    fresh = ResultsStore(tmp_path / "fresh")
    with pytest.raises(ResultsError, match=r"study\.yaml now gives study hash .*`start: middle`"):
        reuse_units(study, fresh, [old])
    assert not (tmp_path / "fresh" / "units").exists()
    before = sorted(p.name for p in (old / "units").iterdir())
    with pytest.raises(ResultsError, match="defaults"):
        resume_study(old, progress=False)
    assert sorted(p.name for p in (old / "units").iterdir()) == before


def test_a_merge_takes_calibrated_units_only_from_the_same_calibration(beyond: Path, tmp_path: Path) -> None:
    """``merge_results(study=...)`` on a slice calibrated otherwise: refused for a study with calibrated
    setups (naming the field), taken for one whose setups do not read the calibration."""
    from transfer.study import merge_results

    other = {**CALIBRATION, "search": {"trials": 8}}
    study = study_from_yaml(_study_text(calibration=other), check_output=False)
    with pytest.raises(ResultsError, match="another calibration than the merged study .*search.trials"):
        merge_results([beyond], tmp_path / "refused", study=study)
    assert not (tmp_path / "refused").exists()
    plain = study.with_overrides({"setups": [s.name for s in study.setups if not s.calibrated]})
    out = merge_results([beyond], tmp_path / "plain", study=plain, report=False)
    units = plan_units(plain)
    assert set(_records(out)["unit"]) == {u.id for u in units if u.kind not in ("prior-sim", "prior-cal")}
    assert json.loads((out / "manifest.json").read_text())["merged_from"][0]["units_taken"] == len(units)


def test_a_study_with_held_commands_calibrates_and_transfers_from_its_logs(tmp_path: Path) -> None:
    """``learning.held_commands`` end to end: the target's random episodes are logged with the learner's
    commands and the held values, the calibration replays them (filling the held entries in), and the
    calibrated simulator's policy and prior GP move to the target on the same four-entry command layout."""
    from sim.logs import read_log

    held = {"frequency": 3.5, "phase": 0.0}
    text = _study_text(setups=["REAL-RAND/RAND", "REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-CAL-PRIOR"])
    data = yaml.safe_load(text)
    data["learning"] = {**data["learning"], "held_commands": held, "exact_phases": True}
    (tmp_path / "held.yaml").write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    study = load_study(tmp_path / "held.yaml", overrides={"output": str(out)})
    run_study(study, progress=False, report=True)
    store = ResultsStore(out)
    assert all(store.is_done(u.id) for u in plan_units(study))
    logs = read_log(store.unit_dir("target-rand_task1_seed0") / "episodes.parquet")
    learned = ["back_left.amplitude", "back_left.offset", "back_right.amplitude", "back_right.offset"]
    assert sorted(c for c in logs.columns if c.startswith("cmd.")) == ["cmd." + n for n in learned]
    assert (logs["meta.held.back_left.frequency"] == 3.5).all()
    assert (logs["meta.held.back_right.phase"] == 0).all()
    done = json.loads((store.unit_dir("calibration_task1_seed0") / "done.json").read_text())
    assert done["trials"] == 12 and done["heldout_after"] <= done["heldout_before"]
    policy = json.loads((store.unit_dir("cal-from-real_task1_seed0") / "policy.json").read_text())
    assert policy["command_space"]["names"] == learned
    prior = json.loads((store.unit_dir("prior-cal_task1_seed0") / "prior.json").read_text())
    assert prior["command_dim"] == 4
    rec = store.records()
    target = rec[(rec["kind"] == "target")]
    assert target["episode_loss"].notna().all() and len(target) == 2 * study.learning.target_iterations + 1
