"""How near do the learner's random bootstrap episodes come to each task's target, per command hold?

A run starts from random-command episodes (``sim.interface.random_policy``, each command held for
``learning.bootstrap_hold`` periods; ``studies/seven_tasks.yaml`` holds them 4). A model that has never seen
the robot near the target can only guess what lies there, which is where runs stay on the plateau. This
bench runs ``--episodes`` such episodes per hold on each robot and prints, per task and hold: the mean and
the lowest episode loss (``sim.tasks.Task.loss`` summed over t >= 1, what the run criterion halves), the
share of episodes whose lowest per-step loss is at most ``--near`` (0.5: about one loss width from the
target, for angles and rates alike), and the share that meet the task's criterion (``Task.success``).
Episode seeds ``1000 + i``, the same for every hold; the commands' draws are seeded by the hold.

    python bench/bootstrap_reach.py --tasks 1 --holds 1 4 8 12 20
    python bench/bootstrap_reach.py --robots real --episodes 50
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

from sim.interface import random_policy, run_episode  # noqa: E402
from sim.robots import make_source_robot, make_target_robot  # noqa: E402
from sim.tasks import TASKS, get_task  # noqa: E402

FLIPPERS = ("back_left", "back_right")


def reach(robot, task, hold: int, episodes: int, near: float) -> dict[str, float]:
    """Loss mean and minimum, the share of episodes near the target and the share meeting the criterion,
    over ``episodes`` random-command episodes of ``task.episode_length`` periods with commands held ``hold``
    periods."""
    rng = np.random.default_rng(10_000 + hold)
    losses, nearby, passed = [], [], []
    for i in range(episodes):
        episode = run_episode(robot, random_policy(robot.command_space, rng, hold=hold), task.episode_length,
                              seed=1000 + i, record_sensors=False)
        step = task.loss(episode.states[1:], robot.state_space)
        losses.append(float(step.sum()))
        nearby.append(float(step.min()) <= near)
        passed.append(task.success(episode.states, robot.state_space))
    return {"mean": float(np.mean(losses)), "min": float(np.min(losses)),
            "near": float(np.mean(nearby)), "success": float(np.mean(passed))}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", type=int, nargs="+", default=[t.number for t in TASKS])
    parser.add_argument("--holds", type=int, nargs="+", default=[1, 4, 8, 12, 20])
    parser.add_argument("--robots", nargs="+", default=["source", "real"],
                        help="source, or target profiles (sim.robots.TARGET_PROFILES)")
    parser.add_argument("--episodes", type=int, default=30, help="random episodes per task, hold and robot")
    parser.add_argument("--near", type=float, default=0.5,
                        help="per-step loss that counts as near the target")
    args = parser.parse_args()
    if min(args.holds) < 1 or args.episodes < 1 or not 0 < args.near < 1:
        raise SystemExit("holds and episodes must be >= 1 and --near in (0, 1)")
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}; "
          f"{args.episodes} episodes per row, back flippers", flush=True)
    print(f"{'robot':8s} {'task':22s} {'hold':>4s} {'mean':>6s} {'min':>6s} {'near':>6s} {'criterion':>9s}")
    started = time.time()
    for name in args.robots:
        robot = (make_source_robot(active_flippers=FLIPPERS) if name == "source"
                 else make_target_robot(name, active_flippers=FLIPPERS))
        for number in args.tasks:
            task = get_task(number)
            for hold in args.holds:
                r = reach(robot, task, hold, args.episodes, args.near)
                label = f"{task.number} {task.name}"
                print(f"{name:8s} {label:22s} {hold:4d} {r['mean']:6.1f} {r['min']:6.1f} "
                      f"{r['near']:6.0%} {r['success']:9.0%}", flush=True)
    print(f"{time.time() - started:.0f} s")


if __name__ == "__main__":
    main()
