"""Calibrating the source simulator against episode logs (issue 19).

``swimgait collect`` records episode logs (:mod:`sim.logs` schema) from a robot; ``swimgait calibrate``
fits named :class:`~sim.hydro.HydroParams` entries to them: every logged episode is replayed open loop in
the source simulator (:mod:`sim.replay`, batched through ``mujoco.rollout``), the objective is the
trajectory discrepancy on what the robot measures (:mod:`sim.discrepancy`), optuna searches (TPE or
CMA-ES, seeded, SQLite storage in the calibration directory so a killed run resumes), and the report
gives the estimates with their uncertainty, the held-out error before and after, and warnings for
parameters the logs cannot pin down and for logs no setting fits.

Public entry points: :func:`calibrate`, :func:`load_calibration_config` / :func:`calibration_from_yaml`
(:class:`CalibrationConfig`), :func:`collect_logs`, :func:`read_calibrated` (the ``hydro`` of a
``calibrated.yaml``, what a study's ``source.hydro`` may name).
"""

from typing import Any

from transfer.calibration._calibrated import read_calibrated
from transfer.calibration._config import (
    CalibrationConfig,
    ParameterRange,
    calibration_from_yaml,
    load_calibration_config,
)
from transfer.calibration._directory import CalibrationDirError

# the search, collection and report pull in optuna, the simulator and plotting: imported on first use, so
# that reading a study's calibration section (transfer.study) costs none of it
_LAZY = {
    "collect_logs": "transfer.calibration._collect",
    "CALIBRATED_FILE": "transfer.calibration._report",
    "parameter_table": "transfer.calibration._report",
    "CalibrationResult": "transfer.calibration._run",
    "build_problem": "transfer.calibration._run",
    "calibrate": "transfer.calibration._run",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "CALIBRATED_FILE",
    "CalibrationConfig",
    "CalibrationDirError",
    "CalibrationResult",
    "ParameterRange",
    "build_problem",
    "calibrate",
    "calibration_from_yaml",
    "collect_logs",
    "load_calibration_config",
    "parameter_table",
    "read_calibrated",
]
