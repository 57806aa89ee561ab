"""The simulated Aqua-like swimmer: robot model, hydrodynamics, PLC control, sensors, tasks and logs.

The robot interface (:class:`Robot`, :class:`Episode`) is importable without MuJoCo; the simulator
modules import it lazily.
"""

from sim.errors import (
    CommandError,
    ConfigError,
    DataError,
    LogSchemaError,
    ModelFittingError,
    SimulationDivergedError,
    SwimgaitError,
)
from sim.interface import CommandSpace, Episode, HeldCommands, Robot, StateSpace, random_policy, run_episode

__all__ = [
    "CommandError",
    "CommandSpace",
    "ConfigError",
    "DataError",
    "Episode",
    "HeldCommands",
    "LogSchemaError",
    "ModelFittingError",
    "Robot",
    "SimulationDivergedError",
    "StateSpace",
    "SwimgaitError",
    "random_policy",
    "run_episode",
]
