"""Reading a ``calibrated.yaml``: the calibrated source simulator's HydroParams entries."""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from sim.errors import ConfigError
from sim.hydro import HydroParams

__all__ = ["read_calibrated"]


def read_calibrated(path: str | os.PathLike[str]) -> dict[str, float]:
    """The ``hydro`` mapping of a ``calibrated.yaml`` (``swimgait calibrate``'s output), checked.

    Args:
        path: the file (a calibration directory is accepted too: its ``calibrated.yaml``).

    Returns:
        HydroParams entry -> value (SI units, ``HydroParams.spec()``).

    Raises:
        ConfigError: missing or unreadable file, no ``hydro`` mapping, unknown entries or values outside
            their ranges.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "calibrated.yaml"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"calibrated parameters {str(path)!r} cannot be read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"calibrated parameters {str(path)!r}: broken YAML: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("hydro"), dict):
        raise ConfigError(
            f"calibrated parameters {str(path)!r}: expected a mapping `hydro: {{name: value}}` "
            "(what swimgait calibrate writes)"
        )
    hydro = data["hydro"]
    bad = {k: v for k, v in hydro.items() if isinstance(v, bool) or not isinstance(v, int | float)}
    if bad:
        raise ConfigError(f"calibrated parameters {str(path)!r}: values {bad} are not numbers")
    try:
        HydroParams().replace(**hydro)
    except ConfigError as exc:
        raise ConfigError(f"calibrated parameters {str(path)!r}: {exc}") from None
    return {str(k): float(v) for k, v in hydro.items()}
