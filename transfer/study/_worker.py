"""What a worker does with one work unit (see :mod:`transfer.study._units`).

:func:`run_unit` is the function every executor runs. It reads the unit's inputs from the results
directory (the outputs of the units it depends on), runs it, and writes its outputs there as it goes:
after every iteration the learner is checkpointed (``learner.ckpt``) and the unit's records, the
iteration's episode and policy are written, all atomically. A unit started again after a kill continues
from its checkpoint, so a study loses at most the iterations in flight.
"""

from __future__ import annotations

import importlib
import logging
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sim.errors import ConfigError
from sim.interface import HeldCommands, Robot
from transfer.study._config import Study, study_from_dict
from transfer.study._store import (
    ResultsError,
    ResultsStore,
    atomic_write,
    read_json,
    write_json,
    write_parquet,
    write_text,
)
from transfer.study._units import (
    CALIBRATED_KINDS,
    PRIOR_KINDS,
    RANDOM_KINDS,
    SIM_RUN_KINDS,
    Unit,
)

RECORD_COLUMNS = (
    "unit",
    "kind",
    "setup",
    "experience",
    "policy",
    "task",
    "seed",
    "domain",
    "phase",
    "iteration",
    "episode_loss",
    "predicted_loss",
    "n_data",
    "fit_seconds",
    "optimise_seconds",
    "episode_seconds",
)
"""Columns of every records table (``units/<unit>/records.parquet`` and ``records.parquet``)."""


# ---------------------------------------------------------------------- robots, losses, learners


def build_source_robot(study: Study, hydro: dict[str, float] | None = None) -> Robot:
    """The source simulator with the study's ``source`` options.

    Args:
        study: the study.
        hydro: HydroParams entries in place of ``source.hydro`` (a calibrated simulator's:
            :func:`calibrated_hydro`); None: the study's source.
    """
    from sim.robots import make_source_robot

    return make_source_robot(
        hydro_overrides=dict(study.source.hydro if hydro is None else hydro),
        **_robot_fields(study),
        **dict(study.source.kwargs),
    )


CALIBRATION_FOLDER = "calibration"
"""The calibration directory inside a ``calibration`` unit's folder (``transfer.calibration`` layout)."""


def calibrated_hydro(store: ResultsStore, task: int, seed: int) -> dict[str, float]:
    """The calibrated simulator's HydroParams entries of (task, seed): its calibration unit's
    ``calibrated.yaml``.

    Raises:
        ConfigError: the calibration unit has not finished.
    """
    from transfer.calibration import CALIBRATED_FILE, read_calibrated

    unit = Unit("calibration", task, seed)
    path = store.unit_dir(unit.id) / CALIBRATION_FOLDER / CALIBRATED_FILE
    if not store.is_done(unit.id) or not path.exists():
        raise ConfigError(f"input {path} is missing (unit {unit.id} did not finish)")
    return read_calibrated(path)


def build_target_robot(study: Study, client: str = "study", task: int | None = None) -> Robot:
    """The target robot: a named profile with overrides, the ``import`` factory's robot, or a
    :class:`~sim.remote.RemoteRobot` (``client`` names this learner in the robot server's log)."""
    target = study.target
    if target.remote is not None:
        from sim.remote import RemoteRobot

        r = target.remote
        return RemoteRobot(
            r.address,
            token_file=r.token_file,
            episode_length=study.episode_length(task),
            tls_ca=r.tls_ca,
            tls_server_name=r.tls_server_name,
            client=client,
            call_timeout=r.call_timeout,
            step_retries=r.step_retries,
        )
    if target.import_ is not None:
        robot = resolve_factory(target.import_)(**dict(target.kwargs))
        if not isinstance(robot, Robot):
            raise ConfigError(
                f"target.import {target.import_!r} returned {type(robot).__name__}, not a sim.interface.Robot"
            )
        return robot
    from sim.robots import DEFAULT_TARGET_PROFILE, make_target_robot

    return make_target_robot(
        target.profile or DEFAULT_TARGET_PROFILE,
        hydro_overrides=dict(target.hydro),
        source_overrides=dict(study.source.hydro),
        **_robot_fields(study),
        **dict(target.overrides),
    )


def resolve_factory(spec: str) -> Any:
    """The callable named by ``"package.module:factory"``.

    Raises:
        ConfigError: the module cannot be imported or has no such attribute.
    """
    module_name, attr = spec.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"target.import {spec!r}: module {module_name!r} cannot be imported ({exc})"
        ) from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ConfigError(f"target.import {spec!r}: module {module_name!r} has no callable {attr!r}")
    return factory


def _robot_fields(study: Study) -> dict[str, Any]:
    return {
        "active_flippers": tuple(study.robot.active_flippers),
        "control_period": study.robot.command_period,
    }


def learner_config(study: Study, task: int | None = None) -> Any:
    """The ``LearnerConfig`` of the study's learning runs of ``task`` (its episode length may be the task's
    own: ``robot.episode_length: task``)."""
    from sim.plc import plc_command_phases, plc_command_space, plc_phase_advances
    from sim.sensors import angle_rate_means, kinematic_means, swimmer_state_space
    from transfer.pilco import LearnerConfig

    learning = study.learning if task is None else study.learning_for(task)
    options = learning.learner_options()
    held = learning.held_entries(study.robot.active_flippers)
    space = plc_command_space(study.robot.active_flippers).without(list(held))  # what the learner commands
    if learning.command_phases and "command_phases" not in options["gp_options"]:
        options["gp_options"] = {**options["gp_options"],
                                 "command_phases": plc_command_phases(space, study.robot.command_period)}
    states = swimmer_state_space(study.robot.active_flippers)
    if learning.exact_phases and "linear_outputs" not in options["gp_options"]:
        options["gp_options"] = {**options["gp_options"], "linear_outputs": plc_phase_advances(
            states, space, study.robot.command_period, held)}
    if learning.angle_rate_mean:
        options["gp_options"] = {**options["gp_options"], "linear_mean": angle_rate_means(
            states, space.dim, learning.angle_rate_mean, study.robot.command_period)}
    if learning.kinematic_mean:
        linear, products = kinematic_means(states, space.dim, study.robot.command_period)
        options["gp_options"] = {**options["gp_options"], "linear_mean": linear, "product_mean": products}
    return LearnerConfig(
        horizon=_horizon(study, task),
        n_bootstrap=learning.bootstrap_episodes,
        bootstrap_hold=learning.bootstrap_hold,
        bootstrap_commands=learning.bootstrap_commands,
        process_noise=learning.process_noise_entries(study.robot.active_flippers),
        **options,
    )


def _horizon(study: Study, task: int | None) -> int:
    length = study.episode_length(task)
    if length is None:
        raise ConfigError("robot.episode_length is 'task': the learner config needs the task")
    return length


def make_learner(robot: Robot, task: Any, study: Study, seed: int, **kwargs: Any) -> Any:
    """A ``PILCOLearner`` for ``task`` on ``robot``: its loss is the task's as ``learning`` shapes it, or,
    with ``learning.refine_below``, the task's own, and the shaped one its refined loss."""
    from transfer.pilco import PILCOLearner, SaturatingLoss

    learning = study.learning_for(task.number)
    shaped = SaturatingLoss.from_task(learning.task_with_loss(task), robot.state_space)
    if learning.refine_below is None:
        loss, refined = shaped, None
    else:
        loss, refined = SaturatingLoss.from_task(task, robot.state_space), shaped
    return PILCOLearner(robot, loss, config=learner_config(study, task.number), seed=seed,
                        refined_loss=refined, **kwargs)


def load_learner(path: Path, robot: Robot, prior_mean: Any = None) -> Any:
    """A learner checkpoint (``learner.ckpt``) on ``robot`` (``prior_mean``: the run's GP prior mean, which
    a checkpoint does not hold).

    Raises:
        ResultsError: the checkpoint cannot be read (naming it and how to recover).
    """
    from transfer.pilco import PILCOLearner

    try:
        return PILCOLearner.load(path, robot, prior_mean=prior_mean)
    except (ConfigError, MemoryError):
        raise
    except Exception as exc:  # a damaged file fails inside torch or pickle in many ways
        raise ResultsError(
            f"{path} (the unit's checkpoint) cannot be read: {type(exc).__name__}: {exc}. The unit's "
            f"episodes are kept in {path.parent}; to redo the unit from its start, move that folder away and "
            "run the study again (it is seeded, so it repeats the same episodes on a simulator)"
        ) from None


# ---------------------------------------------------------------------- episode logs


def write_episodes(
    path: Path, episodes: list[Any], robot: Robot, extra: dict[str, Any] | None = None
) -> None:
    """Write episodes as one ``sim.logs`` Parquet log (atomically)."""
    import warnings

    from sim.logs import episode_to_frame, write_log

    frames = []
    for i, ep in enumerate(episodes):
        meta = dict(ep.metadata)
        meta.setdefault("control_period", robot.control_period)
        meta.setdefault("state_names", tuple(robot.state_space.names))
        meta.setdefault("command_names", tuple(robot.command_space.names))
        if extra:
            meta.update(extra)
        ep = type(ep)(ep.states, ep.commands, meta, ep.sensors)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # non-scalar metadata is dropped on purpose
            frames.append(episode_to_frame(ep, i))
    write_log(path, frames)


def read_episodes(path: str | Path) -> list[Any]:
    """Read a log written by :func:`write_episodes`.

    Raises:
        ResultsError: the file is damaged (naming it and how to recover).
    """
    from sim.logs import read_episodes as _read

    path = Path(path)
    try:
        return _read(path)
    except (OSError, ValueError, KeyError) as exc:
        raise ResultsError(
            f"{path} (episode log) cannot be read: {type(exc).__name__}: {exc}. The unit that wrote it runs "
            f"again if you move {path.parent} away and run the study again"
        ) from None


# ---------------------------------------------------------------------- the unit function


def run_unit(unit_data: dict[str, Any], study_data: dict[str, Any], root: str, channel: Any = None) -> dict:
    """Run one work unit to completion (or continue it from its checkpoint).

    Args:
        unit_data: :meth:`Unit.to_dict`.
        study_data: the resolved study as a dict.
        root: the results directory.
        channel: single-robot mode: the channel to the shared target robot (else ``None``).

    Returns:
        The unit's summary (also written to ``done.json``).
    """
    study = study_from_dict(study_data, source="<study>")
    unit = Unit.from_dict(unit_data)
    store = ResultsStore(root)
    if store.is_done(unit.id):
        return read_json(store.unit_dir(unit.id) / "done.json")
    folder = store.unit_dir(unit.id)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "error.txt").unlink(missing_ok=True)
    for stale in folder.rglob(".*.tmp"):  # temporaries of writes a kill interrupted
        stale.unlink(missing_ok=True)
    started = time.time()
    handler = _unit_log(folder / "unit.log")
    try:
        if unit.kind in RANDOM_KINDS:
            summary = _random_unit(unit, study, store, channel)
        elif unit.kind == "calibration":
            summary = _calibration_unit(unit, study, store)
        elif unit.kind in PRIOR_KINDS:
            summary = _prior_unit(unit, study, store)
        else:
            summary = _learning_unit(unit, study, store, channel)
    except BaseException:
        write_text(folder / "error.txt", traceback.format_exc())
        raise
    finally:
        for name in _LOGGERS:
            logging.getLogger(name).removeHandler(handler)
        handler.close()
    summary = {**summary, "unit": unit.id, "seconds": time.time() - started}
    store.mark_done(unit.id, summary)
    return summary


_LOGGERS = ("transfer.pilco", "dynamics_models", "sim")


def _unit_log(path: Path) -> logging.Handler:
    """Send the learner's and the GP's log lines to the unit's ``unit.log`` while it runs."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    handler.setLevel(logging.INFO)
    for name in _LOGGERS:
        logger = logging.getLogger(name)
        logger.addHandler(handler)
        if logger.level == logging.NOTSET or logger.level > logging.INFO:
            logger.setLevel(logging.INFO)
    return handler


def _robot_for(unit: Unit, study: Study, channel: Any, store: ResultsStore) -> Robot:
    """The robot a unit's learner drives: its simulator or the target, with the task's held command
    entries (``learning.held_commands``) held."""
    if unit.kind in ("source-rand", "sim-from-sim", "sim-from-real"):
        robot = build_source_robot(study)
    elif unit.kind in CALIBRATED_KINDS:
        robot = build_source_robot(study, hydro=calibrated_hydro(store, unit.task, unit.seed))
    elif channel is not None:
        from transfer.study._robot import QueuedRobot

        robot = QueuedRobot(channel, _horizon(study, unit.task), unit.id)
    else:
        robot = build_target_robot(study, client=remote_client(study, unit.id), task=unit.task)
    return learners_robot(robot, study, unit.task)


def learners_robot(robot: Robot, study: Study, task: int) -> Robot:
    """``robot`` as the study's learners of ``task`` drive it: wrapped in ``sim.interface.HeldCommands``
    when ``learning.held_commands`` (or the task's own) holds command entries, else ``robot`` itself."""
    held = study.learning_for(task).held_entries(study.robot.active_flippers)
    return HeldCommands(robot, held) if held else robot


def remote_client(study: Study, unit_id: str) -> str:
    """The name a unit's learner gives a robot server: the study's hash and the unit (the engine keeps the
    server's log rows of its own study by it)."""
    return f"{study.hash()}/{unit_id}"


def _extra(unit: Unit, **facts: Any) -> dict[str, Any]:
    """Facts added to every logged episode of a unit (``task`` is the task's name, as sim.logs stores it)."""
    from sim.tasks import get_task

    out = {"unit": unit.id, "task": get_task(unit.task).name, **facts}
    if unit.setup is not None:
        out["setup"] = unit.setup.name
    return out


def _base_row(unit: Unit) -> dict[str, Any]:
    return {
        "unit": unit.id,
        "kind": unit.kind,
        "setup": unit.setup.name if unit.setup else None,
        "experience": unit.setup.experience if unit.setup else None,
        "policy": unit.setup.policy if unit.setup else None,
        "task": unit.task,
        "seed": unit.seed,
        "domain": "target" if unit.kind in ("target-rand", "target") else "source",
    }


def _frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame(rows, columns=list(RECORD_COLUMNS))
    for col in ("setup", "experience", "policy"):
        frame[col] = frame[col].astype("string")
    for col in ("task", "seed", "iteration", "n_data"):
        frame[col] = frame[col].astype("Int64")
    return frame


def _random_unit(unit: Unit, study: Study, store: ResultsStore, channel: Any) -> dict:
    """J random-command episodes (REAL-RAND on the target, SIM-RAND on the source)."""
    from sim.tasks import get_task

    task = get_task(unit.task)
    robot = _robot_for(unit, study, channel, store)
    folder = store.unit_dir(unit.id)
    try:
        learner = make_learner(robot, task, study, unit.learner_seed())
        t0 = time.time()
        learner.bootstrap()
        seconds = (time.time() - t0) / max(1, len(learner.experience))
        episodes = list(learner.experience)
    finally:
        robot.close()
    rows = []
    for i, ep in enumerate(episodes):
        rows.append(
            {
                **_base_row(unit),
                "phase": "bootstrap",
                "iteration": i + 1,
                "episode_loss": float(learner.loss.episode_cost(ep.states)),
                "predicted_loss": np.nan,
                "n_data": 0,
                "fit_seconds": 0.0,
                "optimise_seconds": 0.0,
                "episode_seconds": seconds,
            }
        )
    write_episodes(folder / "episodes.parquet", episodes, robot, _extra(unit, phase="bootstrap"))
    write_parquet(folder / "records.parquet", _frame(rows))
    store.write_progress(unit.id, len(episodes), len(episodes))
    return {"episodes": len(episodes)}


def _seed_experience(unit: Unit, store: ResultsStore) -> list[Any]:
    """The seed experience a learning unit starts from (its dependencies' episodes)."""

    def from_unit(kind: str, name: str) -> list[Any]:
        dep = Unit(kind, unit.task, unit.seed)
        path = store.unit_dir(dep.id) / name
        if not path.exists():
            raise ConfigError(f"{unit.id}: input {path} is missing (unit {dep.id} did not finish)")
        return read_episodes(path)

    sim_seed = {"sim-from-sim": "source-rand", "sim-from-real": "target-rand", "cal-from-sim": "cal-rand",
                "cal-from-real": "target-rand"}
    if unit.kind in sim_seed:
        return from_unit(sim_seed[unit.kind], "episodes.parquet")
    assert unit.setup is not None
    kind, name = _EXPERIENCE_SOURCE[unit.setup.experience]
    return from_unit(kind, name)


_EXPERIENCE_SOURCE = {
    "REAL-RAND": ("target-rand", "episodes.parquet"),
    "SIM-RAND": ("source-rand", "episodes.parquet"),
    "SIM-ALL": ("sim-from-sim", "experience.parquet"),
    "MIXED-ALL": ("sim-from-real", "experience.parquet"),
    "SIM-CAL-RAND": ("cal-rand", "episodes.parquet"),
    "SIM-CAL-ALL": ("cal-from-sim", "experience.parquet"),
    "MIXED-CAL-ALL": ("cal-from-real", "experience.parquet"),
}
"""Seed experience -> (the shared unit that holds it, its file)."""

_POLICY_SOURCE = {
    "SIM-FROM-SIM": "sim-from-sim",
    "SIM-FROM-REAL": "sim-from-real",
    "SIM-CAL-FROM-SIM": "cal-from-sim",
    "SIM-CAL-FROM-REAL": "cal-from-real",
}
"""Initial policy -> the simulated run whose ``policy.json`` it is."""

_PRIOR_SOURCE = {"GP-SIM-PRIOR": "prior-sim", "GP-SIM-CAL-PRIOR": "prior-cal"}
"""Prior mean -> the unit whose ``prior.json`` it is."""

_PRIOR_DATA = {"prior-sim": "sim-from-sim", "prior-cal": "cal-from-sim"}
"""Prior unit -> the simulated run whose experience it is fitted to."""


def _initial_policy(unit: Unit, store: ResultsStore) -> Any:
    """The initial policy of a target unit (``None`` for RAND: the learner draws a random one)."""
    if unit.kind != "target" or unit.setup is None or unit.setup.policy == "RAND":
        return None
    from transfer.pilco import BasePolicy

    kind = _POLICY_SOURCE[unit.setup.policy]
    path = store.unit_dir(Unit(kind, unit.task, unit.seed).id) / "policy.json"
    if not path.exists():
        raise ConfigError(f"{unit.id}: initial policy {path} is missing")
    return BasePolicy.from_dict(read_json(path))


def _record_row(unit: Unit, rec: Any, phase: str, episode_seconds: float) -> dict[str, Any]:
    return {
        **_base_row(unit),
        "phase": phase,
        "iteration": int(rec.iteration),
        "episode_loss": float(rec.episode_loss),
        "predicted_loss": float("nan") if rec.predicted_loss is None else float(rec.predicted_loss),
        "n_data": int(rec.n_data),
        "fit_seconds": float(rec.fit_seconds),
        "optimise_seconds": float(rec.optimise_seconds),
        "episode_seconds": float(episode_seconds),
    }


def _calibration_unit(unit: Unit, study: Study, store: ResultsStore) -> dict:
    """Fit the source simulator to the (task, seed)'s REAL-RAND episodes (``transfer.calibration``): the
    calibration directory ``calibration/`` in the unit's folder, whose SQLite storage a killed unit resumes
    from (its trials are seeded and batched, so the result is the uninterrupted run's)."""
    from transfer.calibration import calibrate

    logs = store.unit_dir(Unit("target-rand", unit.task, unit.seed).id) / "episodes.parquet"
    if not logs.exists():
        raise ConfigError(f"{unit.id}: input {logs} is missing (its REAL-RAND unit did not finish)")
    config = study.calibration_config(unit.task, unit.seed)
    result = calibrate([logs], config, store.unit_dir(unit.id) / CALIBRATION_FOLDER)
    store.write_progress(unit.id, 1, 1)
    summary = result.summary
    return {
        "trials": int(summary["trials"]),
        "estimate": dict(summary["estimate"]),
        "heldout_before": float(summary["heldout_before"]),
        "heldout_after": float(summary["heldout_after"]),
        "warnings": list(summary["warnings"]),
    }


PRIOR_FILE = "prior.json"
"""A prior unit's fitted GP (``GPDynamicsModel.to_dict``), what its target units load as their prior."""


def _prior_unit(unit: Unit, study: Study, store: ResultsStore) -> dict:
    """Fit a GP to a simulated run's experience, with the study's GP options (the target model's), seeded;
    written as ``prior.json`` (float64 round trips exactly through JSON), so every target unit that uses it,
    fresh or resumed, has the very same prior mean."""
    from dynamics_models import GPDynamicsModel

    run = Unit(_PRIOR_DATA[unit.kind], unit.task, unit.seed)
    path = store.unit_dir(run.id) / "experience.parquet"
    if not store.is_done(run.id) or not path.exists():
        raise ConfigError(f"{unit.id}: input {path} is missing (unit {run.id} did not finish)")
    episodes = read_episodes(path)
    robot = _robot_for(run, study, None, store)
    try:
        space, command_dim = robot.state_space, robot.command_space.dim
    finally:
        robot.close()
    options = dict(learner_config(study, unit.task).gp_options)
    t0 = time.time()
    model = GPDynamicsModel(space, command_dim, **options, seed=unit.learner_seed(), name=f"{unit.id} prior")
    model.fit(episodes)
    fit_seconds = time.time() - t0
    write_json(store.unit_dir(unit.id) / PRIOR_FILE, model.to_dict())
    store.write_progress(unit.id, 1, 1)
    return {"n_data": int(sum(ep.length for ep in episodes)), "fit_seconds": fit_seconds, "data": run.id}


def _prior_mean(unit: Unit, store: ResultsStore, robot: Robot) -> Any:
    """A target unit's GP prior mean (its prior unit's ``prior.json``), checked against the target's
    layout; ``None`` for a setup without one."""
    if unit.kind != "target" or unit.setup is None or unit.setup.prior is None:
        return None
    from dynamics_models import GPDynamicsModel

    source = Unit(_PRIOR_SOURCE[unit.setup.prior], unit.task, unit.seed)
    path = store.unit_dir(source.id) / PRIOR_FILE
    if not store.is_done(source.id) or not path.exists():
        raise ConfigError(f"{unit.id}: input {path} is missing (unit {source.id} did not finish)")
    prior = GPDynamicsModel.from_dict(read_json(path))
    space = robot.state_space
    if prior.state_space != space or prior.command_dim != robot.command_space.dim:
        raise ConfigError(
            f"{unit.id}: the prior mean {unit.setup.prior} ({path}) models states "
            f"{list(prior.state_space.names)} (angles {list(prior.state_space.angle_indices)}) and "
            f"{prior.command_dim} commands; the target has states {list(space.names)} (angles "
            f"{list(space.angle_indices)}) and {robot.command_space.dim} commands "
            f"{list(robot.command_space.names)}: a prior mean needs the target's state and command layout"
        )
    return prior


def _learning_unit(unit: Unit, study: Study, store: ResultsStore, channel: Any) -> dict:
    """A learning run (simulated, or on the target for one setup), checkpointed after every iteration."""
    from sim.tasks import get_task

    task = get_task(unit.task)
    folder = store.unit_dir(unit.id)
    ckpt = folder / "learner.ckpt"
    planned = unit.planned_iterations(study)
    n_learn = study.learning.target_iterations if unit.kind == "target" else study.learning.sim_iterations
    robot = _robot_for(unit, study, channel, store)
    try:
        meta_path = folder / "timing.json"
        timing: dict[str, float] = read_json(meta_path) if meta_path.exists() and ckpt.exists() else {}
        prior = _prior_mean(unit, store, robot)  # rebuilt from its file: the same on every (re)start
        if ckpt.exists():
            learner = load_learner(ckpt, robot, prior_mean=prior)
        else:
            learner = make_learner(
                robot,
                task,
                study,
                unit.learner_seed(),
                initial_experience=_seed_experience(unit, store),
                initial_policy=_initial_policy(unit, store),
                prior_mean=prior,
            )
            if unit.kind == "target" and unit.setup is not None and unit.setup.policy != "RAND":
                t0 = time.time()
                learner.run_initial_policy()
                timing["0"] = time.time() - t0
                _checkpoint(unit, learner, robot, store, timing, planned)
        _write_iterations(unit, learner, robot, store, timing, planned)  # after a resume: rebuild outputs
        while _learning_done(learner) < n_learn:
            t0 = time.time()
            rec = learner.iterate()
            timing[str(int(rec.iteration))] = time.time() - t0 - rec.fit_seconds - rec.optimise_seconds
            _checkpoint(unit, learner, robot, store, timing, planned)
        if unit.kind in SIM_RUN_KINDS:
            _hand_over_policy(unit, learner, store, study.learning_for(unit.task).sim_policy)
        write_episodes(
            folder / "experience.parquet",
            list(learner.experience),
            robot,
            _extra(unit, phase="experience"),
        )
    finally:
        robot.close()
    records = store.unit_records(unit.id)
    learn = records[records["iteration"] >= 1]
    return {
        "iterations": int(len(learn)),
        "final_loss": float(learn["episode_loss"].iloc[-1]) if len(learn) else None,
        "best_loss": float(learn["episode_loss"].min()) if len(learn) else None,
    }


def _learning_done(learner: Any) -> int:
    return sum(1 for r in learner.records if int(r.iteration) >= 1)


def _checkpoint(
    unit: Unit, learner: Any, robot: Robot, store: ResultsStore, timing: dict, planned: int
) -> None:
    """Save the learner (the resume point), then the newest iteration's outputs."""
    folder = store.unit_dir(unit.id)
    atomic_write(folder / "learner.ckpt", lambda p: learner.save(p))
    write_json(folder / "timing.json", timing)
    model = getattr(learner, "model", None)
    if model is not None and learner.records and hasattr(model, "to_dict"):
        # the GP this iteration's policy was optimised on: training data and hyperparameters
        write_json(folder / "gp" / f"iter_{int(learner.records[-1].iteration):03d}.json", model.to_dict())
    if learner.records:
        k = int(learner.records[-1].iteration)
        prediction = getattr(learner, "search_predictions", {}).get(k)
        if prediction is not None:
            write_parquet(
                folder / "predictions" / f"iter_{k:03d}.parquet",
                prediction_frame(prediction, robot.state_space.names),
            )
    _write_iterations(unit, learner, robot, store, timing, planned, only_last=True)


def prediction_frame(prediction: Any, names: Any) -> pd.DataFrame:
    """A search's predicted state marginals as a table: one row per (step, entry) with ``mean`` and ``sd``
    (step 0 is the initial distribution; state units)."""
    means = prediction.means.detach().cpu().numpy().reshape(-1, len(names))
    sds = np.sqrt(np.clip(np.diagonal(prediction.covs.detach().cpu().numpy(), axis1=-2, axis2=-1), 0, None))
    sds = sds.reshape(-1, len(names))
    steps = np.repeat(np.arange(means.shape[0]), len(names))
    entries = np.tile(list(names), means.shape[0])
    return pd.DataFrame({"step": steps, "entry": entries, "mean": means.ravel(), "sd": sds.ravel()})


def _write_iterations(
    unit: Unit,
    learner: Any,
    robot: Robot,
    store: ResultsStore,
    timing: dict,
    planned: int,
    only_last: bool = False,
) -> None:
    folder = store.unit_dir(unit.id)
    records = list(learner.records)
    rows = []
    for rec in records:
        phase = "initial" if int(rec.iteration) == 0 else "learning"
        rows.append(_record_row(unit, rec, phase, timing.get(str(int(rec.iteration)), float("nan"))))
    chosen = records[-1:] if only_last else records
    for rec in chosen:
        k = int(rec.iteration)
        ep_path = folder / "episodes" / f"iter_{k:03d}.parquet"
        if rec.episode is not None and (only_last or not ep_path.exists()):
            write_episodes(ep_path, [rec.episode], robot, _extra(unit, iteration=k))
        pol_path = folder / "policies" / f"iter_{k:03d}.json"
        if only_last or not pol_path.exists():
            write_json(pol_path, _policy_dict(learner, rec))
    write_parquet(folder / "records.parquet", _frame(rows))
    store.write_progress(unit.id, len(records), planned)


def _policy_dict(learner: Any, rec: Any) -> dict[str, Any]:
    """The policy that produced ``rec``'s episode, as ``BasePolicy.to_dict`` data."""
    data = learner.policy.to_dict()
    params = getattr(rec, "policy_params", None)
    if params is not None:
        from transfer.pilco import BasePolicy

        policy = BasePolicy.from_dict(data)
        policy.set_params(np.asarray(params, dtype=np.float64))
        data = policy.to_dict()
    return data


def _hand_over_policy(unit: Unit, learner: Any, store: ResultsStore, which: str) -> None:
    """Write ``policy.json``: the simulated run's best (lowest episode loss) or final policy."""
    folder = store.unit_dir(unit.id)
    learned = [r for r in learner.records if int(r.iteration) >= 1]
    rec = min(learned, key=lambda r: float(r.episode_loss)) if which == "best" else learned[-1]
    policy = read_json(folder / "policies" / f"iter_{int(rec.iteration):03d}.json")
    write_json(folder / "policy.json", policy)
    write_json(
        folder / "handover.json",
        {"which": which, "iteration": int(rec.iteration), "episode_loss": float(rec.episode_loss)},
    )
