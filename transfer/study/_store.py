"""The results directory: everything a study writes, written atomically as it happens.

Layout (``RESULTS`` is the study's ``output``)::

    RESULTS/
      study.yaml            the resolved study (every default written out)
      manifest.json         study hash, name, format version, creation time
      run.log               the engine's log
      records.parquet       every iteration record of every unit (rebuilt when a study finishes)
      robot.parquet         single-robot mode: one row per target episode (queue wait, start, end)
      units/<unit>/         one folder per work unit (see transfer.study._units)
        progress.json       iterations done / planned (polled for the live display)
        records.parquet     the unit's iteration records
        episodes.parquet    random units: the J random-command episodes (sim.logs schema)
        experience.parquet  learning units: all experience at the end (the final GP's data)
        episodes/iter_KKK.parquet  iteration K's episode (sim.logs schema)
        predictions/iter_KKK.parquet  what the search predicted for it: step, entry, mean, sd
        policies/iter_KKK.json   the policy that produced iteration K's episode
        gp/iter_KKK.json    the GP iteration K's policy was optimised on (data and hyperparameters)
        policy.json         the policy a simulated run hands to the target (SIM-FROM-*, SIM-CAL-FROM-*)
        calibration/        calibration units: the calibration directory (transfer.calibration layout:
                            calibration.db, calibrated.yaml, report.md, ...)
        prior.json          prior units: the GP fitted to a simulated run's experience (GP-SIM-*-PRIOR)
        handover.json       which iteration's policy policy.json is (``learning.sim_policy``)
        learner.ckpt        the learner after its last finished iteration (resume point)
        timing.json         wall seconds of each iteration's robot episode
        unit.log            the learner's and the GP's log lines
        error.txt           the traceback, if the unit failed (removed when it is retried)
        done.json           written last: the unit is finished
      report/               tables and figures (``swimgait table`` / ``swimgait plot``)

Records (one row per episode of a unit): ``unit, kind, setup, experience, policy, task, seed, domain``
(``target`` or ``source``), ``phase`` (``bootstrap`` for random episodes, ``initial`` for iteration 0,
``learning``), ``iteration``, ``episode_loss`` (cumulative loss ``sum_{t=1..T} L(x_t)``),
``predicted_loss`` (the optimised ``J``), ``n_data`` (transitions the GP was fitted on), ``fit_seconds``,
``optimise_seconds``, ``episode_seconds``.

Every file is written to a temporary name in its folder and moved into place with :func:`os.replace`,
so a killed study never leaves a half-written file under a real name; files get the usual permissions of
the process's umask (readable by the group and others unless the umask says otherwise), so that shared
file systems and other users can read results. A running study holds an exclusive lock on ``RESULTS/.lock``
(released when its process ends, however it ends): a second run on the same directory is refused.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from sim.errors import ConfigError

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
STUDY_FILE = "study.yaml"
LOCK_FILE = ".lock"


class ResultsError(ConfigError):
    """A results directory that cannot be used for this study (another study's, or not a results dir)."""


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write ``path`` atomically: ``write(tmp)`` fills a temporary file that then replaces ``path``.

    Args:
        path: the final file.
        write: called with the temporary path to write to.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file a normal file's mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_UMASK: int | None = None


def _umask() -> int:
    """The process's umask (read once; ``os.umask`` can only be read by setting it)."""
    global _UMASK
    if _UMASK is None:
        _UMASK = os.umask(0o022)
        os.umask(_UMASK)
    return _UMASK


def read_parquet(path: Path, what: str, recover: str) -> pd.DataFrame:
    """Read a Parquet file of a results directory; a damaged one is a :class:`ResultsError` naming the file,
    what it holds and ``recover`` (what the user can do)."""
    try:
        return pd.read_parquet(path)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise ResultsError(f"{path} ({what}) cannot be read: {exc}. {recover}") from None


def write_text(path: Path, text: str) -> None:
    """Atomically write a text file."""
    atomic_write(path, lambda p: p.write_text(text))


def write_json(path: Path, data: Any) -> None:
    """Atomically write JSON (sorted keys, indented)."""
    write_text(path, json.dumps(data, indent=1, sort_keys=True, default=_json_default) + "\n")


def read_json(path: Path) -> Any:
    """Read a JSON file written by :func:`write_json`."""
    return json.loads(Path(path).read_text())


def write_parquet(path: Path, frame: pd.DataFrame) -> None:
    """Atomically write a DataFrame as Parquet (no index)."""
    atomic_write(path, lambda p: frame.to_parquet(p, index=False))


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


class ResultsStore:
    """A study's results directory.

    Args:
        root: the directory (created on :meth:`claim`).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._lock: int | None = None

    # ------------------------------------------------------------------ identity

    @property
    def manifest_path(self) -> Path:
        """``RESULTS/manifest.json``."""
        return self.root / MANIFEST

    def manifest(self) -> dict[str, Any] | None:
        """The manifest, or ``None`` if the directory holds none.

        Raises:
            ResultsError: the manifest is damaged (naming the file and how to recover).
        """
        if not self.manifest_path.exists():
            return None
        try:
            data = read_json(self.manifest_path)
        except (OSError, ValueError) as exc:
            data, problem = None, str(exc)
        else:
            problem = "" if isinstance(data, dict) and "hash" in data else "it holds no study hash"
        if problem:
            raise ResultsError(
                f"{self.manifest_path} is damaged ({problem}); nothing was changed. It records which study "
                f"the directory holds: if {self.root / STUDY_FILE} is intact, delete {MANIFEST} and run "
                f"`swimgait run --resume {self.root}`, which rebuilds it from the study file"
            )
        return data

    def lock(self) -> None:
        """Take the directory's exclusive lock (``RESULTS/.lock``) for as long as this process runs the
        study, or until :meth:`release`.

        Raises:
            ResultsError: another process holds it (naming its pid and start time); nothing is touched.
        """
        if self._lock is not None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise ResultsError(
                f"{self.root} is in use by another swimgait run ({holder}); nothing was written. Wait for "
                "it to finish or stop it, then run again (finished work is kept)"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode())
        self._lock = fd

    def release(self) -> None:
        """Release the lock taken by :meth:`lock` (a no-op if not held)."""
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            os.close(self._lock)
            self._lock = None

    def claim(self, study_hash: str, study_yaml: str, study_name: str) -> bool:
        """Make this directory the home of a study, or check that it already is.

        Args:
            study_hash: :meth:`Study.hash` of the study to run.
            study_yaml: the resolved study, written to ``study.yaml``.
            study_name: for messages and the manifest.

        Returns:
            ``True`` if the directory already held this study (a resume), ``False`` if it was new.

        The directory's lock (:meth:`lock`) is taken first and held until :meth:`release` or the end of
        the process.

        Raises:
            ResultsError: the directory holds another study, or files that are not a study's results, or
                another run holds its lock; nothing in it is touched.
        """
        manifest = self.manifest()
        if manifest is not None and manifest.get("merged_from"):
            raise ResultsError(
                f"{self.root} is a merge of {len(manifest['merged_from'])} slices (`swimgait merge`): "
                "nothing runs into it. Run or resume the slices themselves, then merge them again."
            )
        if manifest is not None and manifest.get("hash") != study_hash:
            raise self._another_study(manifest, study_hash, study_name)
        if manifest is None and self.root.exists() and self._foreign_files():
            rebuilt = self._manifest_from_study_file(study_hash, study_name)
            if not rebuilt:
                raise ResultsError(
                    f"{self.root} is not empty and holds no {MANIFEST}: it is not a swimgait results "
                    "directory. Nothing was written. Choose a fresh directory (--output DIR)."
                )
        created = not self.root.exists()
        try:
            self.lock()
        except OSError as exc:
            raise ResultsError(f"cannot create the results directory {self.root}: {exc.strerror}") from None
        try:
            return self._claim_locked(study_hash, study_yaml, study_name)
        except BaseException:
            self.release()
            if created:
                shutil.rmtree(self.root, ignore_errors=True)
            raise

    def _another_study(self, manifest: dict[str, Any], study_hash: str, study_name: str) -> ResultsError:
        return ResultsError(
            f"results directory {self.root} holds another study ({manifest.get('name')!r}, hash "
            f"{manifest.get('hash')}); this study ({study_name!r}) has hash {study_hash}. Nothing "
            "was written. Choose a fresh directory (--output DIR) or remove the old results."
        )

    def _foreign_files(self) -> bool:
        return any(p.name != LOCK_FILE for p in self.root.iterdir())

    def _manifest_from_study_file(self, study_hash: str, study_name: str) -> bool:
        """With the manifest gone but this very study's ``study.yaml`` in place, write the manifest again
        (the recovery :meth:`manifest` suggests). Returns whether it did."""
        path = self.root / STUDY_FILE
        if not path.exists():
            return False
        from transfer.study._config import study_from_yaml

        try:
            found = study_from_yaml(path.read_text(), source=str(path), check_output=False).hash()
        except (ConfigError, OSError, UnicodeDecodeError):
            return False
        if found != study_hash:
            raise ResultsError(
                f"{self.root} holds the study file of another study (hash {found}; this study's is "
                f"{study_hash}) and no {MANIFEST}. Nothing was written. Choose a fresh directory "
                "(--output DIR)."
            )
        write_json(
            self.manifest_path,
            {"hash": study_hash, "name": study_name, "format": FORMAT_VERSION, "created": time.time(),
             "rebuilt": True},
        )
        return True

    def _claim_locked(self, study_hash: str, study_yaml: str, study_name: str) -> bool:
        manifest = self.manifest()
        if manifest is not None:
            if manifest.get("hash") != study_hash:
                raise self._another_study(manifest, study_hash, study_name)
            return True
        if self._foreign_files():
            raise ResultsError(
                f"{self.root} is not empty and holds no {MANIFEST}: it is not a swimgait results directory. "
                "Nothing was written. Choose a fresh directory (--output DIR)."
            )
        write_text(self.root / STUDY_FILE, study_yaml)
        write_json(
            self.manifest_path,
            {"hash": study_hash, "name": study_name, "format": FORMAT_VERSION, "created": time.time()},
        )
        return False

    def study_yaml(self) -> str:
        """The resolved study text, raising a clear error if this is not a results directory."""
        path = self.root / STUDY_FILE
        if not path.exists():
            raise ResultsError(f"{self.root} is not a swimgait results directory (no {STUDY_FILE})")
        return path.read_text()

    def study(self) -> Any:
        """The resolved study these results were written by (a ``transfer.study.Study``), read from their
        ``study.yaml``; errors name that file and line.

        Raises:
            ResultsError: this is not a results directory.
            ConfigError: the study file does not validate.
        """
        from transfer.study._config import study_from_yaml

        return study_from_yaml(self.study_yaml(), source=str(self.root / STUDY_FILE), check_output=False)

    def check_study_file(self) -> Any:
        """:meth:`study`, checked against the manifest: the study file must still give the hash the results
        were written under.

        Raises:
            ResultsError: it gives another hash. The directory was written by a swimgait whose defaults
                differ from this one's (an option added since, whose new default is not what ran), so its
                units cannot be matched to this version's; nothing is read from it.
        """
        study = self.study()
        manifest, found = self.manifest(), study.hash()
        if manifest is not None and manifest.get("hash") not in (None, found):
            raise ResultsError(
                f"{self.root / STUDY_FILE} now gives study hash {found}, not the {manifest['hash']} "
                f"its {MANIFEST} was written under: these results were made by a swimgait whose defaults "
                "differ from this one's (an option added since, e.g. calibration.search.start, whose "
                "behaviour before 2026-12-24 is `start: middle`). Nothing was read from it. Write the "
                "option's old value into that study.yaml if that is what ran"
            )
        return study

    # ------------------------------------------------------------------ units

    def unit_dir(self, unit_id: str) -> Path:
        """The folder of one work unit."""
        return self.root / "units" / unit_id

    def is_done(self, unit_id: str) -> bool:
        """Whether the unit finished (its ``done.json`` exists)."""
        return (self.unit_dir(unit_id) / "done.json").exists()

    def mark_done(self, unit_id: str, summary: dict[str, Any]) -> None:
        """Write the unit's ``done.json`` (the last file a unit writes)."""
        write_json(self.unit_dir(unit_id) / "done.json", summary)

    def progress(self, unit_id: str) -> dict[str, Any] | None:
        """The unit's ``progress.json`` (``{"done": k, "planned": n}``), or ``None``."""
        path = self.unit_dir(unit_id) / "progress.json"
        try:
            return read_json(path)
        except (OSError, ValueError):
            return None

    def write_progress(self, unit_id: str, done: int, planned: int, **extra: Any) -> None:
        """Update the unit's ``progress.json``."""
        write_json(self.unit_dir(unit_id) / "progress.json", {"done": done, "planned": planned, **extra})

    def clear_unit(self, unit_id: str) -> None:
        """Remove an unfinished unit's files (never a finished unit's)."""
        if self.is_done(unit_id):
            raise ResultsError(f"refusing to clear finished unit {unit_id}")
        shutil.rmtree(self.unit_dir(unit_id), ignore_errors=True)

    def unit_records(self, unit_id: str) -> pd.DataFrame | None:
        """A unit's iteration records, or ``None`` if it has written none."""
        path = self.unit_dir(unit_id) / "records.parquet"
        return read_parquet(path, "the unit's records", _redo(self, unit_id)) if path.exists() else None

    # ------------------------------------------------------------------ study-level tables

    def records(self) -> pd.DataFrame:
        """Every iteration record of the study (``records.parquet``; rebuilt from units if missing).

        Raises:
            ResultsError: the directory holds no records yet.
        """
        path = self.root / "records.parquet"
        if path.exists():
            return read_parquet(
                path, "the study's records", "It is rebuilt from the units' records: delete it and run "
                f"`swimgait run --resume {self.root}` (or `swimgait table`)"
            )
        frame = self.collect_records()
        if frame.empty:
            raise ResultsError(f"{self.root} holds no iteration records yet; run the study first")
        return frame

    def collect_records(self) -> pd.DataFrame:
        """Concatenate every unit's records (finished or not), sorted by unit and iteration."""
        frames = []
        units = self.root / "units"
        if units.exists():
            for path in sorted(units.glob("**/records.parquet")):
                unit = path.parent.relative_to(units).as_posix()
                frames.append(read_parquet(path, "a unit's records", _redo(self, unit)))
        if not frames:
            return pd.DataFrame()
        frame = pd.concat(frames, ignore_index=True)
        return frame.sort_values(["unit", "iteration"], kind="stable").reset_index(drop=True)

    def write_records(self) -> pd.DataFrame:
        """Rebuild ``records.parquet`` from the units and return it."""
        frame = self.collect_records()
        if not frame.empty:
            write_parquet(self.root / "records.parquet", frame)
        return frame


def _redo(store: ResultsStore, unit_id: str) -> str:
    """How to recover from a damaged file of a unit: run the unit again."""
    return (
        f"Its unit is run again if you delete {store.unit_dir(unit_id)} and run `swimgait run --resume "
        f"{store.root}` (units that read it are run again too only if you delete them as well)"
    )
