"""The paper's seven fixed-depth swimming tasks (Meger et al., ICRA 2015, Sec. IV-A) as declarative data.

A :class:`Task` names target values and loss weights for entries of the swimmer's learner state
(``sim.sensors.swimmer_state_space``: ``roll_rate, pitch_rate, yaw_rate`` in radians per second, body frame;
``roll, pitch, yaw`` in radians, unwrapped over the episode, yaw zero at reset; ``depth`` in metres,
positive down). A learner turns a task into a PILCO saturating loss (pilcoV0.9 ``lossSat``)

    ``L(x) = 1 - exp(-1/2 * d(x)^T W d(x) / width^2)``,  ``W = diag(loss_weights)``,

where ``d = x - loss_target`` for ordinary entries and, for angle entries, the *chord* between the two
angles on the unit circle, ``|(sin x, cos x) - (sin z, cos z)| = 2 |sin((x - z) / 2)|``. This is what
PILCO computes when it feeds an angle to the loss as ``(sin, cos)`` with the angle's weight on both
coordinates. So an angle target of ``pi`` is met equally by ``+pi`` and ``-pi`` (a U-turn either way), and
for small errors the chord is the angle error in radians.

Weights are the diagonal of ``W`` and carry units of 1/unit²: 1/rad² on angles (applied to the squared
chord, which is rad² for small errors), 1/(rad/s)² on rates, 1/m² on depth. ``width`` is dimensionless.

Targets and weights (our choices; the paper gives the manoeuvres, not numbers):

=====  ======================  =====  ====================================  ========================  =======
 no.   name                    kind   target                                weights                   episode
=====  ======================  =====  ====================================  ========================  =======
 1     ``u_turn``              angle  yaw pi, roll 0, pitch 0               angles 1                  20 s
 2     ``knife_edge``          angle  roll pi/2, pitch 0, yaw 0             angles 1                  20 s
 3     ``belly_up``            angle  roll pi, pitch 0, yaw 0               angles 1                  20 s
 4     ``fast_corkscrew``      rate   roll_rate +0.5 rad/s, pitch 0, yaw 0  roll_rate 8.0, angles 1   20 s
 5     ``slow_corkscrew``      rate   roll_rate -0.2 rad/s, pitch 0, yaw 0  roll_rate 50.0, angles 1  20 s
 6     ``u_turn_knife_edge``   angle  yaw pi, roll pi/2, pitch 0            angles 1                  20 s
 7     ``u_turn_belly_up``     angle  yaw pi, roll pi, pitch 0              angles 1                  30 s
=====  ======================  =====  ====================================  ========================  =======

The episode column is :attr:`Task.episode_length` at the paper's 1 Hz commands. Task 7 needs longer: its
target attitude (yaw pi and roll pi) is half a turn about the pitch axis, and with two back flippers the
swimmer gets there either by 2 pi rad of roll-then-yaw path at 0.4-0.6 rad/s or by half a loop in pitch
against the righting moment, which stalls near vertical. Either takes 12-15 s, so in a 20 s episode the
saturating loss cannot halve (the best found, an open-loop search over the 20 commands, reaches 0.62 of the
zero-command loss; ``docs/swimmer-v2.md``); in 30 s a hand-written controller reaches 0.46.

Every task also holds the start depth (``depth`` target :data:`START_DEPTH`, weight 0.1 per m², a weak
term: a 1 m depth error costs as much as a 0.32 rad angle error).

Sign of roll (body frame x forward, y left, z up, right-handed): a positive ``roll_rate`` is a rotation
about +x by the right-hand rule, which carries the left side (+y) up and the right side (-y) down. Seen
**from behind the robot, looking forward** (along +x), that rotation is **clockwise**. So task 4
(clockwise, fast) has a positive ``roll_rate`` target and task 5 (anti-clockwise, slow) a negative one.

A rate target's weight is ``2 / rate²``: a robot that does not roll at all scores the same quadratic form
(2) as a robot that misses an angle target by 90° (chord² = 2), so rate and angle tasks start from
comparable losses. The roll *angle* carries no weight in the rate tasks (it grows without bound).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from sim.errors import ConfigError
from sim.interface import StateSpace

__all__ = [
    "ANGLE_TOLERANCE",
    "ANGLE_WEIGHT",
    "DEPTH_WEIGHT",
    "FAST_ROLL_RATE",
    "HOLD_PERIODS",
    "RATE_TOLERANCE",
    "SLOW_ROLL_RATE",
    "START_DEPTH",
    "TASKS",
    "Task",
    "get_task",
    "loss_widths",
]

START_DEPTH = 2.0
"""Depth at which every episode starts and which every task holds, metres below the surface (positive
down). The simulator places the robot here at reset."""

ANGLE_TOLERANCE = math.radians(20.0)
"""Success of an angle task: every targeted angle within this of its target (radians, 20 degrees)..."""

HOLD_PERIODS = 3
"""... at each of the last this many control periods' end states and the one before them (3 s at 1 Hz)."""

RATE_TOLERANCE = 0.3
"""Success of a rate task: the rate's mean over the second half of the episode within this fraction of
the target rate."""

ANGLE_WEIGHT = 1.0
"""Loss weight on each targeted angle (roll, pitch, yaw), 1/rad² (applied to the squared chord)."""

DEPTH_WEIGHT = 0.1
"""Loss weight on the depth error, 1/m²: weak next to the angles."""

FAST_ROLL_RATE = 0.5
"""Task 4 roll-rate target, radians per second (positive = clockwise seen from behind); about 12.6 s per
turn."""

SLOW_ROLL_RATE = -0.2
"""Task 5 roll-rate target, radians per second (negative = anti-clockwise seen from behind); about 31 s
per turn."""

_KINDS = ("angle", "rate")


@dataclass(frozen=True)
class Task:
    """One swimming task: target values and diagonal loss weights for named state entries.

    Args:
        number: the paper's task number (1..7 for the built-in tasks).
        name: a lower-case slug (``"u_turn"``); :func:`get_task` looks tasks up by it.
        description: the manoeuvre in words.
        kind: ``"angle"`` (hold static attitude targets) or ``"rate"`` (hold an angular-rate target).
        target: state name → target value, in the entry's units (radians, radians per second, metres).
            Angle targets are compared on the unit circle (see the module docstring).
        weights: state name → diagonal loss weight, 1/unit² (1/rad², 1/(rad/s)², 1/m²). Must name exactly
            the entries of ``target``; every weight is finite and non-negative, at least one positive.
        width: the saturating loss width (pilcoV0.9 ``cost.width``), dimensionless, > 0: the quadratic form
            is divided by ``width²``. A sequence of widths (stored as a tuple) makes the loss the mean of one
            saturating loss per width (pilcoV0.9's scale mixture).
        episode_length: the control periods (1 s each at the paper's 1 Hz) an episode of this task needs:
            long enough for the manoeuvre and some time holding it, so that a loss that halves means the
            task was done (see :data:`TASKS`). Benches and the reachability test use it; a study's
            ``robot.episode_length`` may differ.

    Raises:
        ConfigError: if any field is out of range, with the task, the field and what is valid.
    """

    number: int
    name: str
    description: str
    kind: Literal["angle", "rate"]
    target: Mapping[str, float] = field(hash=False)
    weights: Mapping[str, float] = field(hash=False)
    width: float | tuple[float, ...] = 1.0
    episode_length: int = 20

    def __post_init__(self) -> None:
        where = f"task {self.number!r} ({self.name!r})"
        if isinstance(self.number, bool) or not isinstance(self.number, int) or self.number < 1:
            raise ConfigError(f"{where}: number must be a positive int, got {self.number!r}")
        if not isinstance(self.name, str) or not self.name or self.name != _normalise_name(self.name):
            raise ConfigError(
                f"{where}: name must be a non-empty lower-case slug with underscores (like 'u_turn'), "
                f"got {self.name!r}"
            )
        if self.kind not in _KINDS:
            raise ConfigError(f"{where}: kind must be one of {_KINDS}, got {self.kind!r}")
        target = _float_mapping(self.target, where, "target")
        weights = _float_mapping(self.weights, where, "weights")
        if set(target) != set(weights):
            raise ConfigError(
                f"{where}: target and weights must name the same state entries; only in target: "
                f"{sorted(set(target) - set(weights))}, only in weights: {sorted(set(weights) - set(target))}"
            )
        negative = {k: v for k, v in weights.items() if v < 0}
        if negative:
            raise ConfigError(f"{where}: weights must be >= 0 (1/unit²), got {negative}")
        if not any(v > 0 for v in weights.values()):
            raise ConfigError(f"{where}: at least one weight must be positive, got {weights}")
        widths = loss_widths(self.width)
        if widths is None:
            raise ConfigError(
                f"{where}: width must be a finite number > 0 or a non-empty list of them, got {self.width!r}"
            )
        width = widths[0] if np.ndim(self.width) == 0 else widths
        length = self.episode_length
        if isinstance(length, bool) or not isinstance(length, int | np.integer) or length < 1:
            raise ConfigError(
                f"{where}: episode_length must be a positive int (control periods), got {length!r}"
            )
        object.__setattr__(self, "episode_length", int(length))
        object.__setattr__(self, "target", MappingProxyType(target))
        object.__setattr__(self, "weights", MappingProxyType(weights))
        object.__setattr__(self, "width", width)

    def __reduce__(self) -> tuple[Any, ...]:
        # MappingProxyType cannot be pickled; rebuild from plain dicts (multiprocessing, ray, deepcopy).
        return (
            type(self),
            (self.number, self.name, self.description, self.kind, dict(self.target), dict(self.weights),
             self.width, self.episode_length),
        )

    @property
    def widths(self) -> tuple[float, ...]:
        """The loss widths as a tuple (one entry unless ``width`` is a scale mixture)."""
        return self.width if isinstance(self.width, tuple) else (self.width,)

    @property
    def state_names(self) -> tuple[str, ...]:
        """The state entries this task targets, in definition order."""
        return tuple(self.target)

    def loss_target(self, state_space: StateSpace | Sequence[str]) -> np.ndarray:
        """Target state laid out like ``state_space``.

        Args:
            state_space: a :class:`~sim.interface.StateSpace` or its sequence of entry names.

        Returns:
            An `S` float64 vector: the target value at every targeted entry, 0 elsewhere (those entries
            carry zero weight).

        Raises:
            ConfigError: naming the task's state entries that ``state_space`` lacks.
        """
        return self._layout(state_space, self.target)

    def loss_weights(self, state_space: StateSpace | Sequence[str]) -> np.ndarray:
        """Diagonal loss weights laid out like ``state_space``, 1/unit² per entry.

        Args:
            state_space: a :class:`~sim.interface.StateSpace` or its sequence of entry names.

        Returns:
            An `S` float64 vector: the weight at every targeted entry, 0 for entries the task ignores.

        Raises:
            ConfigError: naming the task's state entries that ``state_space`` lacks.
        """
        return self._layout(state_space, self.weights)

    def loss(self, state: np.ndarray, state_space: StateSpace) -> np.ndarray:
        """Saturating loss at point states (no state uncertainty), in [0, 1] (1 only by rounding).

        ``1 - exp(-1/2 * d^T W d / width^2)`` with ``d`` the difference to :meth:`loss_target`, angle
        entries (``state_space.angle_indices``) measured as the signed chord ``2 sin((x - z) / 2)``.

        Args:
            state: a `... x S` array of states laid out by ``state_space``.
            state_space: the layout; its ``angle_indices`` decide which entries are angles.

        Returns:
            A `...` float64 array of losses (a 0-d array for one state).

        Raises:
            ConfigError: if ``state``'s last dimension is not ``S`` or the space lacks a task entry.
        """
        x = np.asarray(state, dtype=np.float64)
        if x.ndim == 0 or x.shape[-1] != state_space.dim:
            raise ConfigError(
                f"task {self.name!r}: state has shape {x.shape}; expected (..., {state_space.dim}) with "
                f"entries {state_space.names}"
            )
        d = x - self.loss_target(state_space)
        angles = list(state_space.angle_indices)
        if angles:
            d[..., angles] = 2.0 * np.sin(0.5 * d[..., angles])
        quad = np.sum(self.loss_weights(state_space) * d * d, axis=-1)
        terms = [1.0 - np.exp(-0.5 * quad / w**2) for w in self.widths]
        return terms[0] if len(terms) == 1 else np.asarray(sum(terms) / len(terms))

    def success(self, states: np.ndarray, state_space: StateSpace) -> bool:
        """Whether an episode's states (`(T + 1) x S`, the reset state first) did the task:
        :meth:`success_margins` all within their tolerance (see :data:`ANGLE_TOLERANCE`,
        :data:`HOLD_PERIODS`, :data:`RATE_TOLERANCE`)."""
        return all(m <= 1.0 for m in self.success_margins(states, state_space).values())

    def success_margins(self, states: np.ndarray, state_space: StateSpace) -> dict[str, float]:
        """How far an episode was from doing the task, per criterion, as a fraction of its tolerance
        (``<= 1`` passes).

        An angle task passes when every targeted angle (roll, pitch, yaw) is within
        :data:`ANGLE_TOLERANCE` of its target (on the circle) at each of the last :data:`HOLD_PERIODS` + 1
        states (held over the last 3 s at 1 Hz); a rate task when the mean of its rate entry over the
        second half of the episode is within :data:`RATE_TOLERANCE` of the target rate (relative).

        Args:
            states: `(T + 1) x S`, laid out by ``state_space``.
            state_space: the layout.

        Returns:
            Criterion name (``"roll"``, ``"yaw"``, ``"roll_rate"``, ...) → error / tolerance.
        """
        x = np.asarray(states, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != state_space.dim or x.shape[0] < 2:
            raise ConfigError(
                f"task {self.name!r}: success needs an episode's (T + 1) x {state_space.dim} states, got "
                f"shape {x.shape}"
            )
        out: dict[str, float] = {}
        if self.kind == "rate":
            for name, target in self.target.items():
                if name.endswith("_rate"):
                    half = x[x.shape[0] // 2 :, state_space.index(name)]
                    out[name] = abs(float(half.mean()) - target) / (RATE_TOLERANCE * abs(target))
            return out
        held = x[-(HOLD_PERIODS + 1) :]
        for name in ("roll", "pitch", "yaw"):
            if name in self.target and self.weights.get(name, 0.0) > 0:
                error = np.abs(np.remainder(held[:, state_space.index(name)] - self.target[name] + np.pi,
                                            2 * np.pi) - np.pi)
                out[name] = float(error.max()) / ANGLE_TOLERANCE
        return out

    def _layout(self, state_space: StateSpace | Sequence[str], values: Mapping[str, float]) -> np.ndarray:
        names = tuple(state_space.names if isinstance(state_space, StateSpace) else state_space)
        missing = [n for n in values if n not in names]
        if missing:
            raise ConfigError(
                f"task {self.number} ({self.name!r}) needs state entries {missing} that the state space "
                f"lacks; it has {list(names)}"
            )
        out = np.zeros(len(names), dtype=np.float64)
        for key, value in values.items():
            out[names.index(key)] = value
        return out


def _float_mapping(values: Any, where: str, what: str) -> dict[str, float]:
    if not isinstance(values, Mapping) or not values:
        raise ConfigError(
            f"{where}: {what} must be a non-empty mapping of state name -> number, got {values!r}"
        )
    out: dict[str, float] = {}
    for key, value in values.items():
        if not isinstance(key, str) or not key:
            raise ConfigError(f"{where}: {what} keys must be state names (non-empty str), got {key!r}")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {what}[{key!r}] must be a number, got {value!r}") from None
        if not math.isfinite(number):
            raise ConfigError(f"{where}: {what}[{key!r}] must be finite, got {value!r}")
        out[key] = number
    return out


def loss_widths(width: Any) -> tuple[float, ...] | None:
    """The widths of a saturating loss: one number, or a flat sequence of them (a scale mixture).

    Returns:
        The widths as a non-empty tuple of finite positive floats, or None when ``width`` is neither (the
        caller raises, naming where the width came from).
    """
    try:
        values = np.asarray(width, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if values.ndim > 1 or values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0):
        return None
    return tuple(float(v) for v in values.reshape(-1))


def _normalise_name(name: str) -> str:
    return name.strip().lower().replace("-", "_").replace(" ", "_")


def _hold(**angles: float) -> dict[str, float]:
    """Targets for the three attitude angles (unset ones 0) plus the start depth."""
    out = {"roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    out.update(angles)
    out["depth"] = START_DEPTH
    return out


def _angle_weights(*names: str) -> dict[str, float]:
    return {**{n: ANGLE_WEIGHT for n in names}, "depth": DEPTH_WEIGHT}


def _rate_task(number: int, name: str, description: str, rate: float) -> Task:
    return Task(
        number=number,
        name=name,
        description=description,
        kind="rate",
        target={"roll_rate": rate, "pitch": 0.0, "yaw": 0.0, "depth": START_DEPTH},
        weights={"roll_rate": 2.0 / rate**2, **_angle_weights("pitch", "yaw")},
    )


_ATTITUDE = ("roll", "pitch", "yaw")

TASKS: tuple[Task, ...] = (
    Task(1, "u_turn", "flat 180 degree yaw (U-turn) at fixed depth", "angle",
         _hold(yaw=math.pi), _angle_weights(*_ATTITUDE)),
    Task(2, "knife_edge", "straight-ahead 90 degree roll (knife-edge) at fixed depth", "angle",
         _hold(roll=math.pi / 2), _angle_weights(*_ATTITUDE)),
    Task(3, "belly_up", "straight-ahead 180 degree roll (belly-up) at fixed depth", "angle",
         _hold(roll=math.pi), _angle_weights(*_ATTITUDE)),
    _rate_task(4, "fast_corkscrew",
               "straight-ahead clockwise (seen from behind) rapid roll change (fast corkscrew) at fixed "
               "depth",
               FAST_ROLL_RATE),
    _rate_task(5, "slow_corkscrew",
               "straight-ahead anti-clockwise (seen from behind) slow roll change (slow corkscrew) at fixed "
               "depth", SLOW_ROLL_RATE),
    Task(6, "u_turn_knife_edge", "180 degree yaw and 90 degree roll (knife-edge plus U-turn) at fixed depth",
         "angle", _hold(yaw=math.pi, roll=math.pi / 2), _angle_weights(*_ATTITUDE)),
    Task(7, "u_turn_belly_up", "180 degree yaw and 180 degree roll (belly-up plus U-turn) at fixed depth",
         "angle", _hold(yaw=math.pi, roll=math.pi), _angle_weights(*_ATTITUDE), episode_length=30),
)
"""The paper's seven tasks, in paper order (``TASKS[i].number == i + 1``)."""

_BY_NUMBER = {t.number: t for t in TASKS}
_BY_NAME = {t.name: t for t in TASKS}


def get_task(task: int | str | Task) -> Task:
    """Look up one of the paper's tasks.

    Args:
        task: the task number (``4`` or ``"4"``), its name, case-insensitive, with ``-`` or spaces
            allowed for ``_`` (``"Fast-Corkscrew"``), or a :class:`Task` (returned as is).

    Returns:
        The :class:`Task`.

    Raises:
        ConfigError: for anything else, listing the valid numbers and names.
    """
    if isinstance(task, Task):
        return task
    found: Task | None = None
    if isinstance(task, int) and not isinstance(task, bool):
        found = _BY_NUMBER.get(task)
    elif isinstance(task, str):
        key = _normalise_name(task)
        found = _BY_NUMBER.get(int(key)) if key.isdigit() else _BY_NAME.get(key)
    if found is None:
        valid = ", ".join(f"{t.number} ({t.name})" for t in TASKS)
        raise ConfigError(f"unknown task {task!r}; valid tasks by number or name: {valid}")
    return found
