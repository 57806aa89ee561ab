"""Table I statistics: exact on hand-made records, and end to end on a real smoke study."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from transfer.report import PAPER_TABLE1, bootstrap_ci, calibration_effect, probability_of_improvement, table1

TR = "REAL-RAND/RAND"
SIM = "SIM-RAND/RAND"
INFORMED = "REAL-RAND/SIM-FROM-SIM"


def _records() -> pd.DataFrame:
    """Two tasks, three seeds, three iterations; loss = base + task + seed - iteration (exact numbers)."""
    rows = []
    for setup, base in ((TR, 10.0), (SIM, 14.0), (INFORMED, 12.0)):
        exp, pol = setup.split("/")
        first_iter = 0 if pol != "RAND" else 1
        for task in (1, 3):
            for seed in (0, 1, 2):
                for k in range(first_iter, 4):
                    loss = base + task + seed - k + (5.0 if k == 0 else 0.0)
                    rows.append(
                        {
                            "kind": "target",
                            "setup": setup,
                            "experience": exp,
                            "policy": pol,
                            "task": task,
                            "seed": seed,
                            "iteration": k,
                            "episode_loss": loss,
                        }
                    )
    # shared units' records must be ignored by the table
    rows.append(
        {
            "kind": "sim-from-sim",
            "setup": None,
            "experience": None,
            "policy": None,
            "task": 1,
            "seed": 0,
            "iteration": 1,
            "episode_loss": 999.0,
        }
    )
    return pd.DataFrame(rows)


def test_table1_statistics_are_exact() -> None:
    tab = table1(_records(), n_boot=200)
    s = tab.summary.set_index("setup")
    # task-averaged curve of seed s: base + 2 + s - k, k = 1..3 -> first = base + 1 + s, min = base - 1 + s
    # mean over seeds 0..2 adds 1
    assert s.loc[TR, "first"] == pytest.approx(10 + 1 + 1)
    assert s.loc[TR, "min"] == pytest.approx(10 - 1 + 1)
    assert s.loc[TR, "mean"] == pytest.approx(10 + 0 + 1)
    assert s.loc[TR, "max"] == pytest.approx(10 + 1 + 1)
    assert s.loc[SIM, "mean"] == pytest.approx(15.0)
    # iteration 0 is reported apart and does not enter the statistics
    assert s.loc[INFORMED, "first"] == pytest.approx(12 + 2)
    assert s.loc[INFORMED, "iteration0"] == pytest.approx(12 + 2 + 1 + 5)
    assert np.isnan(s.loc[TR, "iteration0"])
    # paper values and ranks
    assert s.loc[SIM, "paper_first"] == PAPER_TABLE1[("SIM-RAND", "RAND")]["first"]
    assert s.loc[TR, "rank"] == 1 and s.loc[SIM, "rank"] == 3
    # every seed is reported
    assert len(tab.per_seed) == 9
    assert tab.per_seed.query("setup == @TR and seed == 2")["first"].item() == pytest.approx(10 + 1 + 2)
    # tabula rasa wins every pair: others never beat it
    assert s.loc[SIM, "p_improve"] == 0.0 and s.loc[INFORMED, "p_improve"] == 0.0
    assert np.isnan(s.loc[TR, "p_improve"])
    # the intervals contain the means
    for setup in (TR, SIM, INFORMED):
        assert s.loc[setup, "mean_lo"] <= s.loc[setup, "mean"] <= s.loc[setup, "mean_hi"]
    assert tab.tasks == (1, 3)


def test_markdown_and_files(tmp_path: Path) -> None:
    tab = table1(_records(), n_boot=100, episode_length=20)
    md = tab.to_markdown()
    assert "| 1 | REAL-RAND/RAND | 3 |" in md
    assert "averaged over tasks 1 and 3" in md
    assert "7.84†" in md  # the paper's first-iteration loss of tabula rasa, marked: other tasks than its
    assert "not comparable with ours: it averages tasks 1 and 3, the paper tasks 1, 3, 4 and 6" in md
    paths = tab.write(tmp_path)
    back = pd.read_csv(paths["csv"])
    assert list(back["setup"]) == [TR, SIM, INFORMED]
    assert paths["markdown"].read_text() == md


def test_probability_of_improvement_is_paired() -> None:
    scores = pd.DataFrame(
        {
            "setup": ["a"] * 4 + ["b"] * 4,
            "task": [1, 1, 2, 2] * 2,
            "seed": [0, 1, 0, 1] * 2,
            "score": [1.0, 5.0, 3.0, 3.0, 2.0, 4.0, 3.0, 9.0],
        }
    )
    out = probability_of_improvement(scores, "a", n_boot=100).set_index("setup")
    # b vs a per (task, seed): 2>1 loss, 4<5 win, 3=3 tie, 9>3 loss -> (0 + 1 + 0.5 + 0) / 4
    assert out.loc["b", "p_improve"] == pytest.approx(0.375)
    assert out.loc["b", "n_pairs"] == 4


def test_each_calibrated_setup_is_paired_with_its_uncalibrated_twin(tmp_path: Path) -> None:
    cal, twin = "MIXED-CAL-ALL/SIM-CAL-FROM-REAL", "MIXED-ALL/SIM-FROM-REAL"
    prior_cal = "REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-CAL-PRIOR"  # its twin is not in the study: no row
    keys = [(t, s) for t in (1, 3) for s in (0, 1, 2)]
    cal_scores = [9.0, 8.0, 7.0, 10.0, 6.0, 5.0]
    twin_scores = [10.0, 8.0, 9.0, 9.0, 8.0, 9.0]  # per pair: -1, tie, -2, +1, -2, -4
    columns = ((TR, [12.0] * 6), (twin, twin_scores), (cal, cal_scores), (prior_cal, [1.0] * 6))
    rows = [{"setup": name, "task": t, "seed": s, "score": v}
            for name, scores in columns for (t, s), v in zip(keys, scores, strict=True)]
    out = calibration_effect(pd.DataFrame(rows), n_boot=200)
    assert list(out["setup"]) == [cal] and list(out["twin"]) == [twin]
    r = out.iloc[0]
    assert r["diff"] == pytest.approx(-8.0 / 6) and r["n_pairs"] == 6
    assert r["p_lower"] == pytest.approx(4.5 / 6)  # four lower, one tie
    assert r["diff_lo"] <= r["diff"] <= r["diff_hi"] and r["diff_hi"] < 0.5
    # in Table I: its own section and file, absent where no calibrated setup has its twin
    records = pd.DataFrame([{"kind": "target", "setup": x["setup"], "task": x["task"], "seed": x["seed"],
                             "iteration": k, "episode_loss": x["score"]} for x in rows for k in (1, 2)])
    tab = table1(records, n_boot=200)
    assert tab.calibration.iloc[0]["diff"] == pytest.approx(-8.0 / 6)
    md = tab.to_markdown()
    assert "## What calibration changes" in md
    assert f"| {cal} | {twin} | -1.33 [" in md
    assert "calibration" in tab.write(tmp_path)
    plain = table1(_records(), n_boot=100)
    assert plain.calibration.empty and "What calibration changes" not in plain.to_markdown()
    assert "calibration" not in plain.write(tmp_path / "plain")


def test_bootstrap_ci() -> None:
    lo, hi = bootstrap_ci(np.array([1.0, 2.0, 3.0, 4.0]), n_boot=500)
    assert 1.0 <= lo < 2.5 < hi <= 4.0
    assert all(np.isnan(bootstrap_ci(np.array([1.0]))))


def test_no_target_iterations_is_a_clear_error() -> None:
    rec = _records()
    with pytest.raises(ValueError, match="no target learning iterations"):
        table1(rec[rec["kind"] != "target"])


def test_setup_without_learning_iterations_yet() -> None:
    rec = _records()
    partial = rec[~((rec["setup"] == INFORMED) & (rec["iteration"] >= 1))]
    s = table1(partial, n_boot=50).summary.set_index("setup")
    assert s.loc[INFORMED, "n_seeds"] == 0 and np.isnan(s.loc[INFORMED, "mean"])
    assert pd.isna(s.loc[INFORMED, "rank"]) and s.loc[TR, "rank"] == 1


def _subset(records: pd.DataFrame, **keep) -> pd.DataFrame:
    out = records
    for column, values in keep.items():
        out = out[out[column].isin(values)]
    return out.reset_index(drop=True)


def test_the_paper_columns_compare_only_at_the_papers_protocol() -> None:
    records = _records().assign(task=lambda f: f["task"].map({1: 1, 3: 3}))
    four = pd.concat([records, records.assign(task=records["task"] + 1)], ignore_index=True)  # 1, 2, 3, 4
    four["task"] = four["task"].map({1: 1, 3: 3, 2: 4, 4: 6})
    same = table1(four, n_boot=50, episode_length=20)
    assert same.paper_differences() == [] and "†" not in same.to_markdown()
    short = table1(four, n_boot=50, episode_length=4)
    assert short.paper_differences() == ["its episodes are 4 control periods, the paper's 20 s"]
    assert "7.84†" in short.to_markdown()


def test_no_interval_or_probability_the_seeds_cannot_support() -> None:
    one_task_two_seeds = _subset(_records(), task=[1], seed=[0, 1])
    tab = table1(one_task_two_seeds, n_boot=50, episode_length=20)
    s = tab.summary.set_index("setup")
    assert np.isnan(s.loc[TR, "mean_lo"]) and np.isnan(s.loc[SIM, "p_improve"])
    assert s.loc[SIM, "n_pairs"] == 2
    md = tab.to_markdown()
    assert "averaged over task 1\n" in md
    assert "No confidence intervals: 2 seed(s) per setup; an interval over seeds needs at least 3" in md
    assert "No P(beats tabula rasa): 2 (task, seed) pair(s) per setup; it needs at least 5" in md
    assert "[" not in md.split("## Per seed")[0].split("|---")[1]  # no interval in the table's rows


def test_per_task_episode_lengths_are_named_when_they_differ_from_the_papers() -> None:
    records = _records()
    tab = table1(records, n_boot=50, episode_length=(20, 30))
    assert tab.paper_differences()[-1] == (
        "its episodes are each task's own (task 1: 20, task 3: 30 control periods), the paper's 20 s"
    )
    same = table1(records, n_boot=50, episode_length=(20, 20))
    assert all("episodes" not in d for d in same.paper_differences())


def test_wilson_interval() -> None:
    from transfer.report import wilson_interval

    lo, hi = wilson_interval(9, 12)
    assert lo == pytest.approx(0.4677, abs=1e-3) and hi == pytest.approx(0.9111, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0) and wilson_interval(12, 12)[1] == 1.0


def test_task_success_and_pass_rates_from_episode_logs(tmp_path_factory: pytest.TempPathFactory) -> None:
    from transfer.report import pass_rates, task_success
    from transfer.study import load_study, run_study

    out = tmp_path_factory.getbasetemp() / "smoke-full"  # shared with the engine and CLI tests
    run_study(load_study(Path(__file__).resolve().parents[1] / "studies" / "smoke.yaml",
                         overrides={"output": str(out)}), progress=False)
    success = task_success(out)
    assert list(success["iteration"]) == [1, 2] and set(success["task"]) == {1}
    assert {"margin_roll", "margin_pitch", "margin_yaw"} <= set(success.columns)
    within = (success[["margin_roll", "margin_pitch", "margin_yaw"]] <= 1).all(axis=1)
    assert (success["success"] == within).all()
    assert not success["loss_half"].any()  # two iterations: no last-three mean
    # the learner's loss is the task's own here, so the two columns agree
    np.testing.assert_allclose(success["task_loss"], success["episode_loss"], rtol=1e-12)
    np.testing.assert_allclose(success["random_mean"], success["random_episode_loss"], rtol=1e-12)
    rates = pass_rates(success)
    assert list(rates["n"]) == [1, 1] and rates["learned"].notna().sum() == 1


def test_a_shaped_learner_loss_is_judged_in_the_tasks_own_loss(tmp_path: Path) -> None:
    from sim.tasks import get_task
    from transfer.plots import target_episodes
    from transfer.report import episode_task_loss, run_outcomes, task_success
    from transfer.study import load_study, run_study

    out = tmp_path / "shaped"
    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "smoke.yaml", overrides={
        "output": str(out), "setups": ["REAL-RAND/RAND"], "learning.target_iterations": 3,
        "learning.loss_width": [1.0, 0.25], "executor.workers": 1})
    run_study(study, progress=False)
    success = task_success(out)
    assert list(success["iteration"]) == [1, 2, 3]
    episodes = target_episodes(out, 1, "REAL-RAND/RAND", 0)
    task = get_task(1)
    for row in success.itertuples():
        manual = float(task.loss(episodes[row.iteration].states[1:],
                                 _attitude_space(episodes[row.iteration])).sum())
        assert row.task_loss == pytest.approx(manual, rel=1e-12)
        assert row.task_loss == pytest.approx(episode_task_loss(task, episodes[row.iteration]), rel=1e-12)
    # the narrow width raises the learner's loss wherever an angle is off: the columns differ
    assert (success["episode_loss"] > success["task_loss"] + 1e-6).all()
    assert (success["random_episode_loss"] > success["random_mean"]).all()
    half = success["task_loss"].tail(3).mean() <= 0.5 * success["random_mean"].iloc[0]
    assert (success["loss_half"] == half).all()
    outcome = run_outcomes(success).iloc[0]
    assert outcome["last3_loss"] == pytest.approx(success["task_loss"].tail(3).mean())
    assert outcome["last3_episode_loss"] == pytest.approx(success["episode_loss"].tail(3).mean())


def _attitude_space(episode):
    from sim.interface import StateSpace

    names = tuple(episode.metadata["state_names"])
    return StateSpace(names, ("",) * len(names), tuple(names.index(n) for n in ("roll", "pitch", "yaw")))


def test_prediction_calibration_reads_the_episodes_against_the_predictions(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    from transfer.plots import search_prediction, target_episodes
    from transfer.report import prediction_calibration
    from transfer.study import load_study, run_study

    out = tmp_path_factory.getbasetemp() / "smoke-full"  # shared with the engine and CLI tests
    run_study(load_study(Path(__file__).resolve().parents[1] / "studies" / "smoke.yaml",
                         overrides={"output": str(out)}), progress=False)
    z = prediction_calibration(out)
    assert list(z.columns) == ["task", "seed", "iteration", "angle", "max_abs_z"]
    assert set(z["iteration"]) == {1, 2} and set(z["angle"]) == {"roll", "pitch", "yaw"}
    assert (z["max_abs_z"] >= 0).all() and np.isfinite(z["max_abs_z"]).all()
    row = z[(z["iteration"] == 2) & (z["angle"] == "yaw")].iloc[0]
    p = search_prediction(out, 1, "REAL-RAND/RAND", int(row["seed"]), 2)
    p = p[p["entry"] == "yaw"].sort_values("step")
    episode = target_episodes(out, 1, "REAL-RAND/RAND", int(row["seed"]))[2]
    yaw = episode.states[: len(p), list(episode.metadata["state_names"]).index("yaw")]
    manual = np.abs((yaw - p["mean"].to_numpy()) / p["sd"].to_numpy())[1:].max()
    assert row["max_abs_z"] == pytest.approx(manual, rel=1e-12)
    assert prediction_calibration(out, setup="SIM-RAND/RAND")["task"].eq(1).all()


def test_run_outcomes_name_why_each_run_did_or_did_not_learn() -> None:
    from transfer.report import RUN_OUTCOMES, run_outcomes

    def run(task, seed, losses, predicted, success, random_mean=16.0):
        losses = np.asarray(losses, dtype=float)
        half = len(losses) >= 3 and losses[-3:].mean() <= 0.5 * random_mean
        return pd.DataFrame({"task": task, "seed": seed, "iteration": np.arange(1, len(losses) + 1),
                             "episode_loss": losses, "predicted_loss": predicted, "success": success,
                             "random_mean": random_mean, "loss_half": half})

    table = pd.concat([
        run(1, 0, [12, 7, 6, 5], [8, 6, 5, 5], [False, False, True, True]),  # learned
        run(1, 1, [15, 15, 15, 15], [14, 15, 15, 15], False),  # the search found nothing
        run(1, 2, [15, 14, 14, 15], [6, 5, 4, 5], False),  # predicted success, the robot disagreed
        run(1, 3, [9, 6, 6, 6], [6, 6, 6, 6], [False, False, False, False]),  # loss halved, criterion not
        run(2, 0, [12, 10, 10, 9], [9, 9, 9, 9], [False, True, True, True]),  # criterion, loss not halved
    ], ignore_index=True)
    out = run_outcomes(table).set_index(["task", "seed"])
    assert list(out["outcome"]) == ["learned", "search", "model", "criterion", "loss"]
    assert set(out["outcome"]) <= set(RUN_OUTCOMES)
    assert out.loc[(1, 2), "last3_predicted"] == pytest.approx(14 / 3)
    assert out.loc[(1, 2), "last3_loss"] == pytest.approx(43 / 3)
    assert out.loc[(1, 0), "random_mean"] == 16.0
    # a newer table beside it (task loss and the learner's own): each run reads the columns it has
    newer = run(3, 0, [6, 6, 6, 6], [6, 6, 6, 6], True).assign(
        task_loss=[5.0, 4.0, 4.0, 4.0], random_episode_loss=20.0)
    both = run_outcomes(pd.concat([table, newer], ignore_index=True)).set_index(["task", "seed"])
    assert both.loc[(3, 0), "last3_loss"] == 4.0 and both.loc[(3, 0), "last3_episode_loss"] == 6.0
    assert both.loc[(3, 0), "random_episode_loss"] == 20.0
    assert both.loc[(1, 2), "last3_loss"] == pytest.approx(43 / 3)
    assert both.loc[(1, 2), "random_episode_loss"] == 16.0


def test_compare_learners_pairs_two_learners_on_the_same_runs() -> None:
    from transfer.report import compare_learners

    def run(seed, losses, success, robot="source"):
        losses = np.asarray(losses, dtype=float)
        return pd.DataFrame({"task": 1, "seed": seed, "iteration": np.arange(1, len(losses) + 1),
                             "episode_loss": losses, "predicted_loss": losses, "success": success,
                             "random_mean": 16.0, "loss_half": losses[-3:].mean() <= 8.0, "robot": robot})

    a = pd.concat([
        run(0, [12, 7, 6, 5], [False, True, True, True]),  # learned, late 3
        run(1, [15, 15, 15, 15], False),  # search
        run(0, [9, 6, 6, 6], [False, False, False, False], robot="real"),  # criterion
    ], ignore_index=True)
    b = pd.concat([
        run(0, [15, 15, 15, 15], False),  # search
        run(1, [12, 6, 6, 6], [False, False, True, True]),  # learned, late 2
        run(0, [12, 7, 6, 5], [False, False, False, True], robot="real"),  # learned, late 1
    ], ignore_index=True)
    out = compare_learners(a, b).set_index("robot")
    assert out.loc["source", ["runs", "learned_a", "learned_b", "late_a", "late_b", "late_n"]].tolist() == [
        2, 1, 1, 3, 2, 6]
    assert out.loc["source", "only_a"] == "0" and out.loc["source", "only_b"] == "1"
    assert out.loc["source", "outcomes_a"] == "search 1" and out.loc["source", "outcomes_b"] == "search 1"
    real = out.loc["real", ["learned_a", "learned_b", "late_a", "late_b", "late_n"]]
    assert real.tolist() == [0, 1, 0, 1, 3]
    assert out.loc["real", "outcomes_a"] == "criterion 1" and out.loc["real", "only_b"] == "0"
    assert compare_learners(a, b, late=1).loc[0, "late_n"] == 2
    # unpaired tables are an error that says which runs are missing
    with pytest.raises(ValueError, match="different runs"):
        compare_learners(a, b[b["seed"] == 0])


def _reach_records(with_random_episodes: bool = False) -> pd.DataFrame:
    """Tabula rasa's curve 20 - k + seed (k = 1..10), an informed setup's 14 - k + seed (k = 0..10), a
    simulator setup's 30 - k (never as low as tabula rasa's last); two tasks with equal losses."""
    rows = []
    curves = ((TR, 20.0, 1.0, 1), (INFORMED, 14.0, 1.0, 0), (SIM, 30.0, 0.0, 1))
    for setup, start, slope_seed, first in curves:
        exp, pol = setup.split("/")
        for task in (1, 3):
            for seed in (0, 1, 2):
                for k in range(first, 11):
                    rows.append({"kind": "target", "setup": setup, "experience": exp, "policy": pol,
                                 "task": task, "seed": seed, "iteration": k,
                                 "episode_loss": start - k + slope_seed * seed})
    if with_random_episodes:
        rows += [{"kind": "target-rand", "setup": None, "experience": None, "policy": None, "task": task,
                  "seed": seed, "iteration": j, "episode_loss": 50.0}
                 for task in (1, 3) for seed in (0, 1, 2) for j in range(4)]
    return pd.DataFrame(rows)


def test_iterations_to_tabula_rasas_final_loss() -> None:
    from transfer.report import iterations_to_baseline_final

    reach = iterations_to_baseline_final(_reach_records(), TR, bootstrap_episodes=5, n_boot=300)
    reach = reach.set_index("setup")
    # tabula rasa ends at 10 + mean seed = 11; the informed setup is at 15 - k there: k = 4
    assert reach.loc[INFORMED, "to_baseline_final"] == 4
    # paired over seeds: every resample moves both curves by the same mean seed, so the interval is exact
    assert reach.loc[INFORMED, ["to_baseline_final_lo", "to_baseline_final_hi"]].tolist() == [4.0, 4.0]
    assert reach.loc[INFORMED, "target_episodes"] == 5 + 5  # J random ones, then iterations 0..4
    assert reach.loc[TR, "to_baseline_final"] == 10 and reach.loc[TR, "target_episodes"] == 5 + 10
    # never reached: N + 1, no episode count
    assert reach.loc[SIM, "to_baseline_final"] == 11 and reach.loc[SIM, "horizon"] == 10
    assert np.isnan(reach.loc[SIM, "target_episodes"])
    # J read from the random episodes' records when not given
    counted = iterations_to_baseline_final(_reach_records(True), TR, n_boot=50).set_index("setup")
    assert counted.loc[INFORMED, "target_episodes"] == 4 + 5
    # in the table and its Markdown
    tab = table1(_reach_records(), n_boot=100, bootstrap_episodes=5)
    assert tab.summary.set_index("setup").loc[INFORMED, "to_baseline_final"] == 4
    md = tab.to_markdown()
    assert "## Data: iterations until tabula rasa's final loss" in md
    assert "| REAL-RAND/SIM-FROM-SIM | 4 [4, 4] | 10 |" in md
    assert "| SIM-RAND/RAND | > 10 [> 10, > 10] | - |" in md


def test_which_setups_spend_the_targets_random_episodes() -> None:
    from transfer.study import Setup
    from transfer.study._units import reads_target_episodes

    spends = {name: reads_target_episodes(Setup.model_validate(name)) for name in (
        "REAL-RAND/RAND", "SIM-RAND/RAND", "SIM-ALL/SIM-FROM-SIM", "SIM-RAND/SIM-FROM-REAL",
        "SIM-CAL-RAND/RAND", "SIM-CAL-ALL/SIM-CAL-FROM-SIM", "REAL-RAND/RAND/GP-SIM-PRIOR",
    )}
    assert spends == {
        "REAL-RAND/RAND": True, "SIM-RAND/RAND": False, "SIM-ALL/SIM-FROM-SIM": False,
        "SIM-RAND/SIM-FROM-REAL": True,  # its policy learned in the simulator from REAL-RAND
        "SIM-CAL-RAND/RAND": True, "SIM-CAL-ALL/SIM-CAL-FROM-SIM": True,  # calibrated against REAL-RAND
        "REAL-RAND/RAND/GP-SIM-PRIOR": True,
    }
