"""Single-robot mode: one target robot served to concurrent learning runs, one episode at a time."""

from __future__ import annotations

import threading

import numpy as np

from sim.interface import random_policy, run_episode
from transfer.study import study_from_yaml
from transfer.study._robot import QueuedRobot, RobotHost
from transfer.study._worker import build_target_robot


def test_episodes_queue_for_the_one_robot_and_match_a_private_robot() -> None:
    study = study_from_yaml("robot: {episode_length: 3}\ntarget: {single_robot: true}")
    host = RobotHost(study.model_dump(mode="json", by_alias=True), pace=0.0, kind="process")
    results: dict[str, np.ndarray] = {}
    try:

        def client(name: str, seed: int) -> None:
            robot = QueuedRobot(host.channel, 3, name)
            for k in range(2):
                ep = run_episode(
                    robot,
                    random_policy(robot.command_space, np.random.default_rng(seed + k)),
                    3,
                    seed=seed + k,
                )
                results[f"{name}/{k}"] = ep.states
            robot.close()

        threads = [threading.Thread(target=client, args=(f"run{i}", 10 * i)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        log = host.log()
    finally:
        host.close()
    assert len(log) == 6 and all(row["steps"] == 3 for row in log)
    spans = sorted((row["start"], row["end"]) for row in log)
    assert all(b[0] >= a[1] for a, b in zip(spans, spans[1:], strict=False)), "two episodes overlapped"
    # the shared robot gives what a private robot with the same seed gives
    private = build_target_robot(study)
    ep = run_episode(private, random_policy(private.command_space, np.random.default_rng(20)), 3, seed=20)
    np.testing.assert_array_equal(results["run2/0"], ep.states)


def test_a_study_can_give_both_robots_the_velocity_log() -> None:
    """``velocity_in_state`` reaches both robots through ``source.kwargs`` and ``target.overrides``."""
    from sim.sensors import VELOCITY_NAMES
    from transfer.study._worker import build_source_robot

    text = "source: {kwargs: {velocity_in_state: true}}\ntarget: {overrides: {velocity_in_state: true}}"
    study = study_from_yaml(text)
    source, target = build_source_robot(study), build_target_robot(study)
    assert source.state_space.names == target.state_space.names
    assert source.state_space.names[-3:] == VELOCITY_NAMES
    assert target.reset(1).shape == (14,)  # body 7, encoders 2, oscillator phases 2, velocity 3
    plain = study_from_yaml("robot: {episode_length: 3}")
    assert not set(VELOCITY_NAMES) & set(build_source_robot(plain).state_space.names)
