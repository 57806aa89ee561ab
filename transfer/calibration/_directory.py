"""The calibration directory: one calibration's storage and outputs, never another's.

Layout (``DIR`` is ``swimgait calibrate -o DIR``)::

    DIR/
      identity.json     hash of the config and the logs, the logs' names, format version (written first)
      config.yaml       the resolved config
      calibration.db    the optuna study (SQLite): every trial; a killed run resumes from it
      trials.csv        every trial (optuna's trials_dataframe)
      calibrated.yaml   the calibrated source simulator: `hydro: {name: value}`
      params.csv, heldout.csv, report.md, overlay.png    the report
      summary.json      the figures of the report (objectives, reduction, rollouts, times)
      .lock             held while a calibration runs in DIR

A directory that holds another calibration (another hash) or files that are not a calibration's is
refused before anything is written; the same config and logs continue the calibration there.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

from sim.errors import ConfigError
from transfer.study._store import atomic_write  # one atomic, umask-respecting write for every output

__all__ = ["CalibrationDirError", "CalibrationDirectory", "atomic_write", "write_json"]

FORMAT_VERSION = 1
IDENTITY = "identity.json"


class CalibrationDirError(ConfigError):
    """An output directory that cannot take this calibration."""


def write_json(path: Path, data: Any) -> None:
    """Atomically write JSON (sorted keys, indented)."""
    atomic_write(path, lambda p: p.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n"))


class CalibrationDirectory:
    """Claim ``path`` for the calibration with ``identity`` (a dict with at least ``hash``).

    Args:
        path: the directory (created if missing).
        identity: what identifies the calibration; ``identity["hash"]`` decides resume or refusal.

    Raises:
        CalibrationDirError: ``path`` is a file, holds another calibration, holds files that are not a
            calibration's, or a calibration is running in it now.
    """

    def __init__(self, path: str | os.PathLike[str], identity: dict[str, Any]) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise CalibrationDirError(f"output {str(self.path)!r} is a file; give a directory")
        own = self.path / IDENTITY
        self.resumed = False
        if own.is_file():
            try:
                theirs = json.loads(own.read_text())
            except (OSError, ValueError) as exc:
                raise CalibrationDirError(
                    f"{own} cannot be read ({exc}); this is not a usable calibration"
                ) from None
            if theirs.get("hash") != identity["hash"]:
                what = []
                if theirs.get("config_hash") != identity.get("config_hash"):
                    what.append("config")
                if theirs.get("logs_digest") != identity.get("logs_digest"):
                    what.append("logs")
                raise CalibrationDirError(
                    f"output {str(self.path)!r} holds another calibration (hash "
                    f"{theirs.get('hash')}; this one "
                    ""
                    f"is {identity['hash']}: the {' and '.join(what) or 'identity'} differ); "
                    "nothing was written. "
                    "Give another --output, or delete that directory to start over"
                )
            self.resumed = True
        elif self.path.is_dir() and any(p.name != ".lock" for p in self.path.iterdir()):
            names = sorted(p.name for p in self.path.iterdir())[:5]
            raise CalibrationDirError(
                f"output {str(self.path)!r} is not empty and holds no calibration (it has {names}); "
                "nothing was "
                "written. Give a new or empty directory"
            )
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()
        if not self.resumed:
            write_json(own, {**identity, "format_version": FORMAT_VERSION})

    def _lock(self) -> None:
        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise CalibrationDirError(
                f"a calibration is running in {str(self.path)!r} now; wait for it to end (a killed "
                "one leaves "
                "no lock behind)"
            ) from None
        self._fd: int | None = fd

    def release(self) -> None:
        """Release the lock (a no-op if not held)."""
        if getattr(self, "_fd", None) is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @property
    def storage(self) -> str:
        """The optuna storage URL (``sqlite:///DIR/calibration.db``)."""
        return f"sqlite:///{(self.path / 'calibration.db').resolve()}"
