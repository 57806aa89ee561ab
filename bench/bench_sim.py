"""Simulator speed: simulated seconds per wall-clock second.

Run: ``python bench/bench_sim.py [--seconds 60] [--batch 8]``. Prints the machine, the sizes, and the
real-time factor of one robot with two and six active flippers, a batch of robots stepped by one
``mujoco.rollout`` call, and, as the in-process baseline, bare ``mj_step`` on the same model (the cost
of the physics alone, so the ratio shows what the Python side of a control period costs).
Target (issue 2): at least 200x real time on one core for one robot.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import mujoco
import numpy as np
from _machine import cpu_model

from sim.hydro import FLIPPERS
from sim.swimmer import SwimmerConfig, SwimmerRobot, step_batch


def realtime_single(robot: SwimmerRobot, seconds: int, rng: np.random.Generator) -> float:
    robot.reset(0)
    commands = [robot.command_space.sample(rng) for _ in range(seconds)]
    start = time.perf_counter()
    for u in commands:
        robot.step(u)
    return seconds * robot.control_period / (time.perf_counter() - start)


def realtime_batch(robots: list[SwimmerRobot], seconds: int, rng: np.random.Generator) -> float:
    for i, r in enumerate(robots):
        r.reset(i)
    commands = [[r.command_space.sample(rng) for r in robots] for _ in range(seconds)]
    start = time.perf_counter()
    for us in commands:
        step_batch(robots, us)
    return seconds * len(robots) * robots[0].control_period / (time.perf_counter() - start)


def realtime_bare(robot: SwimmerRobot, seconds: int) -> float:
    data = mujoco.MjData(robot.model)
    n = round(seconds / robot.model.opt.timestep)
    start = time.perf_counter()
    mujoco.mj_step(robot.model, data, n)
    return seconds / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=int, default=60, help="simulated seconds per measurement")
    parser.add_argument("--batch", type=int, default=8, help="robots in the batch measurement")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}"
    )
    print(
        f"sizes: {args.seconds} simulated s per run, 1 ms physics step, 1 s control period, best of "
        f"{args.repeats}; single-threaded"
    )
    print(f"{'case':44s} {'x real time':>12s} {'vs bare mj_step':>16s}")
    for label, flippers in (
        ("one robot, 2 active flippers", ("back_left", "back_right")),
        ("one robot, 6 active flippers", FLIPPERS),
    ):
        robot = SwimmerRobot(config=SwimmerConfig(active_flippers=flippers))
        bare = max(realtime_bare(robot, args.seconds) for _ in range(args.repeats))
        rt = max(realtime_single(robot, args.seconds, rng) for _ in range(args.repeats))
        print(f"{label:44s} {rt:12.0f} {rt / bare:16.2f}")
        print(f"{'  (bare mj_step, same model)':44s} {bare:12.0f} {1.0:16.2f}")
    robots = [SwimmerRobot() for _ in range(args.batch)]
    bare = max(realtime_bare(robots[0], args.seconds) for _ in range(args.repeats))
    rt = max(realtime_batch(robots, args.seconds, rng) for _ in range(args.repeats))
    print(f"{f'batch of {args.batch} robots, 2 flippers (robot-s / s)':44s} {rt:12.0f} {rt / bare:16.2f}")


if __name__ == "__main__":
    main()
