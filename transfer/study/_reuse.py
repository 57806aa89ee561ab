"""Finished units of another results directory, taken over instead of run again.

Studies overlap: ``studies/beyond_table1.yaml`` holds the paper's six setups of ``studies/table1.yaml``, a
study with more seeds holds the units of one with fewer. A unit's computation is decided by its id (kind,
task, seed, setup) and by the study's identity apart from which tasks, seeds and setups it lists, with
its episode length resolved for the unit's task (and, for a unit that reads the calibrated simulator, by
the calibration), so a finished unit of another directory
whose study agrees on those is this study's unit already: :func:`reuse_units` copies it in
(``swimgait run STUDY --reuse DIR``). Its records, episodes and models are the same files; the log says
which units came from where.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from transfer.study._config import Study, learning_identity
from transfer.study._store import ResultsError, ResultsStore
from transfer.study._units import CALIBRATED_KINDS, Unit, plan_units

log = logging.getLogger("swimgait.study")  # the engine's: into RESULTS/run.log

_LISTED = ("setups", "seeds", "tasks", "calibration")
"""Study fields that say which units a study has, not what any unit computes (the calibration is compared
separately, for the units that read the calibrated simulator)."""

_READS_CALIBRATION = CALIBRATED_KINDS | {"calibration", "prior-cal"}


SOURCE_ONLY_KINDS = frozenset({"source-rand", "sim-from-sim", "prior-sim"})
"""Unit kinds that never touch the target, not even through the units they read: the simulator's random
episodes, its run from them and the GP fitted to that run. The target does not decide them."""


def unit_identity(study: Study, task: int, kind: str | None = None) -> dict[str, Any]:
    """What decides a unit of ``task`` (of ``kind``; None: any kind): the study's identity without its lists,
    with the task's learning options (``Study.learning_for``: ``task_learning`` over ``learning``), the
    episode length resolved (``robot.episode_length: task`` and the task's own length in periods
    compute the same), and without the target for a kind in :data:`SOURCE_ONLY_KINDS` (so a study on
    another target, `parametric` beside `real`, takes those units over)."""
    data = study.identity()
    for key in _LISTED:
        data.pop(key, None)
    data.pop("task_learning", None)  # the task's own learning options, in place of the study's
    data["learning"] = learning_identity(study.learning_for(task))
    data["robot"]["episode_length"] = study.episode_length(task)
    if kind in SOURCE_ONLY_KINDS:
        data.pop("target")
    return data


def calibration_identity(study: Study) -> Any:
    """What decides the calibrated simulator's units (None without a calibration section)."""
    return None if study.calibration is None else study.calibration.identity()


def reads_calibration(unit: Unit) -> bool:
    """Whether the unit's result depends on the study's calibration section."""
    if unit.kind == "target":
        return unit.setup is not None and unit.setup.calibrated
    return unit.kind in _READS_CALIBRATION


def reuse_units(study: Study, store: ResultsStore, sources: Sequence[str | Path]) -> dict[str, Path]:
    """Copy into ``store`` every unit of ``study`` that is not finished there and is finished in one of
    ``sources`` with the same computation.

    Args:
        study: the study being run (its units are planned from it).
        store: its results directory (claimed: this runs under its lock).
        sources: other results directories (any study); the first that has a unit finished gives it.

    Returns:
        ``{unit id: the directory it was copied from}``.

    Raises:
        ResultsError: a source is not a results directory, or its study file no longer gives the hash
            its results were written under (:meth:`ResultsStore.check_study_file`); nothing is copied then.
    """
    cal = calibration_identity(study)
    candidates: list[tuple[Path, ResultsStore, set[tuple[int, bool]], bool]] = []
    for source in sources:
        path = Path(source)
        if not path.is_dir():
            raise ResultsError(f"--reuse {path}: not a directory")
        other_store = ResultsStore(path)
        if path.resolve() == store.root.resolve():
            continue
        other = other_store.check_study_file()
        same = {
            (t, source_only)
            for t in study.tasks
            for source_only, kind in ((False, None), (True, "sim-from-sim"))
            if unit_identity(other, t, kind) == unit_identity(study, t, kind)
        }
        if not same:
            log.info("reuse: %s computes its units differently (another learner or robot): none taken",
                     path)
        elif not any(not source_only for _, source_only in same):
            log.info("reuse: %s runs another target: only its simulator's units (%s) can be taken",
                     path, ", ".join(sorted(SOURCE_ONLY_KINDS)))
        candidates.append((path, other_store, same, calibration_identity(other) == cal))
    taken: dict[str, Path] = {}
    for unit in plan_units(study):
        if store.is_done(unit.id):
            continue
        key = (unit.task, unit.kind in SOURCE_ONLY_KINDS)
        for path, other_store, same_tasks, same_cal in candidates:
            if key not in same_tasks or (reads_calibration(unit) and not same_cal):
                continue
            if not other_store.is_done(unit.id):
                continue
            _copy_unit(other_store.unit_dir(unit.id), store, unit.id)
            taken[unit.id] = path
            log.info("reuse: unit %s copied from %s", unit.id, path)
            break
    return taken


def _copy_unit(src: Path, store: ResultsStore, unit_id: str) -> None:
    """Copy a finished unit's folder in whole or not at all (an unfinished one there is cleared first)."""
    dst = store.unit_dir(unit_id)
    if dst.exists():
        store.clear_unit(unit_id)
    tmp = dst.with_name(f".{unit_id}.reuse-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    os.replace(tmp, dst)
