"""Merge finished slices of one study into one results directory.

A long study can run in slices: the same study file with fewer seeds or tasks (``--set seeds=[4]``), each
slice its own resumable results directory, on whatever machine or day is free. Every unit's learner and
episode seeds are a function of its (seed, task, kind) only (``transfer.study._units``), so a unit's
records do not depend on which other seeds or tasks its study had, and the slices' records together are
the whole study's. :func:`merge_results` checks that, and writes a results directory on which every
report command works (``swimgait table``, ``swimgait plot``, the notebook):

    RESULTS/
      study.yaml       the whole study (the slices' union of seeds and tasks), resolved
      manifest.json    its hash, and the slices it was merged from (path, hash, units)
      records.parquet  every slice's records
      run.log          the slices' logs, one after the other
      report/          Table I and the figures (when ``report``)
      units/           the slices' unit folders, only when ``units`` (episode logs: trajectory figures)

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

SLICED = ("seeds", "tasks")
"""The study fields slices may differ in (every other field of their identity must be equal)."""

def merge_results(
    slices: Sequence[str | Path], output: str | Path, *, units: bool = False, report: bool = True
) -> Path:
    """Merge finished slices of one study into ``output``.

    Args:
        slices: results directories of the same study up to its ``seeds`` and ``tasks``; their (task,
            seed) pairs must be disjoint and together make the whole study's units.
        output: the merged results directory: new, empty, or an earlier merge (then replaced).
        units: also copy every slice's ``units/`` folder (episode logs, policies, models) into
            ``output/units`` (the trajectory figures need them; they can be large).
        report: write Table I and the figures under ``output/report``.

    Returns:
        ``output``.

    Raises:
        ResultsError: a slice is not a finished results directory, the slices are of different studies
            (naming the first field that differs), overlap, or leave units of the whole study out, or
            ``output`` holds anything but an earlier merge; nothing is written then.
    """
    if not slices:
        raise ResultsError("merge needs at least one slice (a results directory)")
    paths = [Path(s) for s in slices]
    studies = [_finished_slice(p) for p in paths]
    whole = _union(paths, studies)
    out = Path(output)
    _check_output(out, paths)

    planned = {u.id for u in plan_units(whole)}
    owner: dict[str, Path] = {}
    for path, study in zip(paths, studies, strict=True):
        for unit in plan_units(study):
            if unit.id in owner:
                raise ResultsError(
                    f"unit {unit.id} is in two slices ({owner[unit.id]} and {path}): merge slices whose "
                    "(task, seed) pairs are disjoint"
                )
            owner[unit.id] = path
    missing = sorted(planned - set(owner))
    if missing:
        raise ResultsError(
            f"the slices leave {len(missing)} unit(s) of the merged study (tasks {list(whole.tasks)}, seeds "
            f"{list(whole.seeds)}) out, e.g. {missing[0]}: every (task, seed) pair needs a slice"
        )
    records = pd.concat([ResultsStore(p).records() for p in paths], ignore_index=True)
    records = records.sort_values(["unit", "iteration"], kind="stable").reset_index(drop=True)

    if out.exists():
        shutil.rmtree(out)  # an earlier merge (checked above): derived data, rebuilt from the slices
    out.mkdir(parents=True)
    write_text(out / STUDY_FILE, whole.to_yaml())
    write_parquet(out / "records.parquet", records)
    logs = []
    for path in paths:
        log = path / "run.log"
        if log.exists():
            logs.append(f"===== slice {path} =====\n{log.read_text()}")
    write_text(out / "run.log", "\n".join(logs))
    if units:
        for path in paths:
            if (path / "units").is_dir():
                shutil.copytree(path / "units", out / "units", dirs_exist_ok=True)
    write_json(out / MANIFEST, {
        "hash": whole.hash(), "name": whole.name, "format": FORMAT_VERSION, "created": time.time(),
        "merged_from": [{"path": str(p), "hash": s.hash(), "tasks": list(s.tasks), "seeds": list(s.seeds)}
                        for p, s in zip(paths, studies, strict=True)],
    })
    if report:
        from transfer.study._engine import make_report

        make_report(out)
    return out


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
    for key in SLICED:
        data.pop(key)
    return data


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    """The dotted path of the first entry where two JSON-like values differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return _first_difference(a.get(key), b.get(key), f"{where}.{key}" if where else key)
    return f"{where or '(top)'}: {json.dumps(a)} against {json.dumps(b)}"


def _union(paths: list[Path], studies: list[Study]) -> Study:
    """The whole study: the first slice with the union of the slices' seeds and tasks (sorted)."""
    first = _identity_without_slices(studies[0])
    for path, study in zip(paths[1:], studies[1:], strict=True):
        other = _identity_without_slices(study)
        if other != first:
            raise ResultsError(
                f"slices {paths[0]} and {path} are of different studies (they may differ only in "
                f"{', '.join(SLICED)}): {_first_difference(first, other)}"
            )
    data = studies[0].model_dump(mode="json", by_alias=True)
    data["setups"] = [s.name for s in studies[0].setups]
    data["seeds"] = sorted({s for study in studies for s in study.seeds})
    data["tasks"] = sorted({t for study in studies for t in study.tasks})
    if data.get("calibration") is None:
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
