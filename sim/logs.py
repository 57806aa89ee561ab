"""Episode logs: :class:`~sim.interface.Episode` ↔ pandas DataFrame ↔ Parquet file.

One row per control-period boundary ``t = 0..T`` of each episode (``T + 1`` rows per episode); several
episodes stack in one frame, told apart by ``episode``. Columns, in this order:

==========================  ===============  =================================================================
column                      dtype            meaning
==========================  ===============  =================================================================
``episode``                 int64            episode index within the log (set by the caller)
``step``                    int64            control-period boundary ``t``, 0..T within the episode
``time``                    float64          ``t * control_period``, seconds since reset
``robot``                   string           ``metadata["robot"]`` (null if absent)
``task``                    string           ``metadata["task"]``: a task name (a :class:`~sim.tasks.Task` is
                                             stored by its ``name``), null if absent
``seed``                    Int64            ``metadata["seed"]``, nullable (``reset`` seed; null if None)
``cmd.<command name>``      float64          the command held *from* this step to the next, one column per
                                             command entry (``cmd.back_left.amplitude``, radians; hertz for
                                             ``.frequency``); NaN on the last row (``t = T``)
``obs.<state name>``        float64          the learner state at this step (``obs.roll``, ...), units of the
                                             robot's :class:`~sim.interface.StateSpace`
``sensor.<reading name>``   float64          raw sensor readings after this step (``Robot.sensors()``, e.g.
                                             flipper encoder angles); NaN where a reading is missing
``meta.<key>``              any scalar       every other scalar ``Episode.metadata`` entry (``meta.horizon``,
                                             ``meta.control_period`` in seconds, ...), repeated on every row
==========================  ===============  =================================================================

Required: ``episode, step, time, robot, task, seed`` and at least one ``obs.*`` and one ``cmd.*`` column;
any other column name is a schema error (extra per-episode facts go in ``meta.<key>``). ``robot`` and
``task`` may also be ``object`` columns holding only strings and nulls; ``seed`` any integer dtype.

The state and command *order* is the column order. Names come from ``state_names``/``command_names``
arguments, else ``metadata["state_names"]``/``metadata["command_names"]`` (what
:meth:`sim.gym_env.SwimmerEnv.episode` records), else the placeholders ``state_0``.., ``command_0``...
:func:`frame_to_episode` always puts both back into ``metadata`` as tuples.

Round trip (:func:`episode_to_frame` → :func:`write_log` → :func:`read_episodes`) returns the same states,
commands, sensors and scalar metadata, with these normalisations:

- ``robot``, ``task`` and ``seed`` keys are always present (None when absent or null);
- every episode read from a multi-episode log has every ``meta.*`` key of the log (None, or NaN in float
  columns, where its own metadata lacked the key);
- non-scalar metadata (lists, dicts, arrays; other than the two name lists) is not stored, and a warning
  names the keys;
- an episode whose sensor dicts are all empty (the ``Robot.sensors`` default) comes back with
  ``sensors=None``.
"""

from __future__ import annotations

import math
import os
import tempfile
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sim.errors import ConfigError, DataError, LogSchemaError
from sim.interface import CommandSpace, Episode, StateSpace

__all__ = [
    "CMD_PREFIX",
    "META_PREFIX",
    "OBS_PREFIX",
    "REQUIRED_COLUMNS",
    "SENSOR_PREFIX",
    "check_log_frame",
    "episode_to_frame",
    "frame_to_episode",
    "read_episodes",
    "read_log",
    "write_log",
]

CMD_PREFIX = "cmd."
OBS_PREFIX = "obs."
SENSOR_PREFIX = "sensor."
META_PREFIX = "meta."
REQUIRED_COLUMNS: tuple[str, ...] = ("episode", "step", "time", "robot", "task", "seed")
"""Columns every log has, before the prefixed ones."""

_NAME_KEYS = ("state_names", "command_names")
_RESERVED_META = ("robot", "task", "seed", *_NAME_KEYS)
_STRING = pd.StringDtype()  # "string" with pd.NA; available in pandas 2 and 3
_FLOAT_PREFIXES = (CMD_PREFIX, OBS_PREFIX, SENSOR_PREFIX)


def episode_to_frame(
    episode: Episode,
    episode_index: int,
    control_period: float | None = None,
    *,
    state_names: StateSpace | Sequence[str] | None = None,
    command_names: CommandSpace | Sequence[str] | None = None,
) -> pd.DataFrame:
    """One episode as a log frame (schema in the module docstring).

    Args:
        episode: the :class:`~sim.interface.Episode`, `(T + 1) x S` states and `T x F` commands.
        episode_index: the value of the ``episode`` column (>= 0).
        control_period: seconds per step for the ``time`` column; None takes
            ``episode.metadata["control_period"]``. Stored as ``meta.control_period``.
        state_names: `S` state entry names (or the robot's ``StateSpace``); None: see the module docstring.
        command_names: `F` command entry names (or the robot's ``CommandSpace``); None: likewise.

    Returns:
        A DataFrame of ``T + 1`` rows.

    Raises:
        ConfigError: no control period is known, or names do not match the episode's dimensions.
        DataError: a sensor reading is not a number.
    """
    bad_index = isinstance(episode_index, bool) or not isinstance(episode_index, int | np.integer)
    if bad_index or episode_index < 0:
        raise ConfigError(f"episode_index must be an int >= 0, got {episode_index!r}")
    meta = dict(episode.metadata)
    dt = control_period if control_period is not None else meta.get("control_period")
    if dt is None:
        raise ConfigError(
            f"episode {episode_index}: no control period; pass control_period= (seconds) or record "
            "metadata['control_period'] (Robot.metadata() does)"
        )
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ConfigError(f"episode {episode_index}: control period must be > 0 seconds, got {dt!r}")
    meta["control_period"] = dt

    n_rows, s_dim = episode.states.shape
    f_dim = episode.commands.shape[1]
    s_names = _resolve_names(state_names, meta.get("state_names"), s_dim, "state", episode_index)
    c_names = _resolve_names(command_names, meta.get("command_names"), f_dim, "command", episode_index)

    steps = np.arange(n_rows, dtype=np.int64)
    columns: dict[str, Any] = {
        "episode": np.full(n_rows, int(episode_index), dtype=np.int64),
        "step": steps,
        "time": steps.astype(np.float64) * dt,
        "robot": pd.array([_as_str(meta.get("robot"))] * n_rows, dtype=_STRING),
        "task": pd.array([_task_str(meta.get("task"))] * n_rows, dtype=_STRING),
        "seed": pd.array([_as_seed(meta.get("seed"), episode_index)] * n_rows, dtype="Int64"),
    }
    commands = np.full((n_rows, f_dim), np.nan)
    commands[:-1] = episode.commands
    for j, name in enumerate(c_names):
        columns[CMD_PREFIX + name] = commands[:, j]
    for j, name in enumerate(s_names):
        columns[OBS_PREFIX + name] = episode.states[:, j].copy()
    for name, values in _sensor_columns(episode, episode_index).items():
        columns[SENSOR_PREFIX + name] = values

    skipped = []
    for key, value in meta.items():
        if key in _RESERVED_META:
            continue
        scalar = _as_scalar(value)
        if scalar is _NOT_SCALAR:
            skipped.append(key)
            continue
        columns[META_PREFIX + str(key)] = [scalar] * n_rows
    if skipped:
        warnings.warn(
            f"episode {episode_index}: metadata keys {skipped} are not scalars and are not stored in the log",
            stacklevel=2,
        )
    return pd.DataFrame(columns)


def frame_to_episode(df: pd.DataFrame) -> Episode:
    """Rebuild the :class:`~sim.interface.Episode` from one episode's rows (inverse of episode_to_frame).

    Args:
        df: log rows of exactly one episode, any row order.

    Returns:
        The episode; ``metadata`` holds ``robot``, ``task``, ``seed``, ``state_names``, ``command_names``
        and every ``meta.<key>`` as ``key``.

    Raises:
        LogSchemaError: the frame breaks the schema, holds several episodes, or its steps are not 0..T.
    """
    check_log_frame(df, "frame")
    episodes = pd.unique(df["episode"])
    if len(episodes) != 1:
        raise LogSchemaError(
            f"frame holds episodes {sorted(int(e) for e in episodes)}; pass one episode's rows "
            "(df[df.episode == k]) or use read_episodes"
        )
    return _episode_from_rows(df, "frame")


def write_log(path: str | os.PathLike[str], frames: pd.DataFrame | Iterable[pd.DataFrame]) -> Path:
    """Write episode frames to one Parquet file, atomically.

    The frames are validated first; the file is written to a temporary file in the same folder and moved
    over ``path`` with ``os.replace``, so a failed write leaves any existing file untouched.

    Args:
        path: destination ``.parquet`` file; missing parent folders are created.
        frames: one log frame or an iterable of them (e.g. one per episode).

    Returns:
        The path written.

    Raises:
        ConfigError: no frames were given.
        LogSchemaError: a frame breaks the schema, ``(episode, step)`` pairs repeat, or a column cannot
            be stored (mixed types), naming the file and the columns.
    """
    path = Path(path)
    if isinstance(frames, pd.DataFrame):
        df = frames
    else:
        frame_list = list(frames)
        if not frame_list:
            raise ConfigError(f"write_log({str(path)!r}): no frames given; pass at least one episode frame")
        df = pd.concat(frame_list, ignore_index=True)
    source = f"log {str(path)!r} (not written)"
    check_log_frame(df, source)
    dup = df.duplicated(["episode", "step"])
    if dup.any():
        first = df.loc[dup, ["episode", "step"]].iloc[0]
        raise LogSchemaError(
            f"{source}: {int(dup.sum())} rows repeat an (episode, step) pair, first episode "
            f"{int(first['episode'])} step {int(first['step'])}; give each episode frame its own "
            "episode_index"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        try:
            df.to_parquet(tmp_name, index=False)
        except (ValueError, TypeError, NotImplementedError) as exc:  # pyarrow's Arrow*Error subclass these
            raise LogSchemaError(f"{source}: a column cannot be stored in Parquet: {exc}") from exc
        os.replace(tmp_name, path)
    finally:
        if os.path.exists(tmp_name):
            os.remove(tmp_name)
    return path


def read_log(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read and validate a Parquet episode log.

    Args:
        path: a file written by :func:`write_log`.

    Returns:
        The log frame, rows in file order.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        LogSchemaError: the file is not Parquet, or columns are missing or have the wrong dtype (the message
            names the file, each column and what was expected).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode log {str(path)!r} does not exist")
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several unrelated types for a non-Parquet file
        raise LogSchemaError(f"log {str(path)!r} cannot be read as Parquet: {exc}") from exc
    check_log_frame(df, f"log {str(path)!r}")
    return df


def read_episodes(path: str | os.PathLike[str]) -> list[Episode]:
    """Read a log file and rebuild its episodes, ordered by ``episode`` index.

    Args:
        path: a file written by :func:`write_log`.

    Returns:
        One :class:`~sim.interface.Episode` per episode index (see :func:`frame_to_episode`).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        LogSchemaError: as :func:`read_log`, or an episode's steps are not 0..T.
    """
    df = read_log(path)
    return [
        _episode_from_rows(rows, f"log {str(path)!r}, episode {int(k)}")
        for k, rows in df.groupby("episode", sort=True)
    ]


def check_log_frame(df: pd.DataFrame, source: str = "frame") -> None:
    """Check a frame against the log schema; raise one error listing every problem.

    Args:
        df: the frame to check.
        source: where it came from, for the message (e.g. ``"log 'runs/a.parquet'"``).

    Raises:
        LogSchemaError: naming ``source``, the missing columns, the columns with wrong dtypes (found vs
            expected) and any columns outside the schema.
    """
    if not isinstance(df, pd.DataFrame):
        raise LogSchemaError(f"{source}: expected a pandas DataFrame, got {type(df).__name__}")
    cols = [str(c) for c in df.columns]
    problems: list[str] = []
    missing = [c for c in REQUIRED_COLUMNS if c not in cols]
    if not any(c.startswith(OBS_PREFIX) for c in cols):
        missing.append(f"{OBS_PREFIX}<state name> (at least one)")
    if not any(c.startswith(CMD_PREFIX) for c in cols):
        missing.append(f"{CMD_PREFIX}<command name> (at least one)")
    if missing:
        problems.append(f"missing required columns {missing}")

    wrong: list[str] = []
    for col in ("episode", "step"):
        if col in cols and not _is_plain_int(df[col]):
            wrong.append(f"{col!r} is {df[col].dtype}, expected int64 without nulls")
    if "time" in cols and not pd.api.types.is_float_dtype(df["time"]):
        wrong.append(f"'time' is {df['time'].dtype}, expected float64 (seconds)")
    for col in ("robot", "task"):
        if col in cols and not _is_str_column(df[col]):
            wrong.append(f"{col!r} is {df[col].dtype}, expected string (or object of str/null)")
    if "seed" in cols and not pd.api.types.is_integer_dtype(df["seed"]):
        wrong.append(f"'seed' is {df['seed'].dtype}, expected Int64 (nullable integer)")
    for col in cols:
        if col.startswith(_FLOAT_PREFIXES) and not pd.api.types.is_float_dtype(df[col]):
            wrong.append(f"{col!r} is {df[col].dtype}, expected float64")
    if wrong:
        problems.append("wrong dtypes: " + "; ".join(wrong))

    unknown = [
        c for c in cols
        if c not in REQUIRED_COLUMNS and not c.startswith((*_FLOAT_PREFIXES, META_PREFIX))
    ]
    if unknown:
        problems.append(
            f"unexpected columns {unknown} (allowed: {list(REQUIRED_COLUMNS)} and cmd.*, obs.*, sensor.*, "
            "meta.* columns)"
        )
    if len(set(cols)) != len(cols):
        problems.append(f"duplicate column names {sorted({c for c in cols if cols.count(c) > 1})}")
    if problems:
        raise LogSchemaError(
            f"{source} does not match the episode-log schema (sim/logs.py): " + "; ".join(problems)
        )


# --------------------------------------------------------------------------------------------- helpers

_NOT_SCALAR = object()


def _episode_from_rows(df: pd.DataFrame, source: str) -> Episode:
    rows = df.sort_values("step", kind="stable")
    steps = rows["step"].to_numpy()
    if not np.array_equal(steps, np.arange(len(rows))):
        raise LogSchemaError(
            f"{source}: steps must run 0..T once each; got {steps[:10].tolist()}"
            f"{' ...' if len(steps) > 10 else ''} ({len(steps)} rows)"
        )
    # A column another episode of the same log has but this one lacks is all-null here: not ours.
    def present(prefix: str, rows_used: pd.DataFrame) -> list[str]:
        return [c for c in rows.columns if c.startswith(prefix) and rows_used[c].notna().any()]

    obs_cols = present(OBS_PREFIX, rows)
    cmd_cols = present(CMD_PREFIX, rows.iloc[:-1]) if len(rows) > 1 else [
        c for c in rows.columns if c.startswith(CMD_PREFIX)
    ]
    sensor_cols = present(SENSOR_PREFIX, rows)

    states = rows[obs_cols].to_numpy(dtype=np.float64)
    commands = rows[cmd_cols].to_numpy(dtype=np.float64)[:-1]
    first = rows.iloc[0]
    metadata: dict[str, Any] = {
        "robot": _py(first["robot"]),
        "task": _py(first["task"]),
        "seed": None if pd.isna(first["seed"]) else int(first["seed"]),
        "state_names": tuple(c[len(OBS_PREFIX):] for c in obs_cols),
        "command_names": tuple(c[len(CMD_PREFIX):] for c in cmd_cols),
    }
    for col in rows.columns:
        if col.startswith(META_PREFIX):
            value = _py(first[col])
            if not pd.api.types.is_float_dtype(rows[col]) and _is_nan(value):
                value = None  # a key other episodes have: null in a str/object column, not a float NaN
            metadata[col[len(META_PREFIX):]] = value
    sensors = None
    if sensor_cols:
        values = rows[sensor_cols].to_numpy(dtype=np.float64)
        names = [c[len(SENSOR_PREFIX):] for c in sensor_cols]
        sensors = [
            {n: float(v) for n, v in zip(names, row, strict=True) if not np.isnan(v)} for row in values
        ]
    try:
        return Episode(states, commands, metadata, sensors)
    except DataError as exc:
        raise LogSchemaError(f"{source}: {exc}") from exc


def _resolve_names(
    given: StateSpace | CommandSpace | Sequence[str] | None,
    recorded: Any,
    dim: int,
    what: str,
    episode_index: int,
) -> tuple[str, ...]:
    if isinstance(given, StateSpace | CommandSpace):
        names: Sequence[Any] = given.names
    elif given is not None:
        names = given
    elif recorded is not None:
        names = recorded
    else:
        return tuple(f"{what}_{i}" for i in range(dim))
    if isinstance(names, str) or not all(isinstance(n, str) and n for n in names):
        raise ConfigError(
            f"episode {episode_index}: {what} names must be a sequence of non-empty str, got {names!r}"
        )
    names = tuple(names)
    if len(names) != dim:
        raise ConfigError(
            f"episode {episode_index}: {len(names)} {what} names {names} for {dim} {what} entries"
        )
    if len(set(names)) != dim:
        raise ConfigError(f"episode {episode_index}: {what} names repeat: {names}")
    return names


def _sensor_columns(episode: Episode, episode_index: int) -> dict[str, np.ndarray]:
    readings = episode.sensors
    if not readings:
        return {}
    n_rows = len(episode.states)
    if len(readings) != n_rows:
        raise DataError(
            f"episode {episode_index}: {len(readings)} sensor readings for {n_rows} states; expected one "
            "dict per state (T + 1)"
        )
    names: dict[str, None] = {}
    for reading in readings:
        names.update(dict.fromkeys(reading))
    out = {str(n): np.full(n_rows, np.nan) for n in names}
    for t, reading in enumerate(readings):
        for name, value in reading.items():
            try:
                out[str(name)][t] = float(value)
            except (TypeError, ValueError):
                raise DataError(
                    f"episode {episode_index}, step {t}: sensor reading {name!r} = {value!r} is not a number"
                ) from None
    return out


def _as_scalar(value: Any) -> Any:
    if value is None or isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, np.generic):
        return value.item()
    return _NOT_SCALAR


def _as_str(value: Any) -> str | None:
    return None if value is None else str(value)


def _task_str(value: Any) -> str | None:
    if value is None:
        return None
    name = getattr(value, "name", None)  # a sim.tasks.Task, without importing it here
    return name if isinstance(name, str) else str(value)


def _as_seed(value: Any, episode_index: int) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"episode {episode_index}: metadata['seed'] must be an int or None, got {value!r}")
    return int(value)


def _py(value: Any) -> Any:
    """A pandas/numpy cell as a plain Python value (null → None; float NaN stays NaN)."""
    if value is None or value is pd.NA:
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def _is_plain_int(series: pd.Series) -> bool:
    return pd.api.types.is_integer_dtype(series) and not series.isna().any()


def _is_str_column(series: pd.Series) -> bool:
    if pd.api.types.is_string_dtype(series.dtype) and not pd.api.types.is_object_dtype(series.dtype):
        return True
    if pd.api.types.is_object_dtype(series.dtype):
        return all(v is None or v is pd.NA or isinstance(v, str) or _is_nan(v) for v in series)
    return False


def _is_nan(value: Any) -> bool:
    return isinstance(value, float) and math.isnan(value)
