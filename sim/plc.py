"""Periodic leg commands (PLC, paper eq. 1) and their bounds.

A command for one flipper is ``u = (A, f, phi, b)``: the servo tracks the position target

    theta(t) = A * sin(psi(t) + phi) + b        (radians),    d psi / dt = 2 * pi * f

where ``psi`` is the flipper's oscillator phase. The phase is continuous across commands (it starts at 0
at reset and advances at the commanded frequency), so a held command flaps as one smooth sinusoid, and a
change of frequency does not jump the flipper. A change of amplitude, phase or offset moves the target,
and the servo's reference (:func:`sim.hydro_plugin.servo_reference`: ``HydroParams.servo_speed_limit`` and
an acceleration limit) turns that step into a ramp: no command jumps the flipper. The oscillator phase is
state the next period depends on; the swimmer puts it in the learner's state (``<flipper>_phase``, an
angle, unwrapped: ``sim.sensors.swimmer_state_space``) so that the state stays Markov. A command holds
until the next one, one control period later. Positive angles turn the flipper tip down; ``b``
therefore also sets the direction of the flipper's average thrust (see :mod:`sim.hydro`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.errors import CommandError
from sim.hydro import FLIPPERS
from sim.interface import CommandSpace, StateSpace

PLC_FIELDS: tuple[str, ...] = ("amplitude", "frequency", "phase", "offset")
"""The four fields of a periodic leg command, in vector order."""

AMPLITUDE_MAX = 1.0
"""Largest amplitude A, radians (a flipper sweeps at most +-57 degrees about its offset)."""
FREQUENCY_MAX = 3.5
"""Largest frequency f, Hz (Aqua's default gait period is 0.4 s, i.e. 2.5 Hz)."""
OFFSET_MAX = np.pi / 2
"""Largest |offset| b, radians: from pointing straight up to straight down."""

PLC_LOW = np.array([0.0, 0.0, -np.pi, -OFFSET_MAX])
"""Lower bounds of (A rad, f Hz, phi rad, b rad)."""
PLC_HIGH = np.array([AMPLITUDE_MAX, FREQUENCY_MAX, np.pi, OFFSET_MAX])
"""Upper bounds of (A rad, f Hz, phi rad, b rad)."""


@dataclass(frozen=True)
class PeriodicLegCommand:
    """One flipper's periodic command.

    Args:
        amplitude: ``A``, radians, in ``[0, AMPLITUDE_MAX]``.
        frequency: ``f``, Hz, in ``[0, FREQUENCY_MAX]``.
        phase: ``phi``, radians, in ``[-pi, pi]``.
        offset: ``b``, radians, in ``[-OFFSET_MAX, OFFSET_MAX]``.
    """

    amplitude: float
    frequency: float
    phase: float = 0.0
    offset: float = 0.0

    def as_array(self) -> np.ndarray:
        """``(A, f, phi, b)`` as a float64 vector."""
        return np.array([self.amplitude, self.frequency, self.phase, self.offset], dtype=np.float64)

    def target(self, t: np.ndarray) -> np.ndarray:
        """Servo position target, radians, at times ``t`` (seconds since the command started)."""
        return self.amplitude * np.sin(2 * np.pi * self.frequency * t + self.phase) + self.offset


def validate_flippers(flippers: Sequence[str]) -> tuple[str, ...]:
    """Check flipper names (known, no repeats); returns them in model order."""
    names = tuple(flippers)
    unknown = [f for f in names if f not in FLIPPERS]
    if unknown:
        raise CommandError(f"unknown flipper(s) {unknown}; valid: {', '.join(FLIPPERS)}")
    if len(set(names)) != len(names):
        raise CommandError(f"flipper listed twice in {list(names)}")
    if not names:
        raise CommandError(f"at least one active flipper is needed; valid: {', '.join(FLIPPERS)}")
    return tuple(f for f in FLIPPERS if f in names)


def plc_command_space(active_flippers: Sequence[str]) -> CommandSpace:
    """The command vector for ``active_flippers``: 4 entries per flipper, ``"<flipper>.<field>"``.

    Each flipper's amplitude and frequency form a binary group (:attr:`CommandSpace.binary_groups`): a
    flipper pushes only when both are up, so a ``"grouped_binary"`` random command either flaps a flipper
    at full amplitude and frequency or holds it still, and draws its phase and offset on their own.
    """
    flippers = validate_flippers(active_flippers)
    names = tuple(f"{f}.{k}" for f in flippers for k in PLC_FIELDS)
    groups = tuple((f"{f}.amplitude", f"{f}.frequency") for f in flippers)
    return CommandSpace(
        names, np.tile(PLC_LOW, len(flippers)), np.tile(PLC_HIGH, len(flippers)), binary_groups=groups
    )


def plc_command_phases(command_space: CommandSpace, period: float) -> list[tuple[int, int, float]]:
    """``(frequency index, phase index, period)`` of every flipper in a PLC command space: the GP input
    option ``dynamics_models.GPDynamicsModel(command_phases=...)``.

    A flipper whose oscillator phase is ``psi`` at a control instant reaches the phase ``psi + 2 pi f period
    + phi`` at the next, and its angle there is ``A sin(that) + b`` (servo lag aside): a function of the
    command too fast in ``f`` for a GP to learn from ``f`` itself. These features give it ``2 pi f period +
    phi``; the state's ``<flipper>_phase`` entries give it ``psi``.

    Args:
        command_space: names ``"<flipper>.<field>"`` (:func:`plc_command_space`).
        period: the control period, seconds.
    """
    names = list(command_space.names)
    out = []
    for i, name in enumerate(names):
        flipper, _, field = name.rpartition(".")
        if field == "frequency" and f"{flipper}.phase" in names:
            out.append((i, names.index(f"{flipper}.phase"), float(period)))
    return out


def plc_phase_advances(
    state_space: StateSpace, command_space: CommandSpace, period: float,
    held: Mapping[str, float] | None = None,
) -> list[tuple[Any, ...]]:
    """The PLC oscillator phases' exact dynamics, as the option
    ``dynamics_models.GPDynamicsModel(linear_outputs=...)``: over a control period ``T`` a flipper's phase
    ``<flipper>_phase`` advances by ``2 pi T f`` (its commanded frequency), whatever else happens.

    Args:
        state_space: the learner's state (``sim.sensors.swimmer_state_space``); flippers without a phase
            entry are skipped.
        command_space: names ``"<flipper>.<field>"`` (:func:`plc_command_space`, or the part of it a
            learner commands when some entries are held: ``CommandSpace.without``).
        period: the control period ``T``, seconds.
        held: entries held fixed (``sim.interface.HeldCommands``), name → value: a held frequency makes
            the advance a constant.

    Returns:
        ``(phase state index, coefficients over (x, u))`` per flipper with a phase entry and a commanded
        frequency: ``2 pi T`` on the frequency, 0 elsewhere; ``(phase state index, zeros, 2 pi T f)`` per
        flipper whose frequency ``f`` is held.
    """
    S, names, held = state_space.dim, list(command_space.names), dict(held or {})
    out: list[tuple[Any, ...]] = []
    for flipper in FLIPPERS:
        name = f"{flipper}.frequency"
        if f"{flipper}_phase" not in state_space.names or (name not in names and name not in held):
            continue
        a = [0.0] * (S + len(names))
        j = state_space.names.index(f"{flipper}_phase")
        if name in names:
            a[S + names.index(name)] = 2.0 * np.pi * float(period)
            out.append((j, a))
        else:
            out.append((j, a, 2.0 * np.pi * float(period) * float(held[name])))
    return out


def commands_from_mapping(
    active_flippers: Sequence[str], commands: dict[str, PeriodicLegCommand | Sequence[float]]
) -> np.ndarray:
    """Build the command vector from ``{flipper: PeriodicLegCommand or (A, f, phi, b)}``.

    Every active flipper must be given; a flipper that is not active is an error naming the active ones.
    """
    flippers = validate_flippers(active_flippers)
    extra = [k for k in commands if k not in flippers]
    if extra:
        raise CommandError(f"command for inactive or unknown flipper(s) {extra}; active: {list(flippers)}")
    missing = [f for f in flippers if f not in commands]
    if missing:
        raise CommandError(f"no command for active flipper(s) {missing}")
    parts = []
    for f in flippers:
        c = commands[f]
        parts.append(c.as_array() if isinstance(c, PeriodicLegCommand) else np.asarray(c, dtype=np.float64))
    u = np.concatenate(parts)
    plc_command_space(flippers).validate(u)
    return u


def servo_targets(
    command: np.ndarray, n_flippers: int, times: np.ndarray, oscillator_phase: np.ndarray | None = None
) -> np.ndarray:
    """Position targets of every active flipper over one period (before the speed limit).

    Args:
        command: `4 * n_flippers` command vector.
        n_flippers: number of active flippers.
        times: `n` times, seconds since the command started.
        oscillator_phase: `n_flippers` oscillator phases ``psi`` when the command starts, radians
            (None: 0).

    Returns:
        `n x n_flippers` targets, radians.
    """
    u = command.reshape(n_flippers, 4)
    amp, freq, phase, offset = u[:, 0], u[:, 1], u[:, 2], u[:, 3]
    psi0 = 0.0 if oscillator_phase is None else np.asarray(oscillator_phase)
    return amp * np.sin(psi0 + 2 * np.pi * freq * times[:, None] + phase) + offset


def servo_speeds(
    command: np.ndarray, n_flippers: int, times: np.ndarray, oscillator_phase: np.ndarray | None = None
) -> np.ndarray:
    """Speeds of :func:`servo_targets`, rad/s, `n x n_flippers` (same arguments)."""
    u = command.reshape(n_flippers, 4)
    amp, freq, phase = u[:, 0], u[:, 1], u[:, 2]
    psi0 = 0.0 if oscillator_phase is None else np.asarray(oscillator_phase)
    omega = 2 * np.pi * freq
    return amp * omega * np.cos(psi0 + omega * times[:, None] + phase)


def advance_phase(command: np.ndarray, n_flippers: int, oscillator_phase: np.ndarray, seconds: float
                  ) -> np.ndarray:
    """Oscillator phases after holding ``command`` for ``seconds`` (unwrapped), radians, `n_flippers`."""
    freq = command.reshape(n_flippers, 4)[:, 1]
    return oscillator_phase + 2 * np.pi * freq * seconds


def check_command(command: np.ndarray, active_flippers: Sequence[str]) -> np.ndarray:
    """Validate a raw command vector for ``active_flippers``; the error names flipper and field."""
    space = plc_command_space(active_flippers)
    return space.validate(command)
