"""The baseline a run criterion halves: the mean task loss of the learner's random-command episodes."""

from __future__ import annotations

import numpy as np

from sim.interface import Robot, random_policy, run_episode
from sim.tasks import Task


def random_episode_mean(robot: Robot, task: Task, seconds: int, *, episodes: int = 10, hold: int = 4,
                        seed: int = 0) -> float:
    """Mean task loss (``Task.loss`` summed over t >= 1) of ``episodes`` episodes of ``seconds`` control
    periods under the learner's bootstrap controller (``sim.interface.random_policy``, each command held for
    ``hold`` periods; ``studies/seven_tasks.yaml`` holds them 4), episode seeds ``seed + 1000 + i``."""
    rng = np.random.default_rng(seed + 10_000)
    losses = []
    for i in range(episodes):
        episode = run_episode(robot, random_policy(robot.command_space, rng, hold=hold), seconds,
                              seed=seed + 1000 + i, record_sensors=False)
        losses.append(task.loss(episode.states[1:], robot.state_space).sum())
    return float(np.mean(losses))
