"""The robot interface: what every robot (simulated, perturbed target, or physical) offers a learner.

Everything downstream (episode logs, the PILCO learner, the study engine) talks to a robot only through
:class:`Robot`. A robot is episodic and runs at a fixed control period: ``reset(seed)`` starts an episode
and returns the first state, ``step(command)`` holds ``command`` for one control period and returns the
state at the end of it. An episode of ``T`` periods is ``reset`` followed by ``T`` calls to ``step``.

Vectors are plain float64 numpy arrays:

- a *state* is a ``S`` vector laid out by :class:`StateSpace` (names, units, which entries are angles);
- a *command* is a ``F`` vector laid out by :class:`CommandSpace` (names, lower and upper bounds).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np

from sim.errors import CommandError, DataError


@dataclass(frozen=True)
class StateSpace:
    """Layout of a robot's state vector.

    Args:
        names: one name per entry, e.g. ``("roll_rate", ..., "yaw", "depth")``.
        units: one unit string per entry (``"rad"``, ``"rad/s"``, ``"m"``).
        angle_indices: entries that are angles in radians (unwrapped: continuous over an episode). A
            learner feeds these to its models as ``sin``/``cos``.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    angle_indices: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if len(self.names) != len(self.units):
            raise ValueError(f"StateSpace: {len(self.names)} names but {len(self.units)} units")
        bad = [i for i in self.angle_indices if not 0 <= i < len(self.names)]
        if bad:
            raise ValueError(f"StateSpace: angle indices {bad} outside 0..{len(self.names) - 1}")

    @property
    def dim(self) -> int:
        """Number of state entries ``S``."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of the entry called ``name``; raises naming the valid names."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown state entry {name!r}; valid: {', '.join(self.names)}") from None


CommandDraw = Literal["uniform", "binary", "grouped_binary"]
"""How random commands can be drawn (:meth:`CommandSpace.sample`), as a type."""

COMMAND_DISTRIBUTIONS: tuple[str, ...] = get_args(CommandDraw)
"""How random commands can be drawn (:meth:`CommandSpace.sample`)."""


def _check_distribution(distribution: str) -> None:
    if distribution not in COMMAND_DISTRIBUTIONS:
        raise ValueError(
            f"unknown command distribution {distribution!r}; valid: {', '.join(COMMAND_DISTRIBUTIONS)}"
        )


@dataclass(frozen=True)
class CommandSpace:
    """Layout and bounds of a robot's command vector.

    Args:
        names: one name per entry, e.g. ``("back_left.amplitude", "back_left.frequency", ...)``.
        low: `F` lower bounds.
        high: `F` upper bounds (``high > low`` everywhere).
        binary_groups: groups of entry names that act only together, so that a ``"grouped_binary"`` draw
            (:meth:`sample`) puts a group's entries at the same side of their bounds at once (a flipper
            pushes only with its amplitude *and* its frequency up). The robot declares them; an entry in
            no group is drawn on its own. Default: none.
    """

    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    binary_groups: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if not (len(self.names) == low.size == high.size):
            raise ValueError(f"CommandSpace: {len(self.names)} names, {low.size} lows, {high.size} highs")
        if np.any(high <= low):
            raise ValueError("CommandSpace: every upper bound must exceed its lower bound")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        groups = tuple(tuple(str(n) for n in g) for g in self.binary_groups)
        for g in groups:
            unknown = [n for n in g if n not in self.names]
            if unknown:
                raise ValueError(
                    f"CommandSpace: binary group {list(g)} names unknown entries {unknown}; "
                    f"valid: {', '.join(self.names)}"
                )
        grouped = [n for g in groups for n in g]
        twice = sorted({n for n in grouped if grouped.count(n) > 1})
        if twice:
            raise ValueError(f"CommandSpace: entries {twice} are listed twice in binary_groups")
        object.__setattr__(self, "binary_groups", groups)

    def _coin_of_entry(self) -> np.ndarray:
        """`F` ints: which coin of a grouped binary draw sets each entry (groups first, then the others in
        entry order)."""
        coin = np.full(self.dim, -1)
        for k, g in enumerate(self.binary_groups):
            coin[[self.names.index(n) for n in g]] = k
        loose = np.flatnonzero(coin < 0)
        coin[loose] = len(self.binary_groups) + np.arange(loose.size)
        return coin

    @property
    def dim(self) -> int:
        """Number of command entries ``F``."""
        return len(self.names)

    def sample(self, rng: np.random.Generator, distribution: str = "uniform") -> np.ndarray:
        """A random command, shape `F`.

        Args:
            rng: the generator drawn from.
            distribution: ``"uniform"``: uniformly within the bounds (the paper's random commands);
                ``"binary"``: each entry at its lower or its upper bound with probability 1/2 (a random binary
                excitation, as system identification uses: the commands that drive the largest responses
                are at the bounds, and a uniform draw seldom has several entries there at once);
                ``"grouped_binary"``: binary, with one draw per group of :attr:`binary_groups` (its entries
                all at their lower or all at their upper bounds) and one per entry in no group.
        """
        _check_distribution(distribution)
        if distribution == "binary":
            return np.where(rng.random(self.dim) < 0.5, self.low, self.high)
        if distribution == "grouped_binary":
            coin = self._coin_of_entry()
            return np.where(rng.random(int(coin.max()) + 1)[coin] < 0.5, self.low, self.high)
        return rng.uniform(self.low, self.high)

    def validate(self, command: Any) -> np.ndarray:
        """Return ``command`` as a float64 `F` vector, or raise :class:`CommandError` naming the entry."""
        u = np.asarray(command, dtype=np.float64)
        if u.shape != (self.dim,):
            raise CommandError(
                f"command has shape {u.shape}; expected ({self.dim},) with entries {self.names}"
            )
        for i, name in enumerate(self.names):
            if not np.isfinite(u[i]):
                raise CommandError(f"command entry {name!r} is {u[i]}; it must be finite")
            if u[i] < self.low[i] - 1e-9 or u[i] > self.high[i] + 1e-9:
                raise CommandError(
                    f"command entry {name!r} = {u[i]:.6g} is outside its bounds "
                    f"[{self.low[i]:.6g}, {self.high[i]:.6g}]"
                )
        return np.clip(u, self.low, self.high)

    def without(self, names: Sequence[str]) -> CommandSpace:
        """This space less the entries ``names`` (what a learner commands when those are held fixed:
        :class:`HeldCommands`). A binary group keeps its other entries; a group left empty goes.

        Raises:
            CommandError: a name is not an entry (the error lists the valid ones), or every entry is named.
        """
        unknown = [n for n in names if n not in self.names]
        if unknown:
            raise CommandError(f"unknown command entries {unknown}; valid: {', '.join(self.names)}")
        keep = [i for i, n in enumerate(self.names) if n not in names]
        if not keep:
            raise CommandError(
                f"every command entry is held ({', '.join(self.names)}): nothing left to command"
            )
        kept = (tuple(n for n in grp if n not in names) for grp in self.binary_groups)
        groups = tuple(g for g in kept if g)
        return CommandSpace(tuple(self.names[i] for i in keep), self.low[keep], self.high[keep], groups)

    def held_values(self, held: dict[str, float]) -> np.ndarray:
        """An `F` command with ``held``'s values in their entries (the lower bounds elsewhere).

        Raises:
            CommandError: a name is not an entry (the error lists the valid ones), or a value is not finite
                or outside its entry's bounds (the error names both).
        """
        unknown = [n for n in held if n not in self.names]
        if unknown:
            raise CommandError(f"unknown command entries {unknown}; valid: {', '.join(self.names)}")
        values = self.low.copy()
        for name, value in held.items():
            i, v = self.names.index(name), float(value)
            if not np.isfinite(v) or not self.low[i] - 1e-12 <= v <= self.high[i] + 1e-12:
                raise CommandError(
                    f"{name} = {v:g} is outside its bounds [{self.low[i]:.6g}, {self.high[i]:.6g}]"
                )
            values[i] = v
        return values


class Robot(abc.ABC):
    """An episodic robot driven by one command per control period.

    Subclasses set :attr:`state_space`, :attr:`command_space`, :attr:`control_period` (seconds) and
    :attr:`name`, and implement :meth:`reset` and :meth:`step`. :meth:`sensors` may return richer readings
    (for logs) than the learner's state vector.
    """

    state_space: StateSpace
    command_space: CommandSpace
    control_period: float
    name: str = "robot"

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; ``seed`` fixes its randomness (initial state, noise). Returns the `S` state."""

    @abc.abstractmethod
    def step(self, command: np.ndarray) -> np.ndarray:
        """Hold the `F` ``command`` for one control period; return the `S` state at its end."""

    def sensors(self) -> dict[str, float]:
        """Latest raw sensor readings (name → value) for logs; by default none beyond the state."""
        return {}

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean `S` and covariance `S x S` of the state ``reset`` returns, if the robot knows them.

        None (the default, e.g. a physical robot) lets a learner estimate them from its episodes.
        """
        return None

    def metadata(self) -> dict[str, Any]:
        """Facts about this robot recorded in episode logs (name, profile, parameters)."""
        return {"robot": self.name, "control_period": self.control_period}

    def safe_command(self) -> np.ndarray:
        """The `F` command that brings the robot to a safe standstill (flippers still). Default: zero in
        every entry, clipped into the command bounds; a robot whose zero command moves overrides it."""
        cs = self.command_space
        return np.clip(np.zeros(cs.dim), cs.low, cs.high)

    def stop(self) -> None:
        """Bring the robot to a safe standstill now: a server calls it when a learner goes silent or a step
        overruns its deadline. Default: one control period of :meth:`safe_command`. A physical robot's
        driver overrides it to act at once (stop the flippers without waiting for a period)."""
        self.step(self.safe_command())

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (renderers, connections). Default: nothing."""


class HeldCommands(Robot):
    """A robot with some command entries held at fixed values; the learner commands the others.

    Its :attr:`command_space` is ``robot.command_space.without(held)``; :meth:`step` fills the held values
    in and steps ``robot``. Everything else (state, reset, sensors, stop) is ``robot``'s, and attributes it
    does not define are looked up on ``robot`` (a simulator's extras: rendering, snapshots). Episode
    metadata records each held value as ``held.<entry>`` (``meta.held.<entry>`` in a log), so that a replay
    of the log can rebuild the full commands (``sim.replay``).

    Args:
        robot: the robot driven.
        held: command entry name → value in that entry's units, within its bounds.

    Raises:
        CommandError: an unknown entry (the error lists the valid ones), a value that is not finite or is
            outside its bounds, or every entry held.
    """

    def __init__(self, robot: Robot, held: dict[str, float]) -> None:
        full = robot.command_space
        self.command_space = full.without(list(held))
        values = full.held_values(held)
        self.robot = robot
        self.held = {n: float(values[full.names.index(n)]) for n in full.names if n in held}
        self._values = values
        self._free = np.array([i for i, n in enumerate(full.names) if n not in held])
        self.state_space = robot.state_space
        self.control_period = robot.control_period
        self.name = robot.name

    def full_command(self, command: Any) -> np.ndarray:
        """The robot's full command for this space's `F` ``command`` (validated), the held values filled
        in."""
        u = self._values.copy()
        u[self._free] = self.command_space.validate(command)
        return u

    def reset(self, seed: int | None = None, **kwargs: Any) -> np.ndarray:
        return self.robot.reset(seed, **kwargs)

    def step(self, command: np.ndarray) -> np.ndarray:
        return self.robot.step(self.full_command(command))

    def sensors(self) -> dict[str, float]:
        return self.robot.sensors()

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self.robot.initial_state_distribution()

    def metadata(self) -> dict[str, Any]:
        return {**self.robot.metadata(), **{f"held.{n}": v for n, v in self.held.items()}}

    def safe_command(self) -> np.ndarray:
        return np.clip(self.robot.safe_command()[self._free], self.command_space.low, self.command_space.high)

    def stop(self) -> None:
        self.robot.stop()

    def close(self) -> None:
        self.robot.close()

    def __getattr__(self, name: str) -> Any:
        if name == "robot" or name.startswith("__"):  # not yet set (unpickling) or a protocol lookup
            raise AttributeError(name)
        return getattr(self.robot, name)


@dataclass
class Episode:
    """One episode of experience.

    Args:
        states: `(T + 1) x S` states, ``states[0]`` from ``reset``.
        commands: `T x F` commands, ``commands[t]`` held from state ``t`` to state ``t + 1``.
        metadata: free-form facts (robot, task, seed, policy kind, iteration).
        sensors: optional per-period raw sensor readings, ``T + 1`` dicts.
    """

    states: np.ndarray
    commands: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    sensors: list[dict[str, float]] | None = None

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, dtype=np.float64)
        self.commands = np.asarray(self.commands, dtype=np.float64)
        if self.states.ndim != 2 or self.commands.ndim != 2 or len(self.states) != len(self.commands) + 1:
            raise DataError(
                f"episode needs states (T+1, S) and commands (T, F); got {self.states.shape} and "
                f"{self.commands.shape}"
            )

    @property
    def length(self) -> int:
        """Number of control periods ``T``."""
        return len(self.commands)

    def check_finite(self, episode_index: int | None = None) -> None:
        """Raise :class:`DataError` naming the episode, step and entry of the first NaN/inf."""
        where = f"episode {episode_index}" if episode_index is not None else "episode"
        for arr, what in ((self.states, "state"), (self.commands, "command")):
            bad = np.argwhere(~np.isfinite(arr))
            if bad.size:
                step, col = bad[0]
                raise DataError(f"{where}, step {step}: {what} entry {col} is {arr[step, col]}")


Policy = Callable[[np.ndarray, int], np.ndarray]
"""A closed-loop controller: ``policy(state, t) -> command`` (`S` → `F`)."""


def run_episode(
    robot: Robot,
    policy: Policy,
    horizon: int,
    *,
    seed: int | None = None,
    metadata: dict[str, Any] | None = None,
    record_sensors: bool = True,
) -> Episode:
    """Run ``policy`` on ``robot`` for ``horizon`` control periods and return the :class:`Episode`.

    Args:
        robot: any :class:`Robot`.
        policy: ``policy(state, t) -> command``; its command is validated against the robot's bounds.
        horizon: number of control periods ``T`` (> 0).
        seed: passed to ``robot.reset``.
        metadata: extra facts stored with the episode.
        record_sensors: keep ``robot.sensors()`` after every period.
    """
    if horizon <= 0:
        raise ValueError(f"horizon must be a positive number of control periods, got {horizon}")
    x = robot.reset(seed)
    states = [x]
    commands = []
    sensors = [robot.sensors()] if record_sensors else None
    for t in range(horizon):
        u = robot.command_space.validate(policy(x, t))
        x = robot.step(u)
        states.append(x)
        commands.append(u)
        if sensors is not None:
            sensors.append(robot.sensors())
    meta = {**robot.metadata(), "seed": seed, "horizon": horizon, **(metadata or {})}
    return Episode(np.stack(states), np.stack(commands), meta, sensors)


def random_policy(
    command_space: CommandSpace, rng: np.random.Generator, hold: int = 1, distribution: str = "uniform"
) -> Policy:
    """The paper's bootstrap controller: a fresh random command every ``hold`` periods.

    Args:
        command_space: where the commands are drawn (within its bounds).
        rng: the generator drawn from (one command per ``hold`` periods, at ``t = 0, hold, 2 hold, ...``).
        hold: control periods each random command is held for (>= 1). 1 is the paper's (and pilcoV0.9's)
            white-noise exploration; longer holds explore the sustained manoeuvres that a command must be
            kept up for (a full roll, a turn), which commands changing every period average out.
        distribution: how each command is drawn (:meth:`CommandSpace.sample`): ``"uniform"`` (the
            paper's), ``"binary"`` (every entry at one of its bounds) or ``"grouped_binary"`` (binary, the
            robot's :attr:`CommandSpace.binary_groups` together).

    Raises:
        ValueError: if ``hold`` is not a positive int or ``distribution`` is unknown.
    """
    if isinstance(hold, bool) or not isinstance(hold, int | np.integer) or hold < 1:
        raise ValueError(f"hold must be a positive int (control periods), got {hold!r}")
    _check_distribution(distribution)
    if hold == 1:
        return lambda state, t: command_space.sample(rng, distribution)
    held: list[np.ndarray] = []

    def policy(state: np.ndarray, t: int) -> np.ndarray:
        if t % hold == 0 or not held:
            held[:] = [command_space.sample(rng, distribution)]
        return held[0]

    return policy


def as_episodes(episodes: Sequence[Episode]) -> list[Episode]:
    """Validate a list of episodes (finite, consistent dimensions); raises naming episode and step."""
    out = list(episodes)
    if not out:
        return out
    s_dim, f_dim = out[0].states.shape[1], out[0].commands.shape[1]
    for i, ep in enumerate(out):
        if ep.states.shape[1] != s_dim or ep.commands.shape[1] != f_dim:
            raise DataError(
                f"episode {i} has state dim {ep.states.shape[1]} and command dim {ep.commands.shape[1]}; "
                f"episode 0 has {s_dim} and {f_dim}"
            )
        ep.check_finite(i)
    return out
