"""Cycle averages of the swimmer's flipper model, and the steady surge speed they balance at.

An independent Python statement of the plugin's equations (``sim/models/aqua/README.md``) for one
flipper flapping as an ideal sinusoid ``theta(t) = A sin(2 pi f t)`` (offset 0) on a hull swimming straight
at surge speed ``u`` through still water: its reactive thrust, the blade-element force on its plate, and
the hull's drag. The tests compare the simulator with it, and a user can ask what steady speed a command
gives without simulating.
"""

from __future__ import annotations

import numpy as np

from sim.hydro import HydroParams
from sim.swimmer import FLIPPER_PLATE, HULL_SIZE, PLATE_OFFSET, TIP_RADIUS, thrust_normaliser

_SEGMENTS = 4  # as the plugin's NSEG
_SAMPLES = 2048  # points per cycle for the averages


def _cycle(amplitude: float, frequency: float) -> tuple[np.ndarray, np.ndarray]:
    phase = 2 * np.pi * (np.arange(_SAMPLES) + 0.5) / _SAMPLES
    return amplitude * np.sin(phase), 2 * np.pi * frequency * amplitude * np.cos(phase)


def mean_thrust(hydro: HydroParams, flipper: str, amplitude: float, frequency: float, inflow: float = 0.0
                ) -> float:
    """Cycle-average reactive thrust of one flipper, newtons (its magnitude, before the direction).

    Args:
        hydro: the model's parameters.
        flipper: which flipper (its ``thrust_scale``).
        amplitude: ``A``, radians.
        frequency: ``f``, Hz.
        inflow: the water's speed into the flipper along its thrust direction, m/s.
    """
    _, rate = _cycle(amplitude, frequency)
    speed = np.abs(rate)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(speed > 1e-9, max(inflow, 0.0) / (speed * TIP_RADIUS), np.inf)
    factor = np.clip(1 - (ratio / hydro.thrust_advance_limit) ** hydro.thrust_advance_exponent, 0.0, None)
    thrust = (hydro.thrust_scale(flipper) * hydro.thrust_gain * thrust_normaliser(hydro.thrust_exponent)
              * speed**hydro.thrust_exponent * factor)
    return float(np.mean(np.where(speed > 1e-9, thrust, 0.0)))


def mean_plate_surge_force(hydro: HydroParams, amplitude: float, frequency: float, surge: float) -> float:
    """Cycle-average surge force (body x, newtons; negative: drag) of the blade-element normal force on a
    flapping plate whose hull moves forward at ``surge`` m/s (the plugin's four segments)."""
    theta, rate = _cycle(amplitude, frequency)
    length, chord, _ = FLIPPER_PLATE
    coef = 0.5 * hydro.water_density * hydro.flipper_drag_coef * chord * length / _SEGMENTS
    r = -0.5 * length + (np.arange(_SEGMENTS) + 0.5) * length / _SEGMENTS  # along the plate from its centre
    radius = PLATE_OFFSET - r  # distance from the hinge
    # plate normal (hull frame) (-sin theta, 0, cos theta); flapping moves a point at `radius` by -radius *
    # rate along it, the hull's motion by -surge sin theta
    vn = -surge * np.sin(theta)[:, None] - radius[None, :] * rate[:, None]
    force_x = -coef * np.abs(vn) * vn * (-np.sin(theta))[:, None]
    return float(np.mean(force_x.sum(axis=1)))


def hull_drag(hydro: HydroParams, surge: float) -> float:
    """Surge drag of the hull at ``surge`` m/s (linear plus quadratic), newtons (positive)."""
    width, height = HULL_SIZE[1], HULL_SIZE[2]
    quadratic = 0.5 * hydro.water_density * hydro.drag_coef_surge * width * height
    return hydro.linear_damping_surge * surge + quadratic * abs(surge) * surge


def surge_balance(hydro: HydroParams, flippers: tuple[str, ...], amplitude: float, frequency: float,
                  surge: float) -> float:
    """Net surge force (newtons) at ``surge`` m/s: the flapping flippers' thrust and plate forces less the
    hull's drag (still plates at 0 rad lie along the flow and add none)."""
    thrust = sum(mean_thrust(hydro, f, amplitude, frequency, surge) for f in flippers)
    plates = len(flippers) * mean_plate_surge_force(hydro, amplitude, frequency, surge)
    return thrust + plates - hull_drag(hydro, surge)


def steady_surge_speed(hydro: HydroParams, flippers: tuple[str, ...], amplitude: float, frequency: float
                       ) -> float:
    """Surge speed (m/s) at which symmetric flapping of ``flippers`` at ``(A, f)`` balances the drag."""
    low, high = 0.0, 3.0
    if surge_balance(hydro, flippers, amplitude, frequency, 1e-6) <= 0:
        return 0.0
    for _ in range(60):
        mid = 0.5 * (low + high)
        if surge_balance(hydro, flippers, amplitude, frequency, mid) > 0:
            low = mid
        else:
            high = mid
    return 0.5 * (low + high)


def reference_thrust(amplitude: float, frequency: float) -> float:
    """The reference's average-thrust model (section 2), newtons: ``K1 rho A f (c_r + 2 c_t) L^2 / 3`` with
    K1 = 0.25 m/s, root chord 0.05 m, ``c_t = 1.05 c_r``, length 0.16 m (about ``0.33 A f``)."""
    length, root = FLIPPER_PLATE[0], FLIPPER_PLATE[1]
    if amplitude * frequency <= 0:
        return 0.0
    return 0.25 * 999.97 * amplitude * frequency * (root + 2 * 1.05 * root) * length**2 / 3


__all__ = ["hull_drag", "mean_plate_surge_force", "mean_thrust", "reference_thrust", "steady_surge_speed",
           "surge_balance"]
