"""The swimmer's physics figures, measured: steady swimming, trim, servo, and the seven tasks' reachability.

Run: ``python bench/swimmer_physics.py [--seeds 3]``. Prints the machine and, with sensor noise off unless
said:

- symmetric flapping of the two back flippers at five commands: the steady surge speed after 30 s against
  the thrust-drag balance of the model's own coefficients (``sim.steady``), and the largest pitch and depth
  excursions over the 30 s; six flippers at (0.5 rad, 2.5 Hz) against the reference's 0.4 m/s;
- both flippers held at their extreme offsets (zero amplitude): the pitch and roll they settle at;
- the servo: step overshoot, tracking error at A = 1 rad, largest hinge speed against its limit;
- each task's loss under the hand-written controllers of ``tests/task_controllers.py`` (episodes of
  each task's ``episode_length``, and 20 s for the tasks that need longer; default sensors, seeds 3 on:
  the controllers were tuned on seeds 0-2) against the zero-command loss, on the source and on the
  default ``real`` target (a controller written for the source, run on the target: the transfer gap of a
  fixed controller), and against the mean of the learner's random episodes, the baseline whose half the
  run criterion asks for (``bench/_baselines.py``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import mujoco
import numpy as np
from _baselines import random_episode_mean
from _machine import cpu_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from task_controllers import controller  # noqa: E402

from sim.hydro import FLIPPERS, HydroParams  # noqa: E402
from sim.interface import run_episode  # noqa: E402
from sim.robots import make_source_robot, make_target_robot  # noqa: E402
from sim.sensors import SensorConfig  # noqa: E402
from sim.steady import steady_surge_speed  # noqa: E402
from sim.swimmer import SwimmerConfig, SwimmerRobot  # noqa: E402
from sim.tasks import TASKS  # noqa: E402

QUIET = SensorConfig(0, 0, 0, 0, gyro_bias_std=0, gyro_bias_walk=0, attitude_error_std=0, yaw_drift=0)
STILL = dict(initial_attitude_std=0.0, initial_rate_std=0.0)


def hold(robot: SwimmerRobot, command: np.ndarray, seconds: int) -> np.ndarray:
    """True body states (`seconds + 1 x 7`) while holding ``command``."""
    robot.reset(0)
    out = [robot.true_state()]
    for _ in range(seconds):
        robot.step(command)
        out.append(robot.true_state())
    return np.array(out)


def swimming() -> None:
    print("symmetric flapping, two back flippers, 30 s:")
    print(f"  {'A rad':>6s} {'f Hz':>5s} {'A f':>5s} {'speed m/s':>10s} {'balance':>8s} {'ratio':>6s} "
          f"{'max |pitch| deg':>16s} {'max |depth-2| m':>16s}")
    for amp, freq in ((0.2, 1.0), (0.4, 1.5), (0.5, 2.5), (0.8, 2.5), (1.0, 3.5)):
        robot = SwimmerRobot(HydroParams(), QUIET, SwimmerConfig(**STILL))
        states = hold(robot, np.tile([amp, freq, 0, 0], 2), 30)
        speed = robot.true_velocity()[0]
        balance = steady_surge_speed(robot.hydro, robot.flippers, amp, freq)
        print(f"  {amp:6.1f} {freq:5.1f} {amp * freq:5.2f} {speed:10.3f} {balance:8.3f} "
              f"{speed / balance:6.2f} "
              f"{np.degrees(np.abs(states[:, 4]).max()):16.2f} {np.abs(states[:, 6] - 2).max():16.3f}")
    robot = SwimmerRobot(HydroParams(), QUIET, SwimmerConfig(active_flippers=FLIPPERS, **STILL))
    hold(robot, np.tile([0.5, 2.5, 0, 0], 6), 30)
    print(f"  six flippers at (0.5, 2.5): {robot.true_velocity()[0]:.3f} m/s (reference: about 0.4)")


def trim() -> None:
    print("flippers held at extreme offsets, zero amplitude, 60 s (pitch, roll over the last 10 s):")
    for left, right, label in ((1, 1, "both down"), (-1, -1, "both up"), (1, -1, "opposite")):
        robot = SwimmerRobot(HydroParams(), QUIET, SwimmerConfig(**STILL))
        states = hold(robot, np.array([0, 0, 0, left * np.pi / 2, 0, 0, 0, right * np.pi / 2]), 60)
        print(f"  {label:10s} max |pitch| {np.degrees(np.abs(states[-10:, 4]).max()):5.2f} deg, "
              f"max |roll| {np.degrees(np.abs(states[-10:, 3]).max()):5.2f} deg "
              f"(largest on the way: {np.degrees(np.abs(states[:, 4]).max()):.1f} deg pitch)")


def servo() -> None:
    robot = SwimmerRobot(HydroParams(), QUIET, SwimmerConfig(**STILL))
    q = 1 + robot.model.joint("back_left").qposadr[0]
    v = 1 + robot.model.nq + robot.model.joint("back_left").dofadr[0]
    robot.reset(0)
    robot.step(np.array([0, 0, 0, 0.5, 0, 0, 0, 0.5]))
    overshoot = (robot.last_period_states[:, q].max() - 0.5) / 0.5
    robot.step(np.array([0, 0, 0, -1.5, 0, 0, 0, 1.5]))
    top = np.abs(robot.last_period_states[:, v]).max()
    print(f"servo: step overshoot {100 * overshoot:.2f} %, largest hinge speed on a 2 rad step {top:.2f} "
          f"rad/s "
          f"(limit {robot.hydro.servo_speed_limit:g})")
    for freq in (1.0, 2.5, 3.5):
        robot.reset(0)
        command = np.array([1.0, freq, 0, 0, 1.0, freq, 0, 0])
        robot.step(command)
        phase = robot.snapshot()["phase"][0]
        robot.step(command)
        t = (np.arange(robot.config.steps_per_period) + 1) * robot.config.timestep
        error = np.abs(robot.last_period_states[:, q] - np.sin(phase + 2 * np.pi * freq * t)).max()
        print(f"  tracking at A = 1 rad, {freq} Hz: largest error {error:.3f} rad")


def _ratio(robot, task, length: int, seeds: int) -> tuple[float, float, int]:
    """Loss against the zero-command loss and against the random episodes' mean (the run criterion's
    baseline: ``bench/_baselines.py``), and on how many seeds the task's criterion was met."""
    policy = controller(task, robot.state_space)
    losses, still, met = [], [], 0
    for seed in range(3, 3 + seeds):
        ep = run_episode(robot, policy, length, seed=seed)
        losses.append(task.loss(ep.states[1:], robot.state_space).sum())
        met += task.success(ep.states, robot.state_space)
        ep = run_episode(robot, lambda x, t: np.zeros(8), length, seed=seed)
        still.append(task.loss(ep.states[1:], robot.state_space).sum())
    rand = random_episode_mean(robot, task, length)
    return float(np.mean(losses) / np.mean(still)), float(np.mean(losses) / rand), met


def tasks(seeds: int) -> None:
    print(f"hand-written controllers, seeds 3-{seeds + 2} (loss / zero-command loss, loss / the mean of 10 "
          "random episodes with commands held 4 periods; the task's criterion met on k of the seeds):")
    print(f"  {'task':24s} {'episode':>8s} {'source':>19s} {'real':>19s}")
    robots = {"source": make_source_robot(), "real": make_target_robot("real")}
    for task in TASKS:
        lengths = sorted({task.episode_length, 20}, reverse=True)
        for length in lengths:
            cells = [_ratio(robot, task, length, seeds) for robot in robots.values()]
            label = f"{task.number} {task.name}" if length == task.episode_length else "  (in 20 s)"
            text = " ".join(f"{r:7.2f} {q:5.2f} {k}/{seeds}" for r, q, k in cells)
            print(f"  {label:24s} {length:7d}s {text}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=3, help="seeds per task for the controllers")
    args = parser.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"mujoco {mujoco.__version__}")
    swimming()
    trim()
    servo()
    tasks(args.seeds)


if __name__ == "__main__":
    main()
