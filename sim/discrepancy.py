"""Trajectory discrepancy between replayed and logged episodes, on what the robot measures.

The signals are the groups of the replay state (:func:`sim.replay.replay_state_names`): ``rates`` (the
gyro's three body rates, rad/s), ``angles`` (roll, pitch, yaw, rad, compared on the circle: the difference
is wrapped into ``(-pi, pi]``), ``depth`` (m) and ``encoders`` (one hinge angle per active flipper, rad). The
oscillator phases are the controller's own and are not compared.

Each residual is divided by its signal's sensor noise level (``noise``, the standard deviation of one
reading), so a perfect model of a noisy robot leaves residuals of about 1, and residuals well above 1 mean
the model misses something. The objective is the weighted mean over signals of the mean squared normalised
residual (steps 1..T of every episode; step 0 is the initial state replay starts from):

    J = sum_g w_g mean_{e, t, j in g} (r_etj / sigma_g)^2 / sum_g w_g

A replay that diverged (NaN where the log has a value) gives ``J = inf``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sim.errors import ConfigError
from sim.sensors import BODY_STATE, SensorConfig

__all__ = ["SIGNALS", "Discrepancy", "default_noise", "discrepancy", "logged_array", "signal_columns"]

SIGNALS: tuple[str, ...] = ("rates", "angles", "depth", "encoders")
"""The compared signal groups, in order."""


def signal_columns(n_flippers: int) -> dict[str, list[int]]:
    """Columns of each signal in the replay state of a swimmer with ``n_flippers`` active flippers."""
    return {
        "rates": [0, 1, 2],
        "angles": [3, 4, 5],
        "depth": [6],
        "encoders": list(range(BODY_STATE.dim, BODY_STATE.dim + n_flippers)),
    }


def default_noise(sensors: SensorConfig | None = None) -> dict[str, float]:
    """Each signal's white-noise standard deviation from a :class:`SensorConfig` (default: the source's)."""
    s = sensors or SensorConfig()
    return {
        "rates": s.gyro_noise,
        "angles": s.orientation_noise,
        "depth": s.depth_noise,
        "encoders": s.encoder_noise,
    }


def logged_array(states: Sequence[np.ndarray]) -> np.ndarray:
    """Stack episodes' `(T_e + 1) x S` states into `E x (T_max + 1) x S`, NaN past each episode's end."""
    n_t = max(len(s) for s in states)
    out = np.full((len(states), n_t, states[0].shape[1]), np.nan)
    for e, s in enumerate(states):
        out[e, : len(s)] = s
    return out


@dataclass(frozen=True)
class Discrepancy:
    """The discrepancy of `P` parameter settings on `E` episodes.

    Args:
        objective: `P` objective values ``J`` (inf where a replay diverged).
        per_episode: `P x E` the objective on each episode alone.
        per_signal: `P x G` root mean square normalised residual of each signal (:data:`SIGNALS` order;
            1 is the sensor noise level).
        residuals: `P x N` the weighted normalised residual vector, ``sum(residuals**2, axis=1) ==
            objective`` (N: every compared entry; NaN where a replay diverged), for Gauss-Newton.
    """

    objective: np.ndarray
    per_episode: np.ndarray
    per_signal: np.ndarray
    residuals: np.ndarray


def _check_mapping(values: Mapping[str, float], what: str, positive: bool) -> dict[str, float]:
    unknown = [k for k in values if k not in SIGNALS]
    if unknown:
        raise ConfigError(f"unknown signal(s) {unknown} in the {what}; valid: {', '.join(SIGNALS)}")
    out = {k: float(values.get(k, 0.0 if not positive else np.nan)) for k in SIGNALS}
    for k, v in out.items():
        if not np.isfinite(v) or v < 0 or (positive and v == 0):
            raise ConfigError(f"{what}[{k!r}] = {v!r}; it must be finite and {'> 0' if positive else '>= 0'}")
    return out


def discrepancy(
    predicted: np.ndarray,
    logged: np.ndarray,
    *,
    n_flippers: int,
    weights: Mapping[str, float],
    noise: Mapping[str, float],
) -> Discrepancy:
    """Compare replayed states with logged ones.

    Args:
        predicted: `P x E x (T + 1) x S` replayed states (:func:`sim.replay.replay`).
        logged: `E x (T + 1) x S` logged states (:func:`logged_array`), NaN past each episode's end.
        n_flippers: active flippers (the number of encoder columns).
        weights: weight of each signal (missing: 0); at least one > 0.
        noise: each signal's sensor noise standard deviation (all four, > 0; :func:`default_noise`).

    Returns:
        The :class:`Discrepancy`.
    """
    w = _check_mapping(weights, "objective weights", positive=False)
    sigma = _check_mapping(noise, "noise levels", positive=True)
    if sum(w.values()) <= 0:
        raise ConfigError(f"objective weights {w}: at least one must be > 0")
    if predicted.shape[1:] != logged.shape:
        raise ConfigError(f"predicted states {predicted.shape} do not match the logged {logged.shape}")
    cols = signal_columns(n_flippers)
    diff = predicted[:, :, 1:, :] - logged[None, :, 1:, :]
    ang = cols["angles"]
    diff[..., ang] = np.mod(diff[..., ang] + np.pi, 2 * np.pi) - np.pi
    valid = ~np.isnan(logged[:, 1:, :])  # E x T x S
    total_w = sum(w.values())
    n_p, n_e = predicted.shape[:2]
    objective = np.zeros(n_p)
    per_episode = np.zeros((n_p, n_e))
    per_signal = np.zeros((n_p, len(SIGNALS)))
    parts = []
    for g, name in enumerate(SIGNALS):
        c = cols[name]
        z = diff[..., c] / sigma[name]  # P x E x T x k
        mask = valid[..., c]
        count = mask.sum()
        z2 = np.where(mask[None], z, 0.0) ** 2
        z2 = np.where(np.isnan(z2), np.inf, z2)  # a diverged replay
        mean = z2.sum(axis=(1, 2, 3)) / max(count, 1)
        per_signal[:, g] = np.sqrt(mean)
        if w[name] > 0:
            objective += w[name] * mean / total_w
            per_ep_count = np.maximum(mask.sum(axis=(1, 2)), 1)
            per_episode += w[name] * z2.sum(axis=(2, 3)) / per_ep_count[None] / total_w
            parts.append(np.sqrt(w[name] / (total_w * max(count, 1))) * z[:, mask])
    return Discrepancy(objective, per_episode, per_signal, np.concatenate(parts, axis=1))
