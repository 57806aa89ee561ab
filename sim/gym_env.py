"""A Gymnasium view of any :class:`~sim.interface.Robot` doing one :class:`~sim.tasks.Task`.

:class:`SwimmerEnv` turns the robot's episodic interface into ``gymnasium.Env``: one ``step`` holds one
command for one control period, the reward is minus the task's saturating loss at the new state
(:meth:`sim.tasks.Task.loss`, angles compared on the unit circle), episodes never terminate and are
truncated after ``horizon`` periods, as in the paper's fixed-length episodes. The rollout is kept, so
:meth:`SwimmerEnv.episode` returns it as an :class:`~sim.interface.Episode` for :mod:`sim.logs`.

Example::

    env = SwimmerEnv(make_source_robot(), "u_turn", horizon=20)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.errors import CommandError, ConfigError, DataError, SimulationDivergedError
from sim.interface import Episode, Robot
from sim.tasks import Task, get_task

__all__ = ["SwimmerEnv"]

_SEED_BOUND = 2**31 - 1


class SwimmerEnv(gym.Env[np.ndarray, np.ndarray]):
    """Gymnasium environment around a robot and a task.

    Observations are the robot's `S` state vectors (float64, unbounded: angles are unwrapped). Actions are
    `F` command vectors within the robot's command bounds, or in ``[-1, 1]`` per entry when
    ``normalize_actions`` is set (mapped affinely onto the bounds).

    Seeding: ``reset(seed=s)`` resets the robot with ``s`` itself, so the episode equals
    ``run_episode(robot, ..., seed=s)``; ``reset()`` without a seed draws the robot's seed from
    ``self.np_random`` (seeded by the last explicit seed, else from fresh entropy), so a seeded env replays.

    Args:
        robot: any :class:`~sim.interface.Robot`; the env owns it from here on (``close`` closes it).
        task: a :class:`~sim.tasks.Task`, or a task number or name for :func:`~sim.tasks.get_task`.
        horizon: control periods per episode (> 0); ``step`` reports ``truncated=True`` on the last one.
        normalize_actions: expose the action space as ``[-1, 1]`` per entry instead of the command bounds.
        clip_actions: clip out-of-bounds actions onto the bounds; by default they raise
            :class:`~sim.errors.CommandError` naming the entry.
        render_mode: only None (no rendering yet).

    Raises:
        ConfigError: bad ``horizon`` or ``render_mode``, unknown task, or a task entry the robot's state
            space lacks.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        robot: Robot,
        task: Task | int | str,
        horizon: int,
        *,
        normalize_actions: bool = False,
        clip_actions: bool = False,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ConfigError(f"SwimmerEnv: render_mode {render_mode!r} is not supported; valid: None")
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon <= 0:
            raise ConfigError(
                f"SwimmerEnv: horizon must be a positive int (control periods), got {horizon!r}"
            )
        self.robot = robot
        self.task = get_task(task)
        self.horizon = int(horizon)
        self.normalize_actions = bool(normalize_actions)
        self.clip_actions = bool(clip_actions)
        self.render_mode = None
        self.state_space = robot.state_space
        self.command_space = robot.command_space
        # Raise now (ConfigError naming the entries) if the task does not fit the robot.
        self.task.loss_weights(self.state_space)

        s_dim, f_dim = self.state_space.dim, self.command_space.dim
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(s_dim,), dtype=np.float64)
        if self.normalize_actions:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(f_dim,), dtype=np.float64)
        else:
            self.action_space = spaces.Box(
                self.command_space.low.copy(), self.command_space.high.copy(), dtype=np.float64
            )
        self._t = 0
        self._running = False
        self._closed = False
        self._robot_seed: int | None = None
        self._states: list[np.ndarray] = []
        self._commands: list[np.ndarray] = []
        self._sensors: list[dict[str, float]] = []

    # ------------------------------------------------------------------------------------------ gym API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: reset seed (see the class docstring); None continues the env's own random stream.
            options: must be None or empty (no options yet).

        Returns:
            ``(obs, info)``: the `S` initial state and ``{"t": 0, "time": 0.0, "loss", "robot_seed",
            "sensors"}``.

        Raises:
            ConfigError: unknown ``options`` keys.
        """
        if options:
            raise ConfigError(f"SwimmerEnv.reset: unknown options {sorted(options)}; none are supported")
        super().reset(seed=seed)
        robot_seed = int(seed) if seed is not None else int(self.np_random.integers(0, _SEED_BOUND))
        x = self._checked_state(self.robot.reset(robot_seed), 0)
        sensors = dict(self.robot.sensors())
        self._robot_seed = robot_seed
        self._t = 0
        self._running = True
        self._states = [x]
        self._commands = []
        self._sensors = [sensors]
        return x.copy(), self._info(x, sensors, extra={"robot_seed": robot_seed})

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Hold one command for one control period.

        Args:
            action: an `F` action in ``action_space``.

        Returns:
            ``(obs, reward, terminated, truncated, info)``: the `S` state at the end of the period,
            ``-loss`` (in [-1, 0]), always ``False``, ``True`` after ``horizon`` periods, and ``{"t",
            "time" (seconds), "loss", "command" (the `F` command applied, robot units), "sensors"}``.

        Raises:
            gymnasium.error.ResetNeeded: before ``reset`` or after truncation.
            CommandError: a malformed, non-finite or (unless ``clip_actions``) out-of-bounds action.
            SimulationDivergedError: the robot returned a non-finite state.
            DataError: the robot returned a state of the wrong shape.
        """
        if not self._running:
            raise gym.error.ResetNeeded(
                "SwimmerEnv.step called before reset() or after the episode was truncated "
                f"(horizon {self.horizon}); call reset() first"
            )
        command = self._to_command(action)
        x = self._checked_state(self.robot.step(command), self._t + 1)
        sensors = dict(self.robot.sensors())
        self._t += 1
        self._states.append(x)
        self._commands.append(command)
        self._sensors.append(sensors)
        truncated = self._t >= self.horizon
        if truncated:
            self._running = False
        info = self._info(x, sensors, extra={"command": command.copy()})
        return x.copy(), -info["loss"], False, truncated, info

    def close(self) -> None:
        """Close the robot (once; closing again does nothing)."""
        if not self._closed:
            self._closed = True
            self.robot.close()

    # ------------------------------------------------------------------------------------------ extras

    def loss(self, state: np.ndarray) -> float:
        """The task's saturating point loss at one `S` state, in [0, 1]."""
        return float(self.task.loss(state, self.state_space))

    def episode(self) -> Episode:
        """The current (or last) rollout as an :class:`~sim.interface.Episode`, ready for sim.logs.

        Its metadata is ``robot.metadata()`` plus ``seed`` (the robot's reset seed), ``horizon``,
        ``task`` (name), ``state_names`` and ``command_names``.

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset``.
        """
        if not self._states:
            raise gym.error.ResetNeeded("SwimmerEnv.episode: no rollout yet; call reset() first")
        f_dim = self.command_space.dim
        commands = np.stack(self._commands) if self._commands else np.zeros((0, f_dim))
        metadata = {
            **self.robot.metadata(),
            "seed": self._robot_seed,
            "horizon": self.horizon,
            "task": self.task.name,
            "state_names": self.state_space.names,
            "command_names": self.command_space.names,
        }
        return Episode(np.stack(self._states), commands, metadata, [dict(s) for s in self._sensors])

    # ------------------------------------------------------------------------------------------ helpers

    def _to_command(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        space = self.command_space
        if a.shape != (space.dim,):
            raise CommandError(
                f"action has shape {a.shape}; expected ({space.dim},) with entries {space.names}"
            )
        bad = [name for name, v in zip(space.names, a, strict=True) if not np.isfinite(v)]
        if bad:
            raise CommandError(f"action entries {bad} are not finite: {a}")
        if self.normalize_actions:
            if self.clip_actions:
                a = np.clip(a, -1.0, 1.0)
            out = [n for n, v in zip(space.names, a, strict=True) if abs(v) > 1.0 + 1e-9]
            if out:
                raise CommandError(
                    f"normalized action entries {out} are outside [-1, 1]: {a}; "
                    "pass clip_actions=True to clip"
                )
            a = space.low + 0.5 * (np.clip(a, -1.0, 1.0) + 1.0) * (space.high - space.low)
        elif self.clip_actions:
            a = np.clip(a, space.low, space.high)
        return space.validate(a)

    def _checked_state(self, state: Any, t: int) -> np.ndarray:
        x = np.array(state, dtype=np.float64)
        if x.shape != (self.state_space.dim,):
            raise DataError(
                f"robot {self.robot.name!r} returned a state of shape {x.shape} at step {t}; expected "
                f"({self.state_space.dim},) with entries {self.state_space.names}"
            )
        bad = [n for n, v in zip(self.state_space.names, x, strict=True) if not np.isfinite(v)]
        if bad:
            raise SimulationDivergedError(
                f"robot {self.robot.name!r} returned non-finite state entries {bad} at step {t}: {x}"
            )
        return x

    def _info(self, x: np.ndarray, sensors: dict[str, float], extra: dict[str, Any]) -> dict[str, Any]:
        return {
            "t": self._t,
            "time": self._t * float(self.robot.control_period),
            "loss": self.loss(x),
            "sensors": sensors,
            **extra,
        }
