"""``calibrate``: logs + config -> a calibrated source simulator and its report, in one directory."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.errors import ConfigError
from sim.hydro import HydroParams
from sim.replay import load_logged_episodes, log_files, logs_digest
from transfer.calibration._analysis import Analysis, analyse
from transfer.calibration._config import CalibrationConfig
from transfer.calibration._directory import CalibrationDirectory, atomic_write, write_json
from transfer.calibration._executors import make_executor
from transfer.calibration._problem import CalibrationProblem
from transfer.calibration._report import write_outputs
from transfer.calibration._search import run_search

__all__ = ["CalibrationResult", "build_problem", "calibrate"]


@dataclass
class CalibrationResult:
    """What :func:`calibrate` produced.

    Args:
        directory: the calibration directory.
        problem: what was fitted, on which episodes.
        analysis: estimates, uncertainty, warnings.
        summary: the figures written to ``summary.json``.
        paths: the output files by kind.
        resumed: the directory held this calibration already (its trials were kept).
    """

    directory: Path
    problem: CalibrationProblem
    analysis: Analysis
    summary: dict[str, Any]
    paths: dict[str, Path]
    resumed: bool


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return f"{line.split(':', 1)[1].strip()}, {len(os.sched_getaffinity(0))} core(s) used"
    except (OSError, AttributeError):
        pass
    return platform.processor() or "unknown CPU"


def build_problem(config: CalibrationConfig, logs: Sequence[str | os.PathLike[str]]) -> CalibrationProblem:
    """Load and check the logs, split off the held-out episodes, and set up the problem.

    Raises:
        ConfigError: bad logs (:func:`sim.replay.load_logged_episodes`) or too few episodes to hold some out.
    """
    episodes = load_logged_episodes(
        logs, flippers=config.robot.active_flippers, control_period=config.robot.control_period
    )
    if len(episodes) <= config.held_out:
        raise ConfigError(
            f"the logs hold {len(episodes)} episode(s); held_out = {config.held_out} leaves none to "
            "fit. Record "
            "more episodes or lower held_out"
        )
    cut = len(episodes) - config.held_out
    names = tuple(config.parameters)
    return CalibrationProblem(
        names=names,
        low=tuple(config.parameters[n].low for n in names),
        high=tuple(config.parameters[n].high for n in names),
        log=tuple(config.parameters[n].log for n in names),
        base=HydroParams().replace(**config.source.hydro),
        train=tuple(episodes[:cut]),
        held_out=tuple(episodes[cut:]),
        weights=dict(config.objective.weights),
        noise=dict(config.objective.noise),
        shooting_horizon=config.objective.shooting_horizon,
    )


def calibrate(
    logs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    config: CalibrationConfig,
    output: str | os.PathLike[str],
    *,
    workers: int | None = None,
    progress: bool = False,
) -> CalibrationResult:
    """Fit ``config.parameters`` to the logs, or continue a calibration of the same config and logs.

    Args:
        logs: a log file, a folder of ``*.parquet`` logs, or a list of files.
        config: the calibration config.
        output: the calibration directory (created; refused if it holds anything else).
        workers: overrides ``execution.workers`` (does not change the results).
        progress: show a rich progress bar.

    Returns:
        The :class:`CalibrationResult`.

    Raises:
        ConfigError: bad logs or config, or an output directory that holds something else; nothing is
            written then.
    """
    if isinstance(logs, str | os.PathLike):
        files = log_files(logs)
    else:
        files = [p for item in logs for p in log_files(item)]
    problem = build_problem(config, files)  # every check before the directory is touched
    if workers is not None:
        config = config.model_copy(
            update={"execution": config.execution.model_copy(update={"workers": workers})}
        )
    digest = logs_digest(files)
    identity = {
        "hash": config.hash(digest),
        "config_hash": config.hash(""),
        "logs_digest": digest,
        "logs": [str(f) for f in files],
        "directory": str(output),
    }
    directory = CalibrationDirectory(output, identity)
    try:
        atomic_write(directory.path / "config.yaml", lambda tmp: tmp.write_text(config.to_yaml()))
        executor = make_executor(problem, config.execution)
        try:
            with _progress(progress) as report:
                outcome = run_search(problem, config.search, directory.storage, executor, progress=report)
        finally:
            executor.close()
        study = outcome.study
        atomic_write(
            directory.path / "trials.csv", lambda tmp: study.trials_dataframe().to_csv(tmp, index=False)
        )
        t0 = time.perf_counter()
        analysis = analyse(problem, study, config.report)
        analysis_seconds = time.perf_counter() - t0
        rollouts = executor.rollouts
        per_replay = problem.replay_seconds() / max(len(problem.train), 1)
        summary = {
            **identity,
            "directory": str(output),
            "logs": ", ".join(sorted({Path(f).name for f in files})),
            "sampler": config.search.sampler,
            "seed": config.search.seed,
            "trials": len(study.trials),
            "trials_this_run": outcome.evaluated,
            "stopped": outcome.stopped,
            "shooting_horizon": config.objective.shooting_horizon,
            "episodes_train": len(problem.train),
            "episodes_heldout": len(problem.held_out),
            "best_trial": int(
                min(
                    (t for t in study.trials if t.value is not None), key=lambda t: (t.value, t.number)
                ).number
            ),
            "estimate": analysis.estimate,
            "best_value": analysis.best_value,
            "train_before": analysis.train_before,
            "heldout_before": float(np.mean(analysis.heldout_before)),
            "heldout_after": float(np.mean(analysis.heldout_after)),
            "heldout_reduction": analysis.heldout_reduction,
            "identifiable": analysis.identifiable,
            "warnings": analysis.warnings,
            "rollouts": rollouts,
            "simulated_seconds": rollouts * per_replay,
            "search_seconds": outcome.seconds,
            "analysis_seconds": analysis_seconds,
            "analysis_rollouts": analysis.rollouts,
            "rollouts_per_second": rollouts / outcome.seconds if outcome.seconds > 0 else float("nan"),
            "realtime_factor": rollouts * per_replay / outcome.seconds
            if outcome.seconds > 0
            else float("nan"),
            "workers": config.execution.workers,
            "executor": config.execution.executor,
            "cpu": _cpu(),
            "resumed": directory.resumed,
        }
        paths = write_outputs(directory.path, problem, analysis, summary)
        write_json(directory.path / "summary.json", summary)
        paths["summary"] = directory.path / "summary.json"
    finally:
        directory.release()
    return CalibrationResult(directory.path, problem, analysis, summary, paths, directory.resumed)


def _progress(enabled: bool) -> Any:
    if not enabled:
        return nullcontext(None)
    from contextlib import contextmanager

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    @contextmanager
    def bar() -> Any:
        with Progress(
            TextColumn("calibrating"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("best {task.fields[best]}"),
            TimeElapsedColumn(),
        ) as prog:
            task = prog.add_task("trials", total=None, best="-")

            def update(done: int, total: int, best: float) -> None:
                prog.update(
                    task, completed=done, total=total, best=f"{best:.5g}" if np.isfinite(best) else "-"
                )

            yield update

    return bar()
