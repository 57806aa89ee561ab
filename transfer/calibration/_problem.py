"""The calibration problem: fitted parameters, the source they start from, the episodes, the objective.

A :class:`CalibrationProblem` is plain data (picklable: worker processes and Ray tasks get a copy) and
evaluates parameter settings by replaying its episodes (:func:`sim.replay.replay`) and scoring them
(:func:`sim.discrepancy.discrepancy`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sim.discrepancy import Discrepancy, discrepancy, logged_array
from sim.hydro import HydroParams
from sim.replay import LoggedEpisode, replay

__all__ = ["CalibrationProblem"]


@dataclass(frozen=True)
class CalibrationProblem:
    """What a calibration fits and on which episodes.

    Args:
        names: the fitted HydroParams entries, in config order.
        low: `n` lower ends of the search ranges.
        high: `n` upper ends.
        log: `n` flags: search on a log scale.
        base: the source simulator's parameters (every entry not fitted keeps its value).
        train: the episodes the objective is computed on.
        held_out: the episodes kept out of the fit.
        weights: objective weight per signal.
        noise: sensor noise level per signal.
        shooting_horizon: multiple-shooting restart interval, control periods (None: single shooting).
    """

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    log: tuple[bool, ...]
    base: HydroParams
    train: tuple[LoggedEpisode, ...]
    held_out: tuple[LoggedEpisode, ...]
    weights: Mapping[str, float]
    noise: Mapping[str, float]
    shooting_horizon: int | None

    @property
    def n_flippers(self) -> int:
        """Active flippers of the logs."""
        return len(self.train[0].flippers)

    def start(self) -> dict[str, float]:
        """The source's values of the fitted entries (where the fit starts; the "before" of the report)."""
        return {n: getattr(self.base, n) for n in self.names}

    def hydro(self, values: Mapping[str, float]) -> HydroParams:
        """The source's parameters with the fitted entries set to ``values``."""
        return self.base.replace(**{n: float(values[n]) for n in self.names})

    def evaluate(
        self, settings: Sequence[Mapping[str, float]], episodes: Sequence[LoggedEpisode] | None = None
    ) -> Discrepancy:
        """Replay ``episodes`` (default: the training ones) under each setting and score them.

        Args:
            settings: `P` mappings of the fitted entries to values.
            episodes: the episodes (None: :attr:`train`).

        Returns:
            The :class:`~sim.discrepancy.Discrepancy` of the `P` settings (replays of `P x E` episodes).
        """
        episodes = tuple(self.train if episodes is None else episodes)
        predicted = replay(
            [self.hydro(s) for s in settings], episodes, shooting_horizon=self.shooting_horizon
        )
        logged = logged_array([ep.states for ep in episodes])
        # each setting scored on its own, so that its value does not depend on the batch it came in (a
        # reduction over a larger array may add in another order): serial, process and Ray agree exactly
        parts = [
            discrepancy(
                predicted[p : p + 1],
                logged,
                n_flippers=self.n_flippers,
                weights=self.weights,
                noise=self.noise,
            )
            for p in range(len(settings))
        ]
        return Discrepancy(
            objective=np.concatenate([d.objective for d in parts]),
            per_episode=np.concatenate([d.per_episode for d in parts]),
            per_signal=np.concatenate([d.per_signal for d in parts]),
            residuals=np.concatenate([d.residuals for d in parts]),
        )

    def predict(
        self, settings: Sequence[Mapping[str, float]], episodes: Sequence[LoggedEpisode]
    ) -> np.ndarray:
        """`P x E x (T + 1) x S` replayed states (for overlays)."""
        return replay(
            [self.hydro(s) for s in settings], list(episodes), shooting_horizon=self.shooting_horizon
        )

    def replay_seconds(self, episodes: Sequence[LoggedEpisode] | None = None) -> float:
        """Simulated seconds of one replay of ``episodes`` (default: the training ones)."""
        episodes = self.train if episodes is None else episodes
        return float(sum(ep.length * ep.control_period for ep in episodes))
