"""Merge finished slices of one study into one results directory.

A long study can run in slices: the same study file with fewer seeds, tasks or setups (``--set
seeds=[4]``), each slice its own resumable results directory, on whatever machine or day is free. Every
unit's learner and episode seeds are a function of its (seed, task, kind) only (``transfer.study._units``),
so a unit's records do not depend on which other seeds, tasks or setups its study had, and the slices'
records together are the whole study's. :func:`merge_results` checks that, and writes a results directory
on which every report command works (``swimgait table``, ``swimgait plot``, the notebook). Given a
``study``, the merge is that study, and its slices may be of other studies that compute the units they
share with it the same way (Table I's slices give ``studies/beyond_table1.yaml`` the paper's six rows):

    RESULTS/
      study.yaml       the whole study (the slices' union of seeds, tasks and setups, or ``study``), resolved
      manifest.json    its hash, the slices it was merged from (path, hash, units taken and left out),
                       and the shared units several slices hold (whether their records agree)
      records.parquet  the records of every unit of the whole study, each from the slice it was taken from
      run.log          the slices' logs, one after the other
      report/calibrations.csv  each calibration unit's outcome, from its slice (where the study calibrates)
      report/          Table I and the figures (when ``report``)
      units/           the units taken, only when ``units`` (episode logs: trajectory figures)

A merged directory is derived data: merging into it again replaces it; running a study into it is refused
(run the slices, then merge again).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from transfer.study._config import Study, study_from_dict
from transfer.study._reuse import (
    SOURCE_ONLY_KINDS,
    calibration_identity,
    reads_calibration,
    unit_identity,
)
from transfer.study._store import (
    FORMAT_VERSION,
    MANIFEST,
    STUDY_FILE,
    ResultsError,
    ResultsStore,
    write_json,
    write_parquet,
    write_text,
)
from transfer.study._units import Unit, plan_units, units_finished_by_records

_TIMING = ("fit_seconds", "optimise_seconds", "episode_seconds")
"""Record columns that say how long an iteration took (they differ between runs of the same unit)."""

SLICED = ("seeds", "tasks", "setups")
"""The study fields slices may differ in (every other field of their identity must be equal; the calibration
counts only for the units that read it)."""


def merge_results(
    slices: Sequence[str | Path],
    output: str | Path,
    *,
    study: Study | None = None,
    units: bool = False,
    report: bool = True,
) -> Path:
    """Merge finished slices of one study into ``output``.

    Args:
        slices: finished results directories. Without ``study``, of one study up to its ``seeds``,
            ``tasks`` and ``setups``, and the merge is their union; with ``study``, of any studies that
            compute the units they share with it the same way (:func:`transfer.study._reuse.unit_identity`).
        output: the merged results directory: new, empty, or an earlier merge (then replaced).
        study: the study the merge is (its name, setups, seeds and tasks); None: the union of the slices.
            A slice may hold units the study does not have (they are left out, and counted in the
            manifest), but every slice must give it at least one.
        units: also copy the units taken from each slice (episode logs, policies, models) into
            ``output/units`` (the trajectory figures need them; they can be large).
        report: write Table I and the figures under ``output/report``.

    A learning run on the target (a setup's unit) must come from exactly one slice. A shared unit (random
    episodes, a simulated run, a calibration, a prior) that several slices hold, as slices of different
    setups do, is taken from the first; the manifest's ``shared`` lists each such unit with the slices that
    also hold it and whether their records agree (they differ when the slices ran on CPUs with another
    round-off; each slice's target runs read their own slice's copy).

    Returns:
        ``output``.

    Raises:
        ResultsError: a slice is not a finished results directory, the slices (or a slice and ``study``)
            compute a unit differently (naming the first field that differs), hold the same target run,
            leave units of the merged study out, or a slice gives it nothing; or ``output`` holds anything
            but an earlier merge. Nothing is written then.
    """
    if not slices:
        raise ResultsError("merge needs at least one slice (a results directory)")
    paths = [Path(s) for s in slices]
    studies = [_finished_slice(p) for p in paths]
    whole = _union(paths, studies) if study is None else study
    out = Path(output)
    _check_output(out, paths)
    owner, shared = _owners(whole, paths, studies)

    records = []
    for path in paths:
        rec = ResultsStore(path).records()
        mine = {uid for uid, p in owner.items() if p == path}
        records.append(rec[rec["unit"].isin(mine)])
    merged = pd.concat(records, ignore_index=True)
    merged = merged.sort_values(["unit", "iteration"], kind="stable").reset_index(drop=True)
    notes = _compare_shared(shared, owner)

    if out.exists():
        shutil.rmtree(out)  # an earlier merge (checked above): derived data, rebuilt from the slices
    out.mkdir(parents=True)
    write_text(out / STUDY_FILE, whole.to_yaml())
    write_parquet(out / "records.parquet", merged)
    logs = []
    for path in paths:
        log = path / "run.log"
        if log.exists():
            logs.append(f"===== slice {path} =====\n{log.read_text()}")
    write_text(out / "run.log", "\n".join(logs))
    if units:
        for uid, path in owner.items():
            src = path / "units" / uid
            if src.is_dir():
                shutil.copytree(src, out / "units" / uid, dirs_exist_ok=True)
    planned = set(owner)  # every unit of the whole study (_owners refuses a merge that leaves one out)
    taken = {p: sum(1 for q in owner.values() if q == p) for p in paths}
    write_json(out / MANIFEST, {
        "hash": whole.hash(), "name": whole.name, "format": FORMAT_VERSION, "created": time.time(),
        "merged_from": [{"path": str(p), "hash": s.hash(), "tasks": list(s.tasks), "seeds": list(s.seeds),
                         "setups": [x.name for x in s.setups], "units_taken": taken[p],
                         "units_left_out": len({u.id for u in plan_units(s)} - planned)}
                        for p, s in zip(paths, studies, strict=True)],
        "shared": notes,
    })
    _merge_calibrations(out, paths, owner)
    if report:
        from transfer.study._engine import make_report

        make_report(out)
    return out


def _merge_calibrations(out: Path, paths: list[Path], owner: dict[str, Path]) -> None:
    """``out/report/calibrations.csv``: each calibration unit's outcome from the slice it was taken from
    (:func:`transfer.report.calibration_outcomes`), so that a merge without units still reports them."""
    from transfer.report import CALIBRATIONS_CSV, calibration_outcomes

    parts = []
    for path in paths:
        outcomes = calibration_outcomes(path)
        mine = None if outcomes is None else outcomes[outcomes["unit"].map(owner.get) == path]
        if mine is not None and not mine.empty:
            parts.append(mine)
    if parts:
        merged = pd.concat(parts, ignore_index=True).sort_values(["task", "seed"]).reset_index(drop=True)
        write_text(out / "report" / CALIBRATIONS_CSV, merged.to_csv(index=False))


def _owners(
    whole: Study, paths: list[Path], studies: list[Study]
) -> tuple[dict[str, Path], dict[str, list[Path]]]:
    """Which slice gives each unit of ``whole``, and the other slices that hold a shared unit too.

    Raises:
        ResultsError: a slice computes a unit of ``whole`` differently, two slices hold one target run,
            a unit of ``whole`` is in no slice, or a slice gives nothing.
    """
    cal = calibration_identity(whole)
    planned = plan_units(whole)
    wanted = {u.id for u in planned}
    holds: list[set[str]] = []
    for path, study in zip(paths, studies, strict=True):
        ids = set()
        checked: set[tuple[int, bool]] = set()
        for unit in plan_units(study):
            if unit.id not in wanted:
                continue
            key = (unit.task, unit.kind in SOURCE_ONLY_KINDS)
            if key not in checked:
                mine = unit_identity(study, unit.task, unit.kind)
                theirs = unit_identity(whole, unit.task, unit.kind)
                if mine != theirs:
                    raise ResultsError(
                        f"slice {path} computes task {unit.task}'s units differently from the merged study "
                        f"{whole.name!r}: {_first_difference(theirs, mine)}"
                    )
                checked.add(key)
            if reads_calibration(unit) and calibration_identity(study) != cal:
                raise ResultsError(
                    f"slice {path} has unit {unit.id}, which reads the calibrated simulator, with another "
                    f"calibration than the merged study {whole.name!r}: "
                    f"{_first_difference(cal, calibration_identity(study))}"
                )
            ids.add(unit.id)
        holds.append(ids)
    owner: dict[str, Path] = {}
    shared: dict[str, list[Path]] = {}
    for unit in planned:
        having = [p for p, ids in zip(paths, holds, strict=True) if unit.id in ids]
        if not having:
            continue
        if unit.kind == "target" and len(having) > 1:
            raise ResultsError(
                f"unit {unit.id} is in two slices ({having[0]} and {having[1]}): merge slices whose "
                "(task, seed, setup) learning runs are disjoint"
            )
        owner[unit.id] = having[0]
        if len(having) > 1:
            shared[unit.id] = having[1:]
    missing = [u.id for u in planned if u.id not in owner]
    if missing:
        raise ResultsError(
            f"the slices leave {len(missing)} unit(s) of the merged study (tasks {list(whole.tasks)}, seeds "
            f"{list(whole.seeds)}, setups {[s.name for s in whole.setups]}) out, e.g. {missing[0]}: every "
            "unit needs a slice"
        )
    for path in paths:
        if path not in owner.values() and not any(path in ps for ps in shared.values()):
            raise ResultsError(f"slice {path} has none of the merged study's units ({whole.name!r})")
    return owner, shared


def _compare_shared(shared: dict[str, list[Path]], owner: dict[str, Path]) -> list[dict[str, Any]]:
    """Per shared unit: where it was taken from, the other slices that hold it, whether their records agree
    (timing columns aside)."""
    cache: dict[Path, pd.DataFrame] = {}

    def rows(path: Path, uid: str) -> pd.DataFrame:
        if path not in cache:
            cache[path] = ResultsStore(path).records().drop(columns=list(_TIMING), errors="ignore")
        rec = cache[path]
        return rec[rec["unit"] == uid].sort_values("iteration", kind="stable").reset_index(drop=True)

    notes = []
    for uid, others in shared.items():
        first = rows(owner[uid], uid)
        notes.append({"unit": uid, "taken_from": str(owner[uid]), "also_in": [str(p) for p in others],
                      "records_agree": all(first.equals(rows(p, uid)) for p in others)})
    return notes


def _finished_slice(path: Path) -> Study:
    """The slice's study, after checking that every one of its units finished (by ``done.json`` when its
    ``units/`` folder is there, else by its records reaching each run's last planned iteration)."""
    store = ResultsStore(path)
    if not path.is_dir():
        raise ResultsError(f"slice {path} is not a directory")
    study = store.study()
    if (store.manifest() or {}).get("merged_from"):
        raise ResultsError(f"slice {path} is itself a merge: merge the slices it was made from")
    units = plan_units(study)
    if (path / "units").is_dir():
        unfinished = [u.id for u in units if not store.is_done(u.id)]
    else:
        unfinished = _unfinished_by_records(store, study, units)
    if unfinished:
        raise ResultsError(
            f"slice {path} is not finished: {len(unfinished)} of its {len(units)} units are not done "
            f"(e.g. {unfinished[0]}); run `swimgait run --resume {path}` first"
        )
    return study


def _unfinished_by_records(store: ResultsStore, study: Study, units: list[Unit]) -> list[str]:
    """Units of a slice without its ``units/`` folder that its records do not show finished."""
    done = units_finished_by_records(study, store.records())
    return [u.id for u in units if u.id not in done]


def _identity_without_slices(study: Study) -> dict[str, Any]:
    data = study.identity()
    for key in (*SLICED, "calibration"):
        data.pop(key, None)
    return data


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    """The dotted path of the first entry where two JSON-like values differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return _first_difference(a.get(key), b.get(key), f"{where}.{key}" if where else key)
    return f"{where or '(top)'}: {json.dumps(a)} against {json.dumps(b)}"


def _union(paths: list[Path], studies: list[Study]) -> Study:
    """The whole study: the first slice with the union of the slices' seeds, tasks and setups (sorted; setups
    in the order they first appear) and the calibration of those that have one."""
    first = _identity_without_slices(studies[0])
    for path, study in zip(paths[1:], studies[1:], strict=True):
        other = _identity_without_slices(study)
        if other != first:
            raise ResultsError(
                f"slices {paths[0]} and {path} are of different studies (they may differ only in "
                f"{', '.join(SLICED)}): {_first_difference(first, other)}"
            )
    used = [s for s in studies if s.calibration is not None and s.uses_calibration]
    for study in used[1:]:
        a, b = calibration_identity(used[0]), calibration_identity(study)
        if a != b:
            raise ResultsError(f"the slices calibrate the simulator differently: {_first_difference(a, b)}")
    data = studies[0].model_dump(mode="json", by_alias=True)
    names: list[str] = []
    for study in studies:
        names += [s.name for s in study.setups if s.name not in names]
    data["setups"] = names
    data["seeds"] = sorted({s for study in studies for s in study.seeds})
    data["tasks"] = sorted({t for study in studies for t in study.tasks})
    with_cal = (used or [s for s in studies if s.calibration is not None] or [None])[0]
    if with_cal is not None:
        data["calibration"] = with_cal.model_dump(mode="json", by_alias=True)["calibration"]
    else:
        data.pop("calibration", None)
    return study_from_dict(data, source=f"the union of {len(paths)} slices")


def _check_output(out: Path, slices: list[Path]) -> None:
    resolved = {p.resolve() for p in slices}
    if out.resolve() in resolved or any(out.resolve() in p.parents for p in resolved):
        raise ResultsError(f"the merged directory {out} may not be a slice or lie inside one")
    if not out.exists():
        return
    if not out.is_dir():
        raise ResultsError(f"{out} is a file: give a directory for the merged results")
    if not any(out.iterdir()):
        return
    manifest = ResultsStore(out).manifest()
    if manifest is None or not manifest.get("merged_from"):
        raise ResultsError(
            f"{out} holds results that are not a merge: nothing was written. Give a new or empty directory "
            "(a merge replaces only an earlier merge)"
        )
