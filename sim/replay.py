"""Open-loop replay of logged episodes in the simulator: the forward model of calibration.

A log (:mod:`sim.logs`) records, per control period, what the robot measured (``obs.*``) and the command
it held (``cmd.*``). :func:`load_logged_episodes` reads logs and checks that they can be replayed (the
columns the swimmer's state and commands need, no NaN, one set of active flippers and one control period).
:func:`replay` then runs the logged commands open loop in the swimmer for many parameter settings at
once, every (setting, episode) pair one robot of a batched ``mujoco.rollout`` call per control period
(:func:`sim.swimmer.step_batch`), from the logged initial state (:meth:`SwimmerRobot.set_observed_state`:
the measured part from the log, the hidden part at rest, as at ``reset``).

Multiple shooting (``shooting_horizon=K``): every ``K`` control periods the measured part of the state is
put back to the logged one (the hidden part, e.g. the linear velocity the sensors do not see, continues
from the simulation), so that a long episode's prediction does not drift away chaotically while each
segment still tests ``K`` periods of the dynamics.

The replayed robot has noise-free sensors without latency: it predicts what the sensors should read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sim.errors import ConfigError, LogSchemaError, SimulationDivergedError
from sim.hydro import FLIPPERS, HydroParams
from sim.logs import CMD_PREFIX, META_PREFIX, OBS_PREFIX, read_log
from sim.plc import PLC_FIELDS, advance_phase
from sim.sensors import BODY_STATE, SensorConfig, encoder_name, phase_name
from sim.swimmer import SwimmerConfig, SwimmerRobot, step_batch

__all__ = [
    "NOISE_FREE",
    "LoggedEpisode",
    "load_logged_episodes",
    "log_files",
    "logs_digest",
    "replay",
    "replay_state_names",
]

NOISE_FREE = SensorConfig(
    orientation_noise=0.0,
    gyro_noise=0.0,
    depth_noise=0.0,
    encoder_noise=0.0,
    velocity_noise=0.0,
    gyro_bias_std=0.0,
    gyro_bias_walk=0.0,
    attitude_error_std=0.0,
    yaw_drift=0.0,
)
"""The replayed robot's sensors: exact readings, no latency."""


def replay_state_names(flippers: Sequence[str]) -> tuple[str, ...]:
    """The state a replay compares and restarts from: the body state, then each active flipper's encoder,
    then its oscillator phase (the swimmer's default learner state)."""
    return (
        BODY_STATE.names + tuple(encoder_name(f) for f in flippers) + tuple(phase_name(f) for f in flippers)
    )


@dataclass(frozen=True)
class LoggedEpisode:
    """One logged episode, checked for replay.

    Args:
        source: the log file it came from.
        episode: its ``episode`` index in that file.
        states: `(T + 1) x S` measured states in :func:`replay_state_names` order (rad/s, rad, m, rad, rad;
            the phases are computed from the commands when the log lacks them).
        commands: `T x F` commands (``"<flipper>.<field>"`` order of :func:`sim.plc.plc_command_space`;
            an entry a ``HeldCommands`` robot held is filled in from the log's ``meta.held.<entry>``).
        flippers: the active flippers, model order.
        control_period: seconds per command.
        truth: the ``meta.hydro.*`` values the log recorded (a simulated robot's true parameters; empty for
            a physical robot's log).
    """

    source: str
    episode: int
    states: np.ndarray
    commands: np.ndarray
    flippers: tuple[str, ...]
    control_period: float
    truth: dict[str, float]

    @property
    def length(self) -> int:
        """Control periods ``T``."""
        return len(self.commands)

    @property
    def key(self) -> str:
        """``"<file name>#<episode>"``: how reports name the episode."""
        return f"{Path(self.source).name}#{self.episode}"


def log_files(path: str | os.PathLike[str]) -> list[Path]:
    """The Parquet logs at ``path``: the file itself, or every ``*.parquet`` in a folder (sorted by name).

    Raises:
        ConfigError: nothing there, or a folder without logs.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ConfigError(f"logs {str(path)!r}: no such file or folder")
    files = sorted(p for p in path.glob("*.parquet") if p.is_file())
    if not files:
        raise ConfigError(f"logs {str(path)!r}: the folder holds no *.parquet episode logs")
    return files


def logs_digest(files: Sequence[Path]) -> str:
    """SHA-256 (hex) of the logs' names and bytes: what a calibration's identity records."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).name.encode() + b"\0" + Path(f).read_bytes())
    return h.hexdigest()


def _meta_value(df: pd.DataFrame, key: str, source: str) -> object:
    col = META_PREFIX + key
    if col not in df.columns:
        raise LogSchemaError(
            f"{source}: missing column {col!r}; a replayable log records the robot's {key} "
            "(sim.interface.run_episode stores Robot.metadata() there)"
        )
    values = pd.unique(df[col])
    if len(values) != 1:
        raise LogSchemaError(
            f"{source}: column {col!r} holds several values {list(values)[:5]}; expected one"
        )
    return values[0]


def _episode_from_rows(rows: pd.DataFrame, source: str, episode: int, path: str) -> LoggedEpisode:
    where = f"{source}, episode {episode}"
    rows = rows.sort_values("step", kind="stable")
    steps = rows["step"].to_numpy()
    if not np.array_equal(steps, np.arange(len(rows))) or len(rows) < 2:
        raise LogSchemaError(
            f"{where}: steps must run 0..T (T >= 1) once each; got {steps[:10].tolist()}"
            f"{' ...' if len(steps) > 10 else ''} ({len(rows)} rows)"
        )
    flippers_text = _meta_value(rows, "active_flippers", where)
    flippers = tuple(str(flippers_text).split(",")) if isinstance(flippers_text, str) else ()
    unknown = [f for f in flippers if f not in FLIPPERS]
    if not flippers or unknown:
        raise LogSchemaError(
            f"{where}: meta.active_flippers = {flippers_text!r}; expected comma-separated flipper names from "
            f"{', '.join(FLIPPERS)}"
        )
    period = _meta_value(rows, "control_period", where)
    if not isinstance(period, int | float | np.number) or not np.isfinite(period) or period <= 0:
        raise LogSchemaError(f"{where}: meta.control_period = {period!r}; expected seconds > 0")
    period = float(period)
    time = rows["time"].to_numpy(dtype=np.float64)
    off = np.flatnonzero(np.abs(time - steps * period) > 1e-6 * max(1.0, period))
    if off.size:
        k = int(off[0])
        raise LogSchemaError(
            f"{where}, step {k}: time {time[k]:g} s is not step x control period ({k} x {period:g} "
            "s); the log "
            "was recorded with another control period than its meta.control_period says"
        )
    obs_names = BODY_STATE.names + tuple(encoder_name(f) for f in flippers)
    cmd_names = tuple(f"{f}.{k}" for f in flippers for k in PLC_FIELDS)
    held = {  # entries a sim.interface.HeldCommands robot held fixed: in meta.held.<entry>, not in cmd.*
        n: _meta_value(rows, "held." + n, where) for n in cmd_names
        if CMD_PREFIX + n not in rows.columns and META_PREFIX + "held." + n in rows.columns
    }
    rows = rows.assign(**{CMD_PREFIX + n: float(v) for n, v in held.items()})
    missing = [OBS_PREFIX + n for n in obs_names if OBS_PREFIX + n not in rows.columns]
    missing += [CMD_PREFIX + n for n in cmd_names if CMD_PREFIX + n not in rows.columns]
    if missing:
        raise LogSchemaError(
            f"{where}: missing columns {missing}; replaying a swimmer log with active flippers "
            f"{list(flippers)} needs obs.<{', '.join(obs_names)}> and "
            f"cmd.<flipper>.<{', '.join(PLC_FIELDS)}> (or, for an entry the robot held fixed, "
            "meta.held.<flipper>.<field>)"
        )
    extra_cmd = [
        c for c in rows.columns if c.startswith(CMD_PREFIX) and c[len(CMD_PREFIX) :] not in cmd_names
    ]
    if extra_cmd and rows[extra_cmd].iloc[:-1].notna().any().any():
        raise LogSchemaError(
            f"{where}: commands {extra_cmd} for flippers that meta.active_flippers ({list(flippers)}) does "
            "not list"
        )
    obs = rows[[OBS_PREFIX + n for n in obs_names]].to_numpy(dtype=np.float64)
    cmd = rows[[CMD_PREFIX + n for n in cmd_names]].to_numpy(dtype=np.float64)[:-1]
    for arr, names, prefix in ((obs, obs_names, OBS_PREFIX), (cmd, cmd_names, CMD_PREFIX)):
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            step, col = bad[0]
            n_bad = len(np.unique(bad[:, 0]))
            raise LogSchemaError(
                f"{where}, step {int(step)}: column {prefix + names[col]!r} is {arr[step, col]} "
                f"({n_bad} row(s) with non-finite values); replay needs every state and command finite "
                "(drop the episode or repair the log)"
            )
    phase_cols = [OBS_PREFIX + phase_name(f) for f in flippers]
    if all(c in rows.columns for c in phase_cols) and rows[phase_cols].notna().all().all():
        phases = rows[phase_cols].to_numpy(dtype=np.float64)
    else:  # the PLC's phase is the integral of the commanded frequency (sim.plc), from 0 at reset
        phases = np.zeros((len(rows), len(flippers)))
        for t, u in enumerate(cmd):
            phases[t + 1] = advance_phase(u, len(flippers), phases[t], period)
    truth = {
        c[len(META_PREFIX) + len("hydro.") :]: float(rows[c].iloc[0])
        for c in rows.columns
        if c.startswith(META_PREFIX + "hydro.") and pd.api.types.is_float_dtype(rows[c])
    }
    return LoggedEpisode(
        source=path,
        episode=episode,
        states=np.concatenate([obs, phases], axis=1),
        commands=cmd,
        flippers=flippers,
        control_period=period,
        truth=truth,
    )


def load_logged_episodes(
    paths: Sequence[str | os.PathLike[str]],
    *,
    flippers: Sequence[str] | None = None,
    control_period: float | None = None,
) -> list[LoggedEpisode]:
    """Read episode logs and check that they can be replayed together.

    Args:
        paths: Parquet log files (:func:`log_files` lists a folder's).
        flippers: the active flippers the logs must have been recorded with (None: whatever the first log
            has; every log must then agree).
        control_period: likewise, seconds.

    Returns:
        Every episode of every file, files in the given order, episodes by index.

    Raises:
        LogSchemaError: a file breaks the log schema, lacks a column replay needs, has a NaN row, or was
            recorded with other active flippers or another control period than the others (or than asked);
            the message names the file, the episode, the step and the column.
    """
    out: list[LoggedEpisode] = []
    want_f = tuple(f for f in FLIPPERS if f in flippers) if flippers is not None else None
    want_p = float(control_period) if control_period is not None else None
    from_f = from_p = "the calibration's robot section"
    for path in paths:
        source = f"log {str(path)!r}"
        df = read_log(path)
        for k, rows in df.groupby("episode", sort=True):
            ep = _episode_from_rows(rows, source, int(k), str(path))
            here = f"{source}, episode {ep.episode}"
            if want_f is None:
                want_f, from_f = ep.flippers, here
            if want_p is None:
                want_p, from_p = ep.control_period, here
            if ep.flippers != want_f:
                raise LogSchemaError(
                    f"{here}: recorded with active flippers {list(ep.flippers)}, but {from_f} has "
                    f"{list(want_f)}; calibrate logs of one flipper set together"
                )
            if abs(ep.control_period - want_p) > 1e-9 * max(1.0, want_p):
                raise LogSchemaError(
                    f"{here}: recorded with control period {ep.control_period:g} s, but {from_p} has "
                    f"{want_p:g} s; calibrate logs of one control period together"
                )
            out.append(ep)
    if not out:
        raise ConfigError("no episodes to replay: the logs are empty")
    return out


def replay(
    hydros: Sequence[HydroParams],
    episodes: Sequence[LoggedEpisode],
    *,
    shooting_horizon: int | None = None,
    config: SwimmerConfig | None = None,
) -> np.ndarray:
    """Replay every episode's logged commands under every parameter setting, batched.

    Args:
        hydros: `P` parameter settings.
        episodes: `E` logged episodes (one flipper set and control period: :func:`load_logged_episodes`).
        shooting_horizon: restart the measured state from the log every this many control periods (None:
            each episode in one open-loop shot).
        config: the swimmer's configuration (None: the default, with the episodes' flippers and period).

    Returns:
        `P x E x (T_max + 1) x S` predicted noise-free states in :func:`replay_state_names` order; rows past
        an episode's end are NaN, and so is everything after a setting's simulation diverged.
    """
    if not episodes or not hydros:
        raise ConfigError("replay needs at least one parameter setting and one episode")
    if shooting_horizon is not None and shooting_horizon < 1:
        raise ConfigError(f"shooting_horizon = {shooting_horizon}; give a number of control periods >= 1")
    flippers, period = episodes[0].flippers, episodes[0].control_period
    config = config or SwimmerConfig(active_flippers=flippers, control_period=period)
    if config.active_flippers != flippers or abs(config.control_period - period) > 1e-12:
        raise ConfigError(
            f"the swimmer has flippers {list(config.active_flippers)} and control period "
            f"{config.control_period} s; the logs {list(flippers)} and {period} s"
        )
    config = dataclasses.replace(
        config, encoders_in_state=True, phases_in_state=True, velocity_in_state=False
    )
    n_t = max(ep.length for ep in episodes) + 1
    dim = episodes[0].states.shape[1]
    out = np.full((len(hydros), len(episodes), n_t, dim), np.nan)
    robots: list[tuple[int, int, SwimmerRobot]] = []
    for p, hydro in enumerate(hydros):
        for e, ep in enumerate(episodes):
            robot = SwimmerRobot(hydro, NOISE_FREE, config, name="replay")
            out[p, e, 0] = robot.set_observed_state(ep.states[0], hidden="rest")
            robots.append((p, e, robot))
    alive = {(p, e) for p, e, _ in robots}
    for t in range(n_t - 1):
        batch = [(p, e, r) for p, e, r in robots if (p, e) in alive and t < episodes[e].length]
        if not batch:
            break
        if shooting_horizon is not None and t > 0 and t % shooting_horizon == 0:
            for _, e, r in batch:
                r.set_observed_state(episodes[e].states[t], hidden="keep")
        commands = [episodes[e].commands[t] for _, e, _ in batch]
        snapshots = [r.snapshot() for _, _, r in batch]
        try:
            states = step_batch([r for _, _, r in batch], commands)
        except SimulationDivergedError:  # one setting blew up: step the batch one robot at a time
            states = []
            for (_, _, r), snap in zip(batch, snapshots, strict=True):
                r.restore(snap)
            for (_, _, r), u in zip(batch, commands, strict=True):
                try:
                    states.append(r.step(u))
                except SimulationDivergedError:
                    states.append(None)
        for (p, e, _), x in zip(batch, states, strict=True):
            if x is None:
                alive.discard((p, e))
            else:
                out[p, e, t + 1] = x
    return out
