"""Learning works: PILCO swings up the torque-limited pendulum within 10 iterations (data-efficiently)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pendulum import PendulumRobot, SwingUpTask

from transfer.pilco import LearnerConfig, PILCOLearner, SaturatingLoss


def _upright_error(states: np.ndarray) -> np.ndarray:
    """Angle to upright in radians (wrapped to [0, pi]) for every state."""
    return np.abs(np.angle(np.exp(1j * (states[:, 1] - np.pi))))


@pytest.mark.slow
def test_pilco_swings_up_pendulum_within_10_iterations() -> None:
    """One random bootstrap episode, a random RBF policy (POLI-RAND), then iterations until solved.

    Solved means the episode ends upright and stays there: the last 5 states (0.75 s) within 0.3 rad of
    upright. The actual cumulative loss must also fall well below the initial random policy's, and the
    model's prediction of the last iteration must be close to what happened.
    """
    robot = PendulumRobot()
    loss = SaturatingLoss.from_task(SwingUpTask(), robot.state_space)
    # one random restart per optimisation: without it seeds 2-4 stalled on slow swing-ups or never left
    # the bottom within 6 iterations; with it seeds 0-4 all swing up and balance by iteration 3
    config = LearnerConfig(horizon=20, n_bootstrap=1, n_basis=10, max_iterations=30, restarts=1)
    learner = PILCOLearner(robot, loss, config=config, seed=0)
    t0 = time.perf_counter()
    learner.bootstrap()
    first = learner.run_initial_policy()
    solved = None
    for _ in range(10):
        rec = learner.iterate()
        if _upright_error(rec.episode.states)[-5:].max() < 0.3:
            solved = rec
            break
    curve = [(r.iteration, round(r.episode_loss, 2), r.predicted_loss and round(r.predicted_loss, 2))
             for r in learner.records]
    print(f"pendulum learning curve (iteration, loss, predicted): {curve}; {time.perf_counter() - t0:.0f} s")
    assert solved is not None, f"not swung up in 10 iterations: {curve}"
    assert solved.episode_loss < 0.8 * first.episode_loss, curve
    assert abs(solved.predicted_loss - solved.episode_loss) < 0.15 * solved.episode_loss, curve
