"""Table I and its statistics, from a results directory's iteration records.

How the numbers are made (the paper ran one seed; this reports every seed):

1. For each target learning run (setup, task, seed) take the cumulative loss of each learning iteration
   ``k = 1..N`` (iteration 1 is the first episode whose policy was optimised on the target model;
   iteration 0, the initial policy run as is, is reported separately as ``iteration0``).
2. Average over tasks, per iteration: the learning curve ``c_s(k)`` of the setup for seed ``s``.
3. Per seed: ``first = c_s(1)``, ``min``, ``mean`` and ``max`` of ``c_s`` over ``k`` (the per-seed table).
4. Per setup: the mean over seeds of each, with a percentile bootstrap confidence interval of that mean
   (resampling seeds; undefined with one seed).
5. Probability of improvement over tabula rasa (REAL-RAND/RAND): over every (task, seed) pair, the chance
   that the setup's mean loss over iterations is lower than tabula rasa's on the same task and seed (ties
   count one half), with a bootstrap interval over pairs (Agarwal et al. 2021).
6. Paired difference to tabula rasa: the mean over the same (task, seed) pairs of the setup's mean loss
   minus tabula rasa's (negative: the setup does better), with a bootstrap interval over pairs.
7. Data to tabula rasa's final loss: the first iteration (0: the initial policy, where the setup runs one)
   at which the setup's curve, averaged over seeds, is at or below tabula rasa's at its last iteration,
   with a bootstrap interval over seeds, and the target episodes run by then
   (:func:`iterations_to_baseline_final`).
8. What calibration changes: each calibrated setup against its uncalibrated twin (``Setup.twin``: the
   source simulator in place of the calibrated one), as in 5 and 6 but with the twin as the baseline
   (:func:`calibration_effect`), where the study has both.

Rows: the paper's setups first (in the study's order), then the setups beyond the paper
(``transfer.study._config``: calibrated simulators, prior means).

Absolute losses depend on the loss function, the episode length and the robots; the paper's values are
printed beside ours for the ordering of the setups (``rank``), not for equality. Where the study's protocol
differs from the paper's (its tasks are not 1, 3, 4 and 6, or its episodes are not 20 s), the paper's
columns are marked as not comparable and the table says why.

What the seeds can support: bootstrap intervals need at least :data:`MIN_SEEDS_FOR_INTERVAL` seeds, and
the probability of improvement at least :data:`MIN_PAIRS_FOR_PROBABILITY` (task, seed) pairs; with fewer the
table prints no interval or probability and says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from transfer.study._config import PAPER_SETUPS, TABULA_RASA, Setup
from transfer.study._store import ResultsStore, write_parquet, write_text

PAPER_TABLE1: dict[tuple[str, str], dict[str, float]] = {
    ("REAL-RAND", "RAND"): {"first": 7.84, "min": 5.11, "mean": 8.22, "max": 8.70},
    ("SIM-RAND", "RAND"): {"first": 14.28, "min": 10.29, "mean": 12.42, "max": 14.50},
    ("REAL-RAND", "SIM-FROM-SIM"): {"first": 13.61, "min": 10.26, "mean": 12.88, "max": 14.42},
    ("REAL-RAND", "SIM-FROM-REAL"): {"first": 11.03, "min": 8.78, "mean": 11.35, "max": 13.53},
    ("SIM-ALL", "SIM-FROM-SIM"): {"first": 13.72, "min": 11.35, "mean": 12.62, "max": 13.72},
    ("MIXED-ALL", "SIM-FROM-REAL"): {"first": 11.78, "min": 8.50, "mean": 10.80, "max": 12.48},
}
"""Meger et al. 2015, Table I: cumulative loss per learning iteration averaged over tasks 1, 3, 4, 6."""

STATS = ("first", "min", "mean", "max")

PAPER_TASKS = (1, 3, 4, 6)
"""The tasks the paper's Table I averages over."""

PAPER_EPISODE_LENGTH = 20
"""Control periods per episode we take the paper to have used (its figures span about 20 s at 1 Hz)."""

MIN_SEEDS_FOR_INTERVAL = 3
"""Fewest seeds a bootstrap interval of a mean over seeds is computed from."""

MIN_PAIRS_FOR_PROBABILITY = 5
"""Fewest (task, seed) pairs a probability of improvement over tabula rasa is computed from."""


@dataclass
class Table1:
    """Table I of a study, with per-seed values and comparisons.

    Args:
        summary: one row per setup: ``setup, experience, policy, paper_row, n_seeds, n_tasks``, then for
            each statistic ``first, min, mean, max`` its value (mean over seeds) and ``*_lo``/``*_hi``
            bootstrap bounds, ``paper_*`` values, ``rank``/``paper_rank`` (by mean loss), ``iteration0``,
            ``p_improve`` with ``p_improve_lo``/``p_improve_hi`` (probability of beating tabula rasa), and
            ``diff`` with ``diff_lo``/``diff_hi`` (paired mean loss difference to tabula rasa; ``prior``: the
            setup's prior mean, empty for none), ``to_baseline_final`` with ``_lo``/``_hi``, ``horizon``
            and ``target_episodes`` (:func:`iterations_to_baseline_final`, against tabula rasa).
        per_seed: one row per (setup, seed): ``first, min, mean, max`` of the task-averaged curve.
        curves: one row per (setup, seed, iteration): ``loss`` averaged over tasks.
        confidence: level of the intervals.
        tasks: the tasks averaged over.
        episode_length: control periods per episode of the study (``None``: not known; a tuple: each
            task's own, in the order of ``tasks``).
        calibration: :func:`calibration_effect` (each calibrated setup against its uncalibrated twin; empty
            or ``None`` when the study has no such pair).
    """

    summary: pd.DataFrame
    per_seed: pd.DataFrame
    curves: pd.DataFrame
    confidence: float
    tasks: tuple[int, ...]
    episode_length: int | tuple[int, ...] | None = None
    calibration: pd.DataFrame | None = None

    def paper_differences(self) -> list[str]:
        """How this study's protocol differs from the paper's Table I (empty: the paper's columns compare)."""
        out = []
        if self.tasks != PAPER_TASKS:
            out.append(f"it averages {_tasks_phrase(self.tasks)}, the paper tasks 1, 3, 4 and 6")
        if self.episode_length is None:
            out.append("its episode length is not known")
        elif isinstance(self.episode_length, tuple):
            if set(self.episode_length) != {PAPER_EPISODE_LENGTH}:
                pairs = zip(self.tasks, self.episode_length, strict=False)
                lengths = ", ".join(f"task {t}: {n}" for t, n in pairs)
                out.append(f"its episodes are each task's own ({lengths} control periods), the paper's 20 s")
        elif self.episode_length != PAPER_EPISODE_LENGTH:
            out.append(f"its episodes are {self.episode_length} control periods, the paper's 20 s")
        return out

    def to_markdown(self) -> str:
        """The three tables as Markdown."""
        pct = int(round(self.confidence * 100))
        differences = self.paper_differences()
        mark = "†" if differences else ""
        seeds = int(self.summary["n_seeds"].max()) if len(self.summary) else 0
        lines = [
            f"# Table I: cumulative loss per learning iteration, averaged over {_tasks_phrase(self.tasks)}",
            "",
            f"Ours: mean over seeds{f' [{pct}% bootstrap CI]' if seeds >= MIN_SEEDS_FOR_INTERVAL else ''}; "
            "paper: Meger et al. 2015, Table I (one seed, the real Aqua). Lower is better. `rank` orders "
            "setups by mean loss (1 = best).",
            "",
        ]
        if differences:
            lines += [
                f"{mark} The paper's columns are not comparable with ours: " + "; ".join(differences) + ". "
                "They are shown for the paper's ordering of the setups only.",
                "",
            ]
        if seeds < MIN_SEEDS_FOR_INTERVAL:
            lines += [
                f"No confidence intervals: {seeds} seed(s) per setup; an interval over seeds needs at least "
                f"{MIN_SEEDS_FOR_INTERVAL}.",
                "",
            ]
        pairs = self.summary["n_pairs"].dropna() if "n_pairs" in self.summary else pd.Series(dtype=float)
        if len(pairs) and pairs.max() < MIN_PAIRS_FOR_PROBABILITY:
            lines += [
                f"No P(beats tabula rasa): {int(pairs.max())} (task, seed) pair(s) per setup; it needs at "
                f"least {MIN_PAIRS_FOR_PROBABILITY}.",
                "",
            ]
        head = ["paper row", "setup", "seeds"]
        head += [f"{s} (ours)" for s in STATS] + [f"{s} (paper{mark})" for s in STATS]
        head += [f"rank (ours / paper{mark})", "iteration 0", "P(beats tabula rasa)", "minus tabula rasa"]
        rows = []
        for r in self.summary.itertuples(index=False):
            row = [
                str(int(r.paper_row)) if not pd.isna(r.paper_row) else "-",
                str(r.setup),
                str(r.n_seeds),
            ]
            for s in STATS:
                row.append(_with_ci(getattr(r, s), getattr(r, f"{s}_lo"), getattr(r, f"{s}_hi")))
            for s in STATS:
                paper = getattr(r, f"paper_{s}")
                row.append(_num(paper) + (mark if not pd.isna(paper) else ""))
            row.append(f"{_int(r.rank)} / {_int(r.paper_rank)}")
            row.append(_num(r.iteration0))
            row.append(_with_ci(r.p_improve, r.p_improve_lo, r.p_improve_hi))
            row.append(_with_ci(r.diff, r.diff_lo, r.diff_hi))
            rows.append(row)
        lines += _md_table(head, rows)
        lines += self._reach_markdown()
        lines += self._calibration_markdown()
        lines += ["", "## Per seed (task-averaged curve of each seed)", ""]
        seed_rows = [
            [r.setup, str(r.seed)] + [_num(getattr(r, s)) for s in STATS]
            for r in self.per_seed.itertuples(index=False)
        ]
        lines += _md_table(["setup", "seed", *STATS], seed_rows)
        return "\n".join(lines) + "\n"

    def _reach_markdown(self) -> list[str]:
        """The section on the data each setup needs to reach tabula rasa's final loss (empty without it)."""
        if "to_baseline_final" not in self.summary or self.summary["to_baseline_final"].isna().all():
            return []
        pct = int(round(self.confidence * 100))

        def its(value: float, horizon: float) -> str:
            return "-" if pd.isna(value) else (f"> {int(horizon)}" if value > horizon else str(int(value)))

        rows = []
        for r in self.summary.itertuples(index=False):
            k = its(r.to_baseline_final, r.horizon)
            if not pd.isna(r.to_baseline_final_lo):
                k += f" [{its(r.to_baseline_final_lo, r.horizon)}, {its(r.to_baseline_final_hi, r.horizon)}]"
            rows.append([str(r.setup), k, _int(r.target_episodes)])
        return [
            "",
            "## Data: iterations until tabula rasa's final loss",
            "",
            "The first iteration at which the setup's loss (averaged over tasks, then seeds) is at or below "
            "tabula rasa's at its last iteration (0: the setup's initial policy, before any learning on the "
            f"target; `> N`: not within its N iterations), [{pct}% bootstrap CI over seeds]. Target "
            "episodes: those run on the target by then, the J random ones included where the setup reads "
            "them (directly, or through a simulated run from them or a calibration against them).",
            "",
            *_md_table(["setup", "iterations", "target episodes"], rows),
        ]

    def _calibration_markdown(self) -> list[str]:
        """The section on each calibrated setup against its uncalibrated twin (empty without a pair)."""
        if self.calibration is None or self.calibration.empty:
            return []
        pct = int(round(self.confidence * 100))
        rows = [
            [str(r.setup), str(r.twin), _with_ci(r.diff, r.diff_lo, r.diff_hi),
             _with_ci(r.p_lower, r.p_lower_lo, r.p_lower_hi), str(int(r.n_pairs))]
            for r in self.calibration.itertuples(index=False)
        ]
        return [
            "",
            "## What calibration changes: each calibrated setup against its uncalibrated twin",
            "",
            "The twin is the same setup with the source simulator in place of the calibrated one. Minus the "
            "twin: the mean over (task, seed) pairs of the setup's mean loss minus the twin's (negative: "
            f"calibration lowered the loss), [{pct}% bootstrap CI over pairs]; P(below the twin): the "
            "fraction of pairs where it is lower (ties count one half).",
            "",
            *_md_table(["setup", "uncalibrated twin", "minus the twin", "P(below the twin)", "pairs"], rows),
        ]

    def write(self, folder: str | Path) -> dict[str, Path]:
        """Write ``table1.md``, ``table1.csv``, ``table1_per_seed.csv`` and ``curves.csv`` into ``folder``
        (and ``table1_calibration.csv`` where the study has calibrated setups beside their twins).

        Returns:
            Name → path of each file written.
        """
        folder = Path(folder)
        out = {
            "markdown": folder / "table1.md",
            "csv": folder / "table1.csv",
            "per_seed": folder / "table1_per_seed.csv",
            "curves": folder / "curves.csv",
        }
        write_text(out["markdown"], self.to_markdown())
        write_text(out["csv"], self.summary.to_csv(index=False))
        write_text(out["per_seed"], self.per_seed.to_csv(index=False))
        write_text(out["curves"], self.curves.to_csv(index=False))
        if self.calibration is not None and not self.calibration.empty:
            out["calibration"] = folder / "table1_calibration.csv"
            write_text(out["calibration"], self.calibration.to_csv(index=False))
        return out


def _tasks_phrase(tasks: tuple[int, ...]) -> str:
    """``task 1`` / ``tasks 1 and 3`` / ``tasks 1, 3, 4 and 6``."""
    names = [str(t) for t in tasks]
    if len(names) == 1:
        return f"task {names[0]}"
    return "tasks " + ", ".join(names[:-1]) + " and " + names[-1]


def _num(value: Any) -> str:
    return "-" if value is None or pd.isna(value) else f"{value:.2f}"


def _int(value: Any) -> str:
    return "-" if value is None or pd.isna(value) else str(int(value))


def _with_ci(value: float, lo: float, hi: float) -> str:
    if pd.isna(value):
        return "-"
    if pd.isna(lo) or pd.isna(hi):
        return f"{value:.2f}"
    return f"{value:.2f} [{lo:.2f}, {hi:.2f}]"


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(row) + " |" for row in rows]
    return out


def learning_records(records: pd.DataFrame) -> pd.DataFrame:
    """The target learning iterations (``kind == "target"``, iteration >= 1) of a records table."""
    _require(records, ["kind", "setup", "task", "seed", "iteration", "episode_loss"])
    sel = records[(records["kind"] == "target") & (records["iteration"] >= 1)]
    return sel.reset_index(drop=True)


def _require(frame: pd.DataFrame, columns: list[str]) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(f"records lack columns {missing}; they have {list(frame.columns)}")


def bootstrap_ci(
    values: np.ndarray, *, confidence: float = 0.95, n_boot: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``.

    Args:
        values: `n` samples (one per seed).
        confidence: interval level.
        n_boot: bootstrap resamples.
        seed: resampling seed (the intervals are reproducible).

    Returns:
        ``(low, high)``; ``(nan, nan)`` with fewer than two values.
    """
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if values.size < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.size, size=(n_boot, values.size))
    means = values[idx].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


def _pair(scores: pd.DataFrame, setup: str, baseline: str) -> pd.DataFrame:
    """``setup``'s scores ``x`` beside ``baseline``'s ``y`` on the same (task, seed), pairs with a missing
    side dropped (empty when there is none)."""
    def of(name: str) -> pd.Series:
        return scores[scores["setup"] == name].set_index(["task", "seed"])["score"]

    return pd.concat([of(setup).rename("x"), of(baseline).rename("y")], axis=1, join="inner").dropna()


def _paired(scores: pd.DataFrame, baseline: str) -> list[tuple[str, pd.DataFrame]]:
    """Per setup (in order of appearance): :func:`_pair` against ``baseline``."""
    return [(setup, _pair(scores, setup, baseline)) for setup in dict.fromkeys(scores["setup"])]


def _lower_fraction(joined: pd.DataFrame) -> np.ndarray:
    """Per pair: 1 where ``x < y``, 1/2 on a tie, else 0."""
    return (joined["x"] < joined["y"]).to_numpy(float) + 0.5 * (joined["x"] == joined["y"]).to_numpy(float)


def calibration_effect(
    scores: pd.DataFrame,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """What calibration changes: each calibrated setup against its uncalibrated twin (``Setup.twin``).

    Args:
        scores: columns ``setup, task, seed, score`` (lower is better); setups are named as in records.
        confidence: interval level.
        n_boot: bootstrap resamples of the (task, seed) pairs.
        seed: resampling seed.

    Returns:
        One row per calibrated setup whose twin is in ``scores`` (in order of appearance): ``setup, twin,
        diff, diff_lo, diff_hi`` (mean paired difference, setup minus twin; negative: calibration lowered the
        loss), ``p_lower, p_lower_lo, p_lower_hi`` (fraction of pairs where the setup is lower, ties one
        half; NaN with fewer than :data:`MIN_PAIRS_FOR_PROBABILITY` pairs) and ``n_pairs``.
    """
    columns = ["setup", "twin", "diff", "diff_lo", "diff_hi", "p_lower", "p_lower_lo", "p_lower_hi",
               "n_pairs"]
    names = list(dict.fromkeys(scores["setup"]))
    rows = []
    for name in names:
        try:
            twin = Setup.model_validate(name).twin
        except ValueError:  # not a setup name of this version: no twin to compare with
            continue
        if twin is None or twin.name not in names:
            continue
        joined = _pair(scores, name, twin.name)
        if joined.empty:
            continue
        d = (joined["x"] - joined["y"]).to_numpy(float)
        wins = _lower_fraction(joined)
        enough = wins.size >= MIN_PAIRS_FOR_PROBABILITY
        lo, hi = bootstrap_ci(d, confidence=confidence, n_boot=n_boot, seed=seed)
        plo, phi = bootstrap_ci(wins, confidence=confidence, n_boot=n_boot, seed=seed)
        rows.append({"setup": name, "twin": twin.name, "diff": float(d.mean()), "diff_lo": lo, "diff_hi": hi,
                     "p_lower": float(wins.mean()) if enough else np.nan,
                     "p_lower_lo": plo if enough else np.nan, "p_lower_hi": phi if enough else np.nan,
                     "n_pairs": int(d.size)})
    return pd.DataFrame(rows, columns=columns)


def probability_of_improvement(
    scores: pd.DataFrame,
    baseline: str,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """Probability that each setup has a lower score than ``baseline`` on the same (task, seed).

    Args:
        scores: columns ``setup, task, seed, score`` (lower is better).
        baseline: the setup compared against.
        confidence: interval level.
        n_boot: bootstrap resamples of the (task, seed) pairs.
        seed: resampling seed.

    Returns:
        One row per setup: ``setup, p_improve, p_improve_lo, p_improve_hi, n_pairs``; NaN where the
        baseline or the setup has no paired run.
    """
    rows = []
    for setup, joined in _paired(scores, baseline):
        if joined.empty:
            rows.append(
                {
                    "setup": setup,
                    "p_improve": np.nan,
                    "p_improve_lo": np.nan,
                    "p_improve_hi": np.nan,
                    "n_pairs": 0,
                }
            )
            continue
        wins = _lower_fraction(joined)
        lo, hi = bootstrap_ci(wins, confidence=confidence, n_boot=n_boot, seed=seed)
        rows.append(
            {
                "setup": setup,
                "p_improve": float(wins.mean()),
                "p_improve_lo": lo,
                "p_improve_hi": hi,
                "n_pairs": int(wins.size),
            }
        )
    return pd.DataFrame(rows)


def paired_difference(
    scores: pd.DataFrame,
    baseline: str,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """Mean paired difference of each setup's score to ``baseline``'s on the same (task, seed).

    Args:
        scores: columns ``setup, task, seed, score`` (lower is better).
        baseline: the setup compared against.
        confidence: interval level.
        n_boot: bootstrap resamples of the (task, seed) pairs.
        seed: resampling seed.

    Returns:
        One row per setup: ``setup, diff, diff_lo, diff_hi, n_pairs`` (``diff`` < 0: lower loss than the
        baseline); NaN where there is no pair.
    """
    rows = []
    for setup, joined in _paired(scores, baseline):
        d = (joined["x"] - joined["y"]).to_numpy(float)
        lo, hi = bootstrap_ci(d, confidence=confidence, n_boot=n_boot, seed=seed)
        rows.append({"setup": setup, "diff": float(d.mean()) if d.size else np.nan, "diff_lo": lo,
                     "diff_hi": hi, "n_pairs": int(d.size)})
    return pd.DataFrame(rows, columns=["setup", "diff", "diff_lo", "diff_hi", "n_pairs"])


def iterations_to_baseline_final(
    records: pd.DataFrame,
    baseline: str,
    *,
    bootstrap_episodes: int | None = None,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """Data each setup needs on the target to reach ``baseline``'s final loss.

    The baseline's final loss is its task-averaged learning curve at its last iteration, averaged over
    seeds. A setup's value is the first iteration ``k`` (0: its initial policy, for a setup that runs one)
    at which its own task-averaged curve, averaged over the same seeds, is at or below it; a setup that does
    not get there within its iterations gets ``N + 1`` (printed ``> N``). The interval resamples the seeds
    (the same resampled seeds for the setup and the baseline; percentile bootstrap; from
    :data:`MIN_SEEDS_FOR_INTERVAL` seeds on).

    Args:
        records: a study's records (``kind == "target"`` rows, iterations 0..N, are used; with
            ``bootstrap_episodes`` unknown, the ``target-rand`` rows give it).
        baseline: the setup whose final loss is the bar (tabula rasa).
        bootstrap_episodes: random-command episodes J a setup that reads REAL-RAND spent on the target.
        confidence: interval level.
        n_boot: bootstrap resamples of the seeds.
        seed: resampling seed.

    Returns:
        One row per setup: ``setup, to_baseline_final, to_baseline_final_lo, to_baseline_final_hi,
        horizon`` (the setup's last iteration N), ``target_episodes`` (episodes run on the target up to and
        including iteration ``to_baseline_final``: its own iterations plus the J random ones where the setup
        reads them, directly or through a simulated run or a calibration; NaN when not reached or J is not
        known) and ``n_seeds`` (seeds shared with the baseline). Empty when the baseline has no runs.
    """
    from transfer.study._config import Setup
    from transfer.study._units import reads_target_episodes

    _require(records, ["kind", "setup", "task", "seed", "iteration", "episode_loss"])
    columns = ["setup", "to_baseline_final", "to_baseline_final_lo", "to_baseline_final_hi", "horizon",
               "target_episodes", "n_seeds"]
    target = records[records["kind"] == "target"]
    if bootstrap_episodes is None:
        rand = records[records["kind"] == "target-rand"]
        bootstrap_episodes = int(rand.groupby(["task", "seed"]).size().max()) if not rand.empty else None
    # seed x iteration matrices of the task-averaged curve, per setup
    curves = {
        setup: grp.groupby(["seed", "iteration"])["episode_loss"].mean().unstack("iteration").sort_index(
            axis=1
        )
        for setup, grp in target.groupby("setup", sort=False)
    }
    if baseline not in curves:
        return pd.DataFrame(columns=columns)
    base = curves[baseline]
    alpha = (1.0 - confidence) / 2.0
    rows = []
    for setup, mine in curves.items():
        seeds = mine.index.intersection(base.index)
        if seeds.empty:
            continue
        x = mine.loc[seeds].to_numpy(np.float64)  # seeds x iterations of the setup
        bar = base.loc[seeds].iloc[:, -1].to_numpy(np.float64)  # the baseline's last iteration, per seed
        iterations = mine.columns.to_numpy(int)
        horizon = int(iterations.max())
        k = int(_first_reach(x, bar, iterations, np.arange(len(seeds))[None, :])[0])
        lo = hi = np.nan
        if len(seeds) >= MIN_SEEDS_FOR_INTERVAL:
            rng = np.random.default_rng(seed)
            ks = _first_reach(x, bar, iterations, rng.integers(0, len(seeds), size=(n_boot, len(seeds))))
            lo, hi = float(np.quantile(ks, alpha)), float(np.quantile(ks, 1.0 - alpha))
        episodes = np.nan
        if k <= horizon and bootstrap_episodes is not None:
            spent = bootstrap_episodes if reads_target_episodes(Setup.model_validate(setup)) else 0
            episodes = spent + int((iterations <= k).sum())
        rows.append({"setup": setup, "to_baseline_final": k, "to_baseline_final_lo": lo,
                     "to_baseline_final_hi": hi, "horizon": horizon, "target_episodes": episodes,
                     "n_seeds": len(seeds)})
    return pd.DataFrame(rows, columns=columns)


def _first_reach(x: np.ndarray, bar: np.ndarray, iterations: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The first iteration at which each resample of seeds reaches its bar.

    Args:
        x: `S x K` curves (seeds x iterations; NaN where a seed has not run an iteration).
        bar: `S` the bar's value per seed (the baseline's last iteration).
        iterations: `K` the iteration numbers of ``x``'s columns, increasing.
        idx: `B x S` resampled seed indices.

    Returns:
        `B` iterations; ``iterations.max() + 1`` where a resample's mean curve never gets to its mean bar.
    """
    curve = np.nanmean(x[idx], axis=-2)  # B x K
    hit = curve <= np.nanmean(bar[idx], axis=-1)[..., None]
    return np.where(hit.any(axis=-1), iterations[hit.argmax(axis=-1)], iterations.max() + 1)


def report_order(setups: list[str]) -> list[str]:
    """``setups`` with the paper's six (those present) first, each group in its given order."""
    def in_paper(name: str) -> bool:
        parts = name.split("/")
        return len(parts) == 2 and (parts[0], parts[1]) in PAPER_SETUPS

    return [s for s in setups if in_paper(s)] + [s for s in setups if not in_paper(s)]


def table1(
    records: pd.DataFrame,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
    setups: list[str] | None = None,
    episode_length: int | tuple[int, ...] | None = None,
    bootstrap_episodes: int | None = None,
) -> Table1:
    """Compute Table I from iteration records (see the module docstring for the method).

    Args:
        records: a study's records (``ResultsStore.records()``).
        confidence: level of every interval.
        n_boot: bootstrap resamples.
        seed: bootstrap seed.
        setups: the order of the rows (default: as they first appear in the records, the study's order).
        episode_length: the study's control periods per episode (whether the paper's columns compare).
        bootstrap_episodes: the study's random-command episodes J, for the target episodes a setup has
            run by the time it reaches tabula rasa's final loss (default: counted from the records).

    Returns:
        The :class:`Table1`.

    Raises:
        ValueError: the records hold no target learning iterations.
    """
    learn = learning_records(records)
    if learn.empty:
        raise ValueError("no target learning iterations in these records (has the study run?)")
    order = report_order(list(setups or dict.fromkeys(records.loc[records["kind"] == "target", "setup"])))
    tasks = tuple(sorted(int(t) for t in learn["task"].unique()))
    curves = (
        learn.groupby(["setup", "seed", "iteration"], sort=False)["episode_loss"]
        .mean()
        .rename("loss")
        .reset_index()
    )
    per_seed_rows = []
    for (setup, s), grp in curves.groupby(["setup", "seed"], sort=False):
        grp = grp.sort_values("iteration")
        c = grp["loss"].to_numpy()
        per_seed_rows.append(
            {
                "setup": setup,
                "seed": int(s),
                "first": c[0],
                "min": c.min(),
                "mean": c.mean(),
                "max": c.max(),
                "iterations": int(len(c)),
            }
        )
    per_seed = pd.DataFrame(per_seed_rows)
    per_seed["setup"] = pd.Categorical(per_seed["setup"], categories=order, ordered=True)
    per_seed = per_seed.sort_values(["setup", "seed"]).reset_index(drop=True)
    per_seed["setup"] = per_seed["setup"].astype(str)

    scores = learn.groupby(["setup", "task", "seed"], sort=False)["episode_loss"].mean().rename("score")
    baseline = f"{TABULA_RASA[0]}/{TABULA_RASA[1]}"
    p_imp = probability_of_improvement(
        scores.reset_index(), baseline, confidence=confidence, n_boot=n_boot, seed=seed
    ).set_index("setup")
    diffs = paired_difference(
        scores.reset_index(), baseline, confidence=confidence, n_boot=n_boot, seed=seed
    ).set_index("setup")

    calibration = calibration_effect(scores.reset_index(), confidence=confidence, n_boot=n_boot, seed=seed)
    calibration = calibration.set_index("setup").reindex([s for s in order if s in set(calibration["setup"])])
    calibration = calibration.reset_index()

    reach = iterations_to_baseline_final(
        records, baseline, bootstrap_episodes=bootstrap_episodes, confidence=confidence, n_boot=n_boot,
        seed=seed,
    ).set_index("setup")

    init = records[(records["kind"] == "target") & (records["iteration"] == 0)]
    init_mean = init.groupby("setup")["episode_loss"].mean() if not init.empty else pd.Series(dtype=float)

    rows = []
    for setup in order:
        exp, pol, *prior = setup.split("/")
        ps = per_seed[per_seed["setup"] == setup]
        paper_key = (exp, pol) if not prior else None
        row: dict[str, Any] = {
            "setup": setup,
            "experience": exp,
            "policy": pol,
            "paper_row": PAPER_SETUPS.index(paper_key) + 1 if paper_key in PAPER_SETUPS else np.nan,
            "n_seeds": int(len(ps)),
            "n_tasks": int(learn.loc[learn["setup"] == setup, "task"].nunique()),
        }
        for stat in STATS:
            vals = ps[stat].to_numpy(float)
            row[stat] = float(vals.mean()) if vals.size else np.nan
            row[f"{stat}_lo"], row[f"{stat}_hi"] = (
                bootstrap_ci(vals, confidence=confidence, n_boot=n_boot, seed=seed)
                if vals.size >= MIN_SEEDS_FOR_INTERVAL
                else (np.nan, np.nan)
            )
        paper = PAPER_TABLE1.get(paper_key, {}) if paper_key is not None else {}
        for stat in STATS:
            row[f"paper_{stat}"] = paper.get(stat, np.nan)
        row["iteration0"] = float(init_mean.get(setup, np.nan))
        known = setup in p_imp.index and setup != baseline
        row["n_pairs"] = int(p_imp["n_pairs"].get(setup, 0)) if known else np.nan
        enough = known and row["n_pairs"] >= MIN_PAIRS_FOR_PROBABILITY
        for col in ("p_improve", "p_improve_lo", "p_improve_hi"):
            row[col] = float(p_imp[col].get(setup, np.nan)) if enough else np.nan
        for col in ("diff", "diff_lo", "diff_hi"):
            row[col] = float(diffs[col].get(setup, np.nan)) if enough else np.nan
        row["prior"] = prior[0] if prior else ""
        for col in ("to_baseline_final", "to_baseline_final_lo", "to_baseline_final_hi", "horizon",
                    "target_episodes"):
            row[col] = float(reach[col].get(setup, np.nan)) if setup in reach.index else np.nan
        rows.append(row)
    summary = pd.DataFrame(rows)
    summary["rank"] = summary["mean"].rank(method="min").astype("Int64")
    summary["paper_rank"] = summary["paper_mean"].rank(method="min")
    return Table1(
        summary=summary,
        per_seed=per_seed,
        curves=curves,
        confidence=confidence,
        tasks=tasks,
        episode_length=episode_length,
        calibration=calibration,
    )


def robot_utilisation(results: str | Path) -> dict[str, float] | None:
    """Single-robot mode: how busy the one target robot was.

    Args:
        results: a results directory.

    Returns:
        ``None`` if the study did not run in single-robot mode; else ``episodes``, ``busy_seconds`` (time
        spent running episodes), ``span_seconds`` (first episode start to last episode end),
        ``utilisation`` (busy / span), ``mean_wait_seconds`` (queueing before an episode started) and
        ``max_queue`` (most learning runs waiting for the robot at once).
    """
    path = Path(results) / "robot.parquet"
    if not path.exists():
        return None
    log = pd.read_parquet(path)
    if log.empty:
        return None
    busy = float((log["end"] - log["start"]).sum())
    span = float(log["end"].max() - log["start"].min())
    events = sorted([(t, 1) for t in log["requested"]] + [(t, -1) for t in log["start"]])
    depth = max_depth = 0
    for _, d in events:
        depth += d
        max_depth = max(max_depth, depth)
    return {
        "episodes": int(len(log)),
        "busy_seconds": busy,
        "span_seconds": span,
        "utilisation": busy / span if span > 0 else float("nan"),
        "mean_wait_seconds": float((log["start"] - log["requested"]).mean()),
        "max_queue": int(max_depth),
    }


def _episode_lengths(study: Any, records: pd.DataFrame) -> int | tuple[int, ...]:
    """The study's episode length, or each reported task's own (``robot.episode_length: task``)."""
    if study.robot.episode_length != "task":
        return int(study.robot.episode_length)
    tasks = sorted(int(t) for t in learning_records(records)["task"].unique())
    return tuple(study.episode_length(t) for t in tasks)


def wilson_interval(passed: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a pass rate from ``passed`` of ``n`` trials; ``(0, 1)``
    for ``n = 0``."""
    if n == 0:
        return 0.0, 1.0
    p = passed / n
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z / (1 + z**2 / n) * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def task_success(results: str | Path, setup: str = f"{TABULA_RASA[0]}/{TABULA_RASA[1]}") -> pd.DataFrame:
    """Did each learning iteration's episode do its task? One row per target iteration of ``setup``:
    ``task, seed, iteration``; ``episode_loss`` and ``predicted_loss`` (the loss the learner optimised, and
    what its policy search expected of that policy); ``task_loss``, the episode's loss in the task's own
    terms (``sim.tasks.Task.loss`` summed over steps ``t >= 1``: the same as ``episode_loss`` unless the study
    shapes the learner's loss, ``learning.loss_width``); ``success`` and one ``margin_<criterion>`` column
    per criterion (error / tolerance, ``sim.tasks.Task.success_margins``); and per run (the same value on
    every row) ``random_mean``, the mean task loss of its random episodes, ``random_episode_loss``, their
    mean in the learner's loss, and ``loss_half``, the mean task loss of the last three iterations at most
    half of ``random_mean``. The run criterion is so judged in the task's loss, whatever loss a learner
    optimises: runs with differently shaped losses stay comparable.

    Raises:
        ResultsError: the results keep no episode logs for a run (the criteria need the states).
    """
    from sim.tasks import get_task
    from transfer.study._config import Setup
    from transfer.study._store import ResultsError
    from transfer.study._units import Unit
    from transfer.study._worker import read_episodes

    store = ResultsStore(results)
    study = store.study()
    records = store.records()
    chosen = Setup.model_validate(setup)
    rows = []
    for task_number in study.tasks:
        task = get_task(task_number)
        for seed in study.seeds:
            unit = Unit("target", task_number, seed, chosen)
            sel = records[(records["unit"] == unit.id) & (records["iteration"] >= 1)].sort_values("iteration")
            if sel.empty:
                continue
            rand_unit = Unit("target-rand", task_number, seed)
            rand = records[(records["unit"] == rand_unit.id)]
            random_episode_loss = float(rand["episode_loss"].mean()) if len(rand) else float("nan")
            rand_path = store.unit_dir(rand_unit.id) / "episodes.parquet"
            if len(rand) and not rand_path.exists():
                raise ResultsError(f"{rand_path} is missing: the loss half needs the random episodes' states")
            random_episodes = read_episodes(rand_path) if len(rand) else []
            random_losses = [episode_task_loss(task, ep) for ep in random_episodes]
            random_mean = float(np.mean(random_losses)) if random_losses else float("nan")
            run = []
            for rec in sel.itertuples(index=False):
                path = store.unit_dir(unit.id) / "episodes" / f"iter_{int(rec.iteration):03d}.parquet"
                if not path.exists():
                    raise ResultsError(f"{path} is missing: the task criteria need the episodes' states")
                episode = read_episodes(path)[0]
                margins = task.success_margins(episode.states, _task_space(episode))
                run.append({
                    "task": task_number, "seed": seed, "iteration": int(rec.iteration),
                    "episode_loss": float(rec.episode_loss), "predicted_loss": float(rec.predicted_loss),
                    "task_loss": episode_task_loss(task, episode),
                    "success": all(m <= 1 for m in margins.values()),
                    **{f"margin_{k}": v for k, v in margins.items()},
                    "random_mean": random_mean, "random_episode_loss": random_episode_loss,
                })
            losses = np.array([r["task_loss"] for r in run])
            loss_half = bool(len(losses) >= 3 and losses[-3:].mean() <= 0.5 * random_mean)
            rows.extend({**r, "loss_half": loss_half} for r in run)
    return pd.DataFrame(rows)


def _task_space(episode: Any) -> Any:
    """The state layout of a logged episode as ``sim.tasks.Task`` reads it: the attitude angles (roll,
    pitch, yaw) are the angle entries."""
    from sim.interface import StateSpace

    names = tuple(episode.metadata["state_names"])
    return StateSpace(names, ("",) * len(names), tuple(i for i, n in enumerate(names)
                                                      if n in ("roll", "pitch", "yaw")))


def episode_task_loss(task: Any, episode: Any) -> float:
    """An episode's loss in ``task``'s own terms: ``sim.tasks.Task.loss`` of its states after the reset
    (steps ``t = 1..T``), summed."""
    return float(np.sum(task.loss(episode.states[1:], _task_space(episode))))


def pass_rates(success: pd.DataFrame, z: float = 1.96) -> pd.DataFrame:
    """Pass rate of the task criterion per task and iteration over seeds, with Wilson intervals; the last
    iteration's row also carries the runs' criterion (task criterion at the last iteration and the loss
    half). Columns ``task, iteration, n, passed, rate, lo, hi`` and ``learned, learned_lo, learned_hi``
    (only on each task's last iteration)."""
    rows = []
    for (task, k), grp in success.groupby(["task", "iteration"]):
        n, passed = len(grp), int(grp["success"].sum())
        lo, hi = wilson_interval(passed, n, z)
        rows.append({"task": int(task), "iteration": int(k), "n": n, "passed": passed, "rate": passed / n,
                     "lo": lo, "hi": hi})
    out = pd.DataFrame(rows)
    for task, grp in success.groupby("task"):
        last = grp[grp["iteration"] == grp["iteration"].max()]
        learned = int((last["success"] & last["loss_half"]).sum())
        lo, hi = wilson_interval(learned, len(last), z)
        idx = out.index[(out["task"] == task) & (out["iteration"] == grp["iteration"].max())]
        out.loc[idx, ["learned", "learned_lo", "learned_hi"]] = [learned / len(last), lo, hi]
    return out


RUN_OUTCOMES = {
    "learned": "criterion met at the last iteration and the loss halved",
    "search": "the search found no policy it predicted to halve the loss (model, loss or search budget)",
    "model": "the search predicted a halved loss that the robot did not give (an over-confident model)",
    "criterion": "the loss halved but the last episode misses the task's criterion",
    "loss": "the last episode meets the criterion but the loss did not halve (slow or unsteady)",
}
"""What :func:`run_outcomes` calls each run, and why."""


def run_outcomes(success: pd.DataFrame) -> pd.DataFrame:
    """Why each run learned or did not: one row per ``(task, seed)`` of a :func:`task_success` table.

    Columns ``task, seed, outcome`` (a key of :data:`RUN_OUTCOMES`, checked in that order after
    ``learned``: ``criterion`` and ``loss`` when exactly one half of the run criterion fails, else
    ``search`` when the last three iterations' *predicted* loss is above half the random episodes' mean in
    the learner's loss, ``model`` when it is below), ``random_mean`` and ``last3_loss`` (the task's loss,
    what the run criterion reads), ``random_episode_loss``, ``last3_episode_loss`` and ``last3_predicted``
    (the learner's loss: what it optimised and predicted), ``criterion`` (met at the last iteration) and
    ``loss_half``. Means are over the last three iterations. A run without ``task_loss`` (a table written
    before learners could shape their loss, alone or merged with newer ones) reads its ``episode_loss`` as
    the task's.
    """
    rows = []
    for (task, seed), grp in success.groupby(["task", "seed"]):
        grp = grp.sort_values("iteration")
        last3 = grp.tail(3)
        task_col = "task_loss" if _has(grp, "task_loss") else "episode_loss"
        random_learner = float(grp["random_episode_loss" if _has(grp, "random_episode_loss")
                                   else "random_mean"].iloc[0])
        criterion, loss_half = bool(grp["success"].iloc[-1]), bool(grp["loss_half"].iloc[-1])
        predicted = float(last3["predicted_loss"].mean())
        if criterion and loss_half:
            outcome = "learned"
        elif loss_half:
            outcome = "criterion"
        elif criterion:
            outcome = "loss"
        else:
            outcome = "search" if predicted > 0.5 * random_learner else "model"
        rows.append({"task": int(task), "seed": int(seed), "outcome": outcome,
                     "random_mean": float(grp["random_mean"].iloc[0]),
                     "last3_loss": float(last3[task_col].mean()),
                     "random_episode_loss": random_learner,
                     "last3_episode_loss": float(last3["episode_loss"].mean()),
                     "last3_predicted": predicted, "criterion": criterion, "loss_half": loss_half})
    return pd.DataFrame(rows)


def compare_learners(a: pd.DataFrame, b: pd.DataFrame, late: int = 3) -> pd.DataFrame:
    """Two learners on the same runs, paired: one row per ``(robot, task)`` of two :func:`task_success`
    tables (a ``robot`` column is optional; without one every row is robot ``""``).

    Columns ``robot, task, runs`` and, for ``a`` and ``b``: ``learned_*`` (runs meeting the run criterion,
    as :func:`run_outcomes` says), ``late_*`` (episodes of the last ``late`` iterations meeting the task's
    criterion, of ``late_n``), ``outcomes_*`` (the misses' outcomes, ``"search 2, criterion 1"``); then
    ``only_a`` and ``only_b`` (the seeds that one learner learned and the other did not, ``"3 19"``).

    Raises:
        ValueError: the two tables do not hold the same (robot, task, seed) runs and iterations: a paired
            comparison needs each run on both sides.
    """
    def keyed(table: pd.DataFrame) -> pd.DataFrame:
        return table.assign(robot=table["robot"].astype(str)) if "robot" in table else table.assign(robot="")

    a, b = keyed(a), keyed(b)
    runs = ["robot", "task", "seed", "iteration"]
    key_a = set(map(tuple, a[runs].drop_duplicates().to_numpy().tolist()))
    key_b = set(map(tuple, b[runs].drop_duplicates().to_numpy().tolist()))
    if key_a != key_b:
        missing = sorted(key_a ^ key_b)[:3]
        raise ValueError(
            f"the two tables hold different runs ({len(key_a ^ key_b)} (robot, task, seed, iteration) rows "
            f"in one only, e.g. {missing}): compare learners on the same seeds, robots and iterations"
        )
    rows = []
    for (robot, task), ga in a.groupby(["robot", "task"], sort=False):
        gb = b[(b["robot"] == robot) & (b["task"] == task)]
        row: dict[str, Any] = {"robot": robot, "task": int(task), "runs": int(ga["seed"].nunique())}
        learned: dict[str, set[int]] = {}
        for side, g in (("a", ga), ("b", gb)):
            outcomes = run_outcomes(g)
            learned[side] = set(outcomes.loc[outcomes["outcome"] == "learned", "seed"].astype(int))
            last = g[g["iteration"] > g["iteration"].max() - late]
            misses = outcomes.loc[outcomes["outcome"] != "learned", "outcome"].value_counts()
            row[f"learned_{side}"] = len(learned[side])
            row[f"late_{side}"] = int(last["success"].sum())
            row["late_n"] = len(last)
            row[f"outcomes_{side}"] = ", ".join(f"{k} {v}" for k, v in misses.items())
        row["only_a"] = " ".join(str(s) for s in sorted(learned["a"] - learned["b"]))
        row["only_b"] = " ".join(str(s) for s in sorted(learned["b"] - learned["a"]))
        rows.append(row)
    columns = ["robot", "task", "runs", "learned_a", "learned_b", "late_a", "late_b", "late_n",
               "outcomes_a", "outcomes_b", "only_a", "only_b"]
    return pd.DataFrame(rows, columns=columns)


def _has(table: pd.DataFrame, column: str) -> bool:
    """Whether every row of ``table`` has ``column`` (a merge with older tables leaves it empty there)."""
    return column in table and bool(table[column].notna().all())


def prediction_calibration(
    results: str | Path, setup: str = f"{TABULA_RASA[0]}/{TABULA_RASA[1]}",
    angles: tuple[str, ...] = ("roll", "pitch", "yaw"),
) -> pd.DataFrame:
    """How well each learning episode stayed inside what its search predicted: one row per ``(task, seed,
    iteration, angle)`` with ``max_abs_z``, the largest ``|x_t - mean_t| / sd_t`` over the episode's steps
    ``t >= 1`` (the search's predicted marginals, ``units/<unit>/predictions/``; radians on both sides).

    Issue 18's goal for the model reads off it: ``max_abs_z <= 3`` for at least 90 % of learning episodes,
    per angle. Runs without episode logs or predictions are left out.
    """
    from transfer.plots import search_prediction, target_episodes
    from transfer.study._config import Setup
    from transfer.study._units import Unit

    store = ResultsStore(results)
    study = store.study()
    records = store.records()
    chosen = Setup.model_validate(setup)
    rows = []
    for task in study.tasks:
        for seed in study.seeds:
            try:
                episodes = target_episodes(results, task, setup, seed)
            except (FileNotFoundError, KeyError, ValueError):
                continue
            unit = Unit("target", task, seed, chosen).id
            iterations = records[(records["unit"] == unit) & (records["iteration"] >= 1)]["iteration"]
            for k in sorted(set(int(i) for i in iterations)):
                prediction = search_prediction(results, task, setup, seed, k)
                if prediction is None or k not in episodes:
                    continue
                names = list(episodes[k].metadata.get("state_names") or [])
                for name in angles:
                    p = prediction[prediction["entry"] == name].sort_values("step")
                    if p.empty or name not in names:
                        continue
                    actual = episodes[k].states[: len(p), names.index(name)]
                    z = (actual - p["mean"].to_numpy()) / np.maximum(p["sd"].to_numpy(), 1e-12)
                    rows.append({"task": int(task), "seed": int(seed), "iteration": k, "angle": name,
                                 "max_abs_z": float(np.abs(z[1:]).max())})
    return pd.DataFrame(rows, columns=["task", "seed", "iteration", "angle", "max_abs_z"])


CALIBRATIONS_CSV = "calibrations.csv"
"""The calibration outcomes of a study, under its ``report/`` (:func:`calibration_outcomes`)."""


def calibration_outcomes(results: str | Path) -> pd.DataFrame | None:
    """How each in-the-loop calibration of a study went (``calibration`` units: the ``SIM-CAL-*`` setups').

    Args:
        results: a results directory. Its units' ``calibration/summary.json`` are read where the units are
            there; a directory without them (a committed slice, a merge) is read from its
            ``report/calibrations.csv``.

    Returns:
        One row per calibration unit, sorted by task and seed: ``unit, task, seed, trials, stopped``
        (``budget`` or ``patience``), ``train_before``/``train_after`` and ``heldout_before``/
        ``heldout_after`` (the objective at the source's and at the calibrated parameters; dimensionless:
        the weighted mean squared residual in units of each signal's noise), ``heldout_reduction``
        (fraction), ``source_kept`` (no trial beat the uncalibrated source, trial 0: the calibrated
        simulator is the source), then one ``estimate.<name>`` column per fitted HydroParams entry. None
        when the study has no calibration.
    """
    import json

    from transfer.study._worker import CALIBRATION_FOLDER

    root = Path(results)
    summaries = sorted((root / "units").glob(f"calibration_*/{CALIBRATION_FOLDER}/summary.json"))
    if not summaries:
        saved = root / "report" / CALIBRATIONS_CSV
        return pd.read_csv(saved) if saved.exists() else None
    rows = []
    for path in summaries:
        unit = path.parent.parent.name
        data = json.loads(path.read_text())
        _, task, seed = unit.rsplit("_", 2)
        row = {
            "unit": unit, "task": int(task.removeprefix("task")), "seed": int(seed.removeprefix("seed")),
            "trials": int(data["trials"]), "stopped": data.get("stopped", ""),
            "train_before": data["train_before"], "train_after": data["best_value"],
            "heldout_before": data.get("heldout_before", np.nan),
            "heldout_after": data.get("heldout_after", np.nan),
            "heldout_reduction": data.get("heldout_reduction", np.nan),
            "source_kept": int(data["best_trial"]) == 0,
        }
        row.update({f"estimate.{k}": v for k, v in sorted(data["estimate"].items())})
        rows.append(row)
    return pd.DataFrame(rows).sort_values(["task", "seed"]).reset_index(drop=True)


def calibrations_markdown(outcomes: pd.DataFrame) -> str:
    """:func:`calibration_outcomes` as a Markdown page (one row per calibration, then a summary line)."""
    lines = [
        "# The in-the-loop calibrations (the SIM-CAL-* setups' simulators)",
        "",
        "Per (task, seed): the calibration's objective (the weighted mean squared residual in units of each "
        "signal's noise) at the source's parameters and at the fitted ones, on its training episodes and its "
        "held-out ones. "
        "`source kept`: no trial beat the uncalibrated source, so the calibrated simulator is the source and "
        "every SIM-CAL-* row of that (task, seed) repeats its uncalibrated twin.",
        "",
    ]
    rows = [
        [str(r.task), str(r.seed), str(r.trials), str(r.stopped),
         f"{r.train_before:.4g} -> {r.train_after:.4g}", f"{r.heldout_before:.4g} -> {r.heldout_after:.4g}",
         f"{100 * r.heldout_reduction:.1f} %",
         "yes" if r.source_kept else "no"]
        for r in outcomes.itertuples(index=False)
    ]
    lines += _md_table(["task", "seed", "trials", "stopped", "training objective", "held-out objective",
                        "held-out reduction", "source kept"], rows)
    kept = int(outcomes["source_kept"].sum())
    lines += ["", f"{len(outcomes)} calibrations; the source kept in {kept}; median held-out reduction "
              f"{100 * float(outcomes['heldout_reduction'].median()):.1f} %."]
    return "\n".join(lines) + "\n"


def load_records(results: str | Path) -> pd.DataFrame:
    """The iteration records of a results directory (see :class:`transfer.study.ResultsStore`)."""
    return ResultsStore(results).records()


def write_report(
    results: str | Path, *, confidence: float = 0.95, n_boot: int = 2000, folder: str | Path | None = None
) -> tuple[Table1, dict]:
    """Compute Table I for a results directory and write it under ``RESULTS/report/`` (or ``folder``).

    Args:
        results: a results directory.
        confidence: interval level.
        n_boot: bootstrap resamples.
        folder: where the table files go (default ``RESULTS/report``); the results are never touched
            outside it.

    Returns:
        The table and the paths written (plus ``robot.json`` data under ``"robot"`` when available).
    """
    store = ResultsStore(results)
    study = store.study()
    records = store.records()
    table = table1(
        records,
        confidence=confidence,
        n_boot=n_boot,
        setups=[s.name for s in study.setups],
        episode_length=_episode_lengths(study, records),
        bootstrap_episodes=study.learning.bootstrap_episodes,
    )
    out = Path(folder) if folder is not None else store.root / "report"
    paths: dict[str, Any] = table.write(out)
    util = robot_utilisation(store.root)
    faults = store.root / "faults.json"
    if faults.exists():
        import json

        broken = json.loads(faults.read_text())
        util = dict(util or {})
        util["episodes_discarded"] = sum("broke at step" in f.get("error", "") for f in broken)
        util["unit_restarts_after_link_faults"] = len(broken)
    if util:
        paths["robot"] = util
        write_text(
            out / "robot.md",
            "# Target robot utilisation (one robot: single-robot mode or a robot server)\n\n"
            + "\n".join(f"- {k}: {v:.3g}" if isinstance(v, float) else f"- {k}: {v}" for k, v in util.items())
            + "\n",
        )
    write_parquet(out / "table1.parquet", table.summary)
    calibrations = calibration_outcomes(store.root)
    if calibrations is not None and not calibrations.empty:
        write_text(out / CALIBRATIONS_CSV, calibrations.to_csv(index=False))
        write_text(out / "calibrations.md", calibrations_markdown(calibrations))
        paths["calibrations"] = out / "calibrations.md"
    return table, paths
