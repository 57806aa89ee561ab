"""The engine: plan a study's units, run them on an executor in dependency order, show progress.

A unit starts when every unit it reads has finished; at most ``workers`` units run at once. Finished
units (``done.json``) are never run again, so re-running a study, or ``swimgait run --resume RESULTS``,
continues where it stopped. A unit that fails does not stop the others: units that need it are skipped,
and the study ends with a :class:`StudyError` naming them (their tracebacks are in ``run.log`` and
``units/<unit>/error.txt``); running the study again retries them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from sim.errors import ConfigError, SwimgaitError
from transfer.study._config import Study
from transfer.study._executors import Executor, check_executor, make_executor
from transfer.study._reuse import reuse_units
from transfer.study._store import ResultsStore, read_json, write_json, write_parquet
from transfer.study._units import Unit, plan_units, units_finished_by_records
from transfer.study._worker import resolve_factory, run_unit

log = logging.getLogger("swimgait.study")


class StudyError(SwimgaitError, RuntimeError):
    """Some work units of a study failed (the others finished and are kept)."""


@dataclass
class StudyRun:
    """What :func:`run_study` did.

    Args:
        study: the study as run (after overrides).
        results: the results directory.
        completed: units finished in this run.
        skipped: units already finished before it.
        failed: unit id → error, for units that failed (or whose inputs failed).
        seconds: wall time of the run.
        report: paths written by the report (empty if no report was made).
        faults: a remote robot's broken episodes (each discarded, its unit run again), also appended to
            ``RESULTS/faults.json``.
        reused: unit id → the results directory it was copied from (``reuse``; counted in ``skipped``).
    """

    study: Study
    results: Path
    completed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    report: dict[str, Any] = field(default_factory=dict)
    faults: list[dict[str, Any]] = field(default_factory=list)
    reused: dict[str, Path] = field(default_factory=dict)

    @property
    def records(self) -> pd.DataFrame:
        """Every iteration record of the study."""
        return ResultsStore(self.results).records()


def _setup_log_file(path: Path) -> logging.Handler:
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    return handler


class _Display:
    """A rich live display: units, iterations (with ETA), and one line per running unit."""

    def __init__(self, enabled: bool, n_units: int, n_iterations: int) -> None:
        self.enabled = enabled
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        )
        self.units = self.progress.add_task("units", total=n_units)
        self.iters = self.progress.add_task("iterations", total=n_iterations)
        self.rows: dict[str, Any] = {}
        self.progress.start()

    def update(self, units_done: int, iterations_done: int, running: dict[str, tuple[int, int]]) -> None:
        if not self.enabled:
            return
        self.progress.update(self.units, completed=units_done)
        self.progress.update(self.iters, completed=iterations_done)
        for uid in list(self.rows):
            if uid not in running:
                self.progress.remove_task(self.rows.pop(uid))
        for uid, (done, planned) in running.items():
            if uid not in self.rows:
                self.rows[uid] = self.progress.add_task(f"  {uid}", total=planned)
            self.progress.update(self.rows[uid], completed=done)

    def close(self) -> None:
        if self.enabled:
            self.progress.stop()


def run_study(
    study: Study,
    *,
    output: str | Path | None = None,
    executor: str | Executor | None = None,
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    report: bool = False,
    poll_seconds: float = 0.5,
    allow_import: bool = False,
    reuse: Sequence[str | Path] = (),
) -> StudyRun:
    """Run (or continue) a study.

    Args:
        study: a :class:`Study` (from :func:`load_study`).
        output: results directory; ``None`` uses ``study.output``.
        executor: ``"process"``, ``"ray"``, ``"serial"`` or an :class:`Executor`; ``None`` uses
            ``study.executor.kind``.
        workers: units at once; ``None`` uses ``study.executor.workers``.
        address: Ray cluster address; ``None`` uses ``study.executor.address`` (``None`` there: a local
            Ray).
        progress: show the live display (rich, on stderr).
        report: when every unit has finished, write Table I and the figures under ``RESULTS/report``.
        poll_seconds: how often the display and the scheduler look at the workers.
        allow_import: let the study import and run the code its ``target.import`` names (the command
            line's ``--allow-import``). A study file is data someone may have sent; without this, a study
            that names code to import is refused before anything is imported.
        reuse: other results directories whose finished units this study may take over instead of running
            them (those with the same computation: ``transfer.study._reuse``); copied in before the run.

    Returns:
        A :class:`StudyRun`.

    Raises:
        ConfigError: the study names code to import and ``allow_import`` is false, or the executor cannot
            be used (Ray missing, ``address`` without Ray); nothing is written.
        ResultsError: ``output`` holds another study, or another run is using it (nothing is written).
        StudyError: some units failed; the finished ones are kept, and running again retries the rest.
    """
    overrides: dict[str, Any] = {}
    if output is not None:
        overrides["output"] = str(output)
    if isinstance(executor, str):
        overrides["executor.kind"] = executor
    if workers is not None:
        overrides["executor.workers"] = workers
    if address is not None:
        overrides["executor.address"] = address
    if overrides:
        study = study.with_overrides(overrides)
    check_import_allowed(study, allow_import)
    if study.target.import_ is not None:
        resolve_factory(study.target.import_)  # fail before anything is written
    if not isinstance(executor, Executor):
        check_executor(study.executor.kind, study.executor.address)
    if study.target.remote is not None:
        _check_remote(study)  # an unreachable server or a wrong token fails before anything is written
    store = ResultsStore(study.output)
    resumed = store.claim(study.hash(), study.to_yaml(), study.name)
    handler = _setup_log_file(store.root / "run.log")
    started = time.time()
    run = StudyRun(study=study, results=store.root)
    try:
        if reuse:
            run.reused = reuse_units(study, store, reuse)
        _run(study, store, executor, run, progress, poll_seconds, resumed)
        run.seconds = time.time() - started
        if run.failed:
            causes = "\n".join(f"  {uid}: {_first_line(why)}" for uid, why in sorted(run.failed.items()))
            raise StudyError(
                f"{len(run.failed)} unit(s) failed:\n{causes}\nTracebacks: {store.root / 'run.log'}. The "
                f"finished units are kept; run the study again to retry."
            )
        if report:
            run.report = make_report(store.root)
        log.info("study %s finished in %.1f s", study.name, run.seconds)
    finally:
        log.removeHandler(handler)
        handler.close()
        store.release()
    return run


def _check_remote(study: Study) -> None:
    from transfer.study._config import layout_difference, source_spaces
    from transfer.study._worker import build_target_robot

    robot = build_target_robot(study, client=f"{study.hash()}/check")
    try:
        spaces = (robot.state_space, robot.command_space)
    finally:
        robot.close()
    crossing = [s.name for s in study.setups if s.uses_simulator]
    diff = layout_difference(source_spaces(study), spaces) if crossing else None
    if diff is not None:
        raise ConfigError(
            f"setups {crossing} move simulator experience, a policy or a prior mean to the remote target, "
            f"but the source simulator has {diff}; nothing was written"
        )


def _remote_log(study: Study) -> list[dict[str, Any]]:
    """This study's rows of its robot server's episode log (empty if the server is gone)."""
    from sim.remote import LinkError
    from transfer.study._worker import build_target_robot

    try:
        robot = build_target_robot(study, client=f"{study.hash()}/log")
    except (LinkError, SwimgaitError):
        log.warning("the robot server could not be reached for its episode log")
        return []
    try:
        rows = robot.episode_log()
    finally:
        robot.close()
    prefix = f"{study.hash()}/"
    out = []
    for r in rows:
        if not r["client"].startswith(prefix) or r["client"].endswith(("/check", "/log")):
            continue
        out.append({**r, "unit": r["client"][len(prefix):]})
    return out


def _first_line(text: str, limit: int = 400) -> str:
    line = text.strip().splitlines()[0] if text.strip() else text
    return line if len(line) <= limit else line[: limit - 3] + "..."


def check_import_allowed(study: Study, allow_import: bool) -> None:
    """Refuse a study that names code to import (``target.import``) unless the person running it allowed
    it (``--allow-import``).

    Raises:
        ConfigError: naming the import and how to allow it.
    """
    if study.target.import_ is not None and not allow_import:
        raise ConfigError(
            f"the study imports and runs code: target.import = {study.target.import_!r}"
            + (f" with kwargs {dict(study.target.kwargs)}" if study.target.kwargs else "")
            + ". A study file is data and may come from anyone, so this needs your explicit opt-in: run "
            "with --allow-import (Python: run_study(..., allow_import=True)) if you trust that code"
        )


def resume_study(results: str | Path, **kwargs: Any) -> StudyRun:
    """Continue the study of a results directory (its ``study.yaml``); arguments as :func:`run_study`."""
    store = ResultsStore(results)
    study = store.check_study_file()
    kwargs.setdefault("output", store.root)
    return run_study(study, **kwargs)


def make_report(results: str | Path) -> dict[str, Any]:
    """Write Table I and the figures of a finished study; returns the paths written."""
    from transfer.plots import plot_study
    from transfer.report import write_report

    _, paths = write_report(results)
    skipped: list[str] = []
    paths["figures"] = plot_study(results, skipped=skipped)
    if skipped:
        paths["not_drawn"] = skipped
    return paths


def _run(
    study: Study,
    store: ResultsStore,
    executor: str | Executor | None,
    run: StudyRun,
    progress: bool,
    poll_seconds: float,
    resumed: bool,
) -> None:
    units = plan_units(study)
    done = {u.id for u in units if store.is_done(u.id)}
    run.skipped = sorted(done)
    pending = [u for u in units if u.id not in done]
    planned = {u.id: u.planned_iterations(study) for u in units}
    log.info(
        "study %s (hash %s) into %s: %d units, %d finished before, %d to run%s",
        study.name,
        study.hash(),
        store.root,
        len(units),
        len(done),
        len(pending),
        " (resumed)" if resumed else "",
    )
    if not pending:
        store.write_records()
        return
    single = study.target.is_single_robot and any(u.uses_target for u in pending)
    study_data = study.model_dump(mode="json", by_alias=True)
    own_executor = not isinstance(executor, Executor)
    ex = (
        make_executor(
            study.executor.kind,
            study.executor.workers,
            study.executor.threads_per_worker,
            study.executor.address,
        )
        if own_executor
        else executor
    )
    host = None
    display = _Display(progress, len(units), sum(planned.values()))
    running: dict[Future, Unit] = {}
    interrupted = False
    try:
        channel = None
        if single:
            from transfer.study._robot import RobotHost

            host = RobotHost(
                study_data,
                study.target.pace,
                "ray" if ex.name == "ray" else "process",
                max_clients=ex.workers,
            )
            channel = host.channel
            log.info("single-robot mode: target episodes queue for one robot (pace %.2f)", study.target.pace)
        seen_iters: dict[str, int] = {}
        remote = study.target.remote
        attempts: dict[str, int] = {}
        retry_at: dict[Unit, float] = {}
        while pending or running or retry_at:
            for unit in list(pending):
                if len(running) >= ex.workers:
                    break
                bad = [d for d in unit.deps if d in run.failed]
                if bad:
                    run.failed[unit.id] = f"skipped: input unit(s) {', '.join(bad)} failed"
                    log.error("%s skipped: input unit(s) %s failed", unit.id, ", ".join(bad))
                    pending.remove(unit)
                    continue
                if all(d in done for d in unit.deps):
                    pending.remove(unit)
                    log.info("%s started", unit.id)
                    fut = ex.submit(run_unit, unit.to_dict(), study_data, str(store.root), channel)
                    running[fut] = unit
            if not running and not retry_at:
                for unit in pending:  # cannot happen in a valid plan; never spin
                    run.failed[unit.id] = "skipped: its inputs never finished"
                break
            for unit in [u for u, at in list(retry_at.items()) if at <= time.time()]:
                del retry_at[unit]
                pending.insert(0, unit)
            if not running and retry_at:
                time.sleep(min(poll_seconds, max(0.0, min(retry_at.values()) - time.time())))
                continue
            finished, _ = wait(list(running), timeout=poll_seconds, return_when=FIRST_COMPLETED)
            for fut in finished:
                unit = running.pop(fut)
                try:
                    summary = fut.result()
                except BaseException as exc:  # noqa: BLE001 - a unit's failure is reported, not fatal
                    error = store.unit_dir(unit.id) / "error.txt"
                    detail = error.read_text() if error.exists() else repr(exc)
                    if _retry_later(unit, exc, remote, attempts, retry_at, run):
                        continue
                    run.failed[unit.id] = f"{type(exc).__name__}: {exc}"
                    log.error("%s failed:\n%s", unit.id, detail)
                    continue
                done.add(unit.id)
                run.completed.append(unit.id)
                log.info(
                    "%s finished in %.1f s: %s",
                    unit.id,
                    summary.get("seconds", 0.0),
                    {k: v for k, v in summary.items() if k not in ("unit", "seconds")},
                )
            live = {}
            for unit in running.values():
                prog = store.progress(unit.id) or {}
                k = int(prog.get("done", 0))
                live[unit.id] = (k, planned[unit.id])
                if k > seen_iters.get(unit.id, 0):
                    seen_iters[unit.id] = k
                    log.info("%s: %d/%d iterations", unit.id, k, planned[unit.id])
            iters_done = sum(planned[u] for u in done) + sum(k for k, _ in live.values())
            display.update(len(done), iters_done, live)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: %d unit(s) in flight lose their unfinished iteration", len(running))
        raise
    finally:
        display.close()
        if host is not None:
            _append_robot_log(store, host.log())
            host.close()
        if study.target.remote is not None and any(u.uses_target for u in units):
            _write_robot_log(store, _remote_log(study))
        if run.faults:
            _append_faults(store, run.faults)
        if own_executor:
            ex.shutdown(cancel=interrupted or bool(running))
        store.write_records()


def _retry_later(
    unit: Unit,
    exc: BaseException,
    remote: Any,
    attempts: dict[str, int],
    retry_at: dict[Unit, float],
    run: StudyRun,
) -> bool:
    """A remote robot's broken episode: note the fault and schedule the unit to run again from its last
    checkpoint (the episode's states are discarded); returns whether it did."""
    from sim.remote import LinkError

    if remote is None or not isinstance(exc, LinkError) or attempts.get(unit.id, 0) >= remote.unit_retries:
        return False
    attempts[unit.id] = attempts.get(unit.id, 0) + 1
    why = _first_line(str(exc))
    run.faults.append({"unit": unit.id, "time": time.time(), "error": why, "retry": attempts[unit.id]})
    log.warning(
        "%s: an episode broke and was discarded (%s); the unit runs again from its last checkpoint in %.0f s "
        "(retry %d of %d)", unit.id, why, remote.retry_wait, attempts[unit.id], remote.unit_retries,
    )
    retry_at[unit] = time.time() + remote.retry_wait
    return True


def _write_robot_log(store: ResultsStore, rows: list[dict[str, Any]]) -> None:
    """A remote robot: the server's log of this study's episodes, in full (it holds earlier runs too)."""
    if rows:
        write_parquet(store.root / "robot.parquet", pd.DataFrame(rows))


def _append_faults(store: ResultsStore, faults: list[dict[str, Any]]) -> None:
    path = store.root / "faults.json"
    old = read_json(path) if path.exists() else []
    write_json(path, old + faults)


def _append_robot_log(store: ResultsStore, rows: list[dict[str, Any]]) -> None:
    if not rows:
        return
    path = store.root / "robot.parquet"
    new = pd.DataFrame(rows)
    frame = pd.concat([pd.read_parquet(path), new], ignore_index=True) if path.exists() else new
    write_parquet(path, frame)


def study_status(results: str | Path) -> pd.DataFrame:
    """Per unit of a results directory: ``unit, done, iterations, planned``, ``seconds``. A directory kept
    without its ``units/`` folder (committed results, a merge) is judged by its records."""
    store = ResultsStore(results)
    study = store.study()
    kept = (store.root / "units").is_dir()
    recorded = not kept and ((store.root / "records.parquet").exists())
    by_records = units_finished_by_records(study, store.records()) if recorded else set()
    rows = []
    for unit in plan_units(study):
        prog = store.progress(unit.id) or {}
        summary = read_json(store.unit_dir(unit.id) / "done.json") if store.is_done(unit.id) else {}
        done = store.is_done(unit.id) if kept else unit.id in by_records
        rows.append(
            {
                "unit": unit.id,
                "done": done,
                "iterations": prog.get("done", unit.planned_iterations(study) if done and not kept else 0),
                "planned": unit.planned_iterations(study),
                "seconds": summary.get("seconds"),
            }
        )
    return pd.DataFrame(rows)
