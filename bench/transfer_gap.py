"""How far each target profile is from the source: the one-period response to the same commands from the
same states.

Run: ``python bench/transfer_gap.py [--episodes 8] [--length 20]``. Random-command episodes on the source
(seeded) give the states and commands; from each state (:meth:`SwimmerRobot.snapshot`) the source and
every profile swim one period of the same command. The figure per profile is, for each body-state entry
(rates, angles, depth), the RMS difference of the one-period change between target and source divided by
the standard deviation of the source's one-period change, averaged over the seven entries: 0 is the
source itself; 1 means the target's response differs from the source's as much as the source's responses
differ from each other. Sensor noise and latency are off on both sides (physics only). Prints the machine
and the sizes.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import mujoco
import numpy as np
from _machine import cpu_model

from sim.robots import TARGET_PROFILES, make_source_robot, make_target_robot

QUIET = dict(orientation_noise=0, gyro_noise=0, depth_noise=0, encoder_noise=0, latency=0.0, gyro_bias_std=0,
             gyro_bias_walk=0, attitude_error_std=0, yaw_drift=0)


def samples(episodes: int, length: int) -> list[tuple[dict, np.ndarray]]:
    """(snapshot, command) pairs from random-command episodes on the source."""
    robot = make_source_robot(sensor_overrides=QUIET)
    out = []
    for e in range(episodes):
        rng = np.random.default_rng(1000 + e)
        robot.reset(e)
        for _ in range(length):
            u = robot.command_space.sample(rng)
            out.append((robot.snapshot(), u))
            robot.step(u)
    return out


def responses(robot, pairs: list[tuple[dict, np.ndarray]]) -> np.ndarray:
    """One-period change of the true body state from each pair, `N x 7`."""
    robot.reset(0)
    out = []
    for snap, u in pairs:
        robot.restore(snap)
        before = robot.true_state()
        robot.step(u)
        out.append(robot.true_state() - before)
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--length", type=int, default=20, help="periods per episode")
    args = parser.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"mujoco {mujoco.__version__}")
    print(f"sizes: {args.episodes} random-command episodes x {args.length} periods on the source "
          f"({args.episodes * args.length} state-command pairs), 1 s periods, noise-free sensors")
    start = time.perf_counter()
    pairs = samples(args.episodes, args.length)
    source = responses(make_source_robot(sensor_overrides=QUIET), pairs)
    spread = source.std(axis=0)
    print(f"{'profile':12s} {'gap':>6s}   per entry (roll_rate pitch_rate yaw_rate roll pitch yaw depth)")
    for name in TARGET_PROFILES:
        target = responses(make_target_robot(name, sensor_overrides=QUIET), pairs)
        per_entry = np.sqrt(np.mean((target - source) ** 2, axis=0)) / spread
        print(f"{name:12s} {per_entry.mean():6.3f}   " + " ".join(f"{v:.3f}" for v in per_entry))
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
