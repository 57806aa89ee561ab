"""Each of the paper's seven tasks is physically reachable with the two back flippers: a hand-written
feedback controller (``tests/task_controllers.py``) brings its loss to at most half the zero-command loss
on the source simulator (episodes of the task's own ``episode_length``: 20 s, 30 s for task 7; seeds 3-5, not
the seeds 0-2 the controllers were tuned on)."""

from __future__ import annotations

import numpy as np
import pytest
from task_controllers import controller

from sim.interface import run_episode
from sim.robots import make_source_robot
from sim.tasks import TASKS


@pytest.mark.parametrize("task", TASKS, ids=lambda t: f"{t.number}-{t.name}")
def test_a_hand_written_controller_halves_the_zero_command_loss(task):
    robot = make_source_robot()
    policy = controller(task, robot.state_space)
    losses, still = [], []
    for seed in (3, 4, 5):
        episode = run_episode(robot, policy, task.episode_length, seed=seed)
        losses.append(task.loss(episode.states[1:], robot.state_space).sum())
        episode = run_episode(robot, lambda x, t: np.zeros(8), task.episode_length, seed=seed)
        still.append(task.loss(episode.states[1:], robot.state_space).sum())
    assert np.mean(losses) <= 0.5 * np.mean(still), (np.mean(losses), np.mean(still))
