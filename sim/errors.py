"""The project's exception tree (one place; every package raises these).

``SwimgaitError`` is the root. ``ConfigError`` covers bad user input (commands, names, YAML fields, logs),
``ModelFittingError`` a GP that cannot be fitted, ``SimulationDivergedError`` a physics blow-up.
"""

from __future__ import annotations


class SwimgaitError(Exception):
    """Root of every error swimgait raises on purpose."""


class ConfigError(SwimgaitError, ValueError):
    """Invalid user input: says what was wrong, where, and what is valid."""


class CommandError(ConfigError):
    """A periodic leg command outside its bounds, non-finite, or for an unknown flipper."""


class LogSchemaError(ConfigError):
    """An episode log whose columns or types do not match the documented schema."""


class DataError(ConfigError):
    """Experience data that cannot be learned from (NaN/inf, wrong shapes)."""


class ModelFittingError(SwimgaitError, RuntimeError):
    """A GP (or other model) could not be fitted after every retry."""


class SimulationDivergedError(SwimgaitError, RuntimeError):
    """The physics produced non-finite or runaway values."""
