"""How low can a task's loss go on a robot? An open-loop search over the episode's commands.

A bound from above on what any policy (learned or hand-written) can reach on one episode: the
cross-entropy method over the sequence of commands of one seeded episode (the robot starts where
``reset(seed)`` puts it, with that seed's sensor noise), printing the best episode loss against the
zero-command loss, and whether that episode meets the task's success criterion
(``sim.tasks.Task.success_margins``). Each command flaps both back flippers at the top frequency (3.5 Hz,
phase 0); the search chooses each period's two amplitudes and two offsets. Feedback cannot beat the best
open-loop sequence on a known seed, so a ratio above 0.5 here means the task cannot halve its loss in that
episode length.

The learner's run criterion (``transfer.report.task_success``) halves the mean loss of its random episodes,
not the zero-command loss: the bench also prints the best loss against the mean of ``--random-episodes``
episodes of the learner's bootstrap controller (``sim.interface.random_policy``, each command held for
``--hold`` periods, as ``studies/seven_tasks.yaml``'s bootstrap). ``--robot`` names the robot: ``source``
or a target profile of ``sim.robots.TARGET_PROFILES`` (``real`` is the studies' default target).

    python bench/task_optimum.py --task 7 --seconds 20 --seed 0
    python bench/task_optimum.py --task 6 --robot real --seed 0
    python bench/task_optimum.py --task 6 --robot real --average 4 --check 8   # in expectation

``--average K`` searches one sequence for the mean loss over K seeds (K noise draws: gusts, sensor errors),
a bound for a policy without feedback in expectation rather than on one known draw; ``--check N`` runs the
best sequence on N seeds it was not searched on.

Figures go in ``docs/swimmer-v2.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _baselines import random_episode_mean  # noqa: E402
from _machine import cpu_model  # noqa: E402

from sim.interface import run_episode  # noqa: E402
from sim.robots import TARGET_PROFILES, make_source_robot, make_target_robot  # noqa: E402
from sim.tasks import get_task  # noqa: E402

FREQUENCY = 3.5
OFFSET = math.pi / 2 - 1e-6  # inside the command bounds

_robot = None
_job: tuple = ()


def _make_robot(name: str):
    return make_source_robot() if name == "source" else make_target_robot(name)


def _init(task: int, seeds: tuple[int, ...], seconds: int, robot: str) -> None:
    global _robot, _job
    _robot = _make_robot(robot)
    _job = (get_task(task), seeds, seconds)


def _command(p: np.ndarray) -> np.ndarray:
    a_left, b_left, a_right, b_right = p
    return np.array([a_left, FREQUENCY, 0.0, b_left, a_right, FREQUENCY, 0.0, b_right])


def _episode_loss(plan: np.ndarray, seed: int) -> float:
    task, _, seconds = _job
    episode = run_episode(_robot, lambda x, t: _command(plan[t]), seconds, seed=seed, record_sensors=False)
    return float(task.loss(episode.states[1:], _robot.state_space).sum())


def _loss(params: np.ndarray) -> float:
    """The mean episode loss of one command sequence over the searched seeds."""
    _, seeds, seconds = _job
    plan = params.reshape(seconds, 4)
    return float(np.mean([_episode_loss(plan, seed) for seed in seeds]))


def _clip(x: np.ndarray) -> np.ndarray:
    x = x.copy()
    x[:, 0::2] = np.clip(x[:, 0::2], 0.0, 1.0)  # amplitudes
    x[:, 1::2] = np.clip(x[:, 1::2], -OFFSET, OFFSET)  # offsets
    return x


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="7", help="task number or name")
    parser.add_argument("--seconds", type=int, default=None, help="episode length (default: the task's)")
    parser.add_argument("--seed", type=int, default=0, help="the episode's seed")
    parser.add_argument("--average", type=int, default=1,
                        help="search the mean loss over this many seeds (seed, seed + 1, ...): one command "
                        "sequence for every noise draw, a bound for a policy without feedback in expectation")
    parser.add_argument("--check", type=int, default=0,
                        help="then run the best sequence on this many other seeds (from seed + 1000) and "
                        "print its mean loss there: how much of the optimum fitted the searched noise")
    parser.add_argument("--iterations", type=int, default=150, help="cross-entropy iterations")
    parser.add_argument("--population", type=int, default=60, help="command sequences per iteration")
    parser.add_argument("--elite", type=int, default=8, help="best sequences the next iteration is fit to")
    parser.add_argument("--robot", default="source", choices=["source", *TARGET_PROFILES],
                        help="the robot: the source simulator or a target profile")
    parser.add_argument("--random-episodes", type=int, default=10,
                        help="random-command episodes whose mean loss the best is also compared with")
    parser.add_argument("--hold", type=int, default=4, help="periods each random command is held for")
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1, help="worker processes")
    args = parser.parse_args()
    task = get_task(int(args.task) if args.task.isdigit() else args.task)
    seconds = args.seconds or task.episode_length
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}")
    last = args.seed + args.average - 1
    seeds_text = f"seed {args.seed}" if args.average <= 1 else f"seeds {args.seed}-{last}"
    print(f"task {task.number} ({task.name}) on {args.robot}, {seconds} s, {seeds_text}: cross-entropy "
          f"search over {seconds} x 4 command entries, {args.iterations} x {args.population} episodes")
    rng = np.random.default_rng(args.seed)
    dim = seconds * 4
    mean = np.tile([0.8, 0.0, 0.8, 0.0], seconds)
    spread = np.tile([0.5, 1.2, 0.5, 1.2], seconds)
    start = time.perf_counter()
    seeds = tuple(range(args.seed, args.seed + max(1, args.average)))
    init = (task.number, seeds, seconds, args.robot)
    with Pool(args.processes, initializer=_init, initargs=init) as pool:
        still = pool.map(_loss, [np.zeros(dim)])[0]
        best, best_plan = math.inf, mean
        for it in range(args.iterations):
            plans = _clip(mean + spread * rng.normal(size=(args.population, dim)))
            losses = np.array(pool.map(_loss, list(plans)))
            order = np.argsort(losses)
            elite = plans[order[: args.elite]]
            if losses[order[0]] < best:
                best, best_plan = float(losses[order[0]]), plans[order[0]]
            mean = 0.7 * elite.mean(0) + 0.3 * mean
            spread = 0.7 * elite.std(0) + 0.3 * spread + 0.02
            if it % 10 == 9 or it == args.iterations - 1:
                print(f"  iteration {it + 1:4d}: best {best / still:.3f} of the zero-command loss "
                      f"({time.perf_counter() - start:.0f} s)", flush=True)
    print(f"zero-command loss {still:.2f}; best found {best:.2f} = {best / still:.3f} of it")
    rand = random_episode_mean(_make_robot(args.robot), task, seconds, episodes=args.random_episodes,
                               hold=args.hold, seed=args.seed)
    print(f"random episodes' mean loss ({args.random_episodes} episodes, commands held {args.hold} periods) "
          f"{rand:.2f}; best found = {best / rand:.3f} of it")
    _init(task.number, seeds, seconds, args.robot)
    plan = best_plan.reshape(seconds, 4)
    if args.check > 0:
        checked = [_episode_loss(plan, args.seed + 1000 + k) for k in range(args.check)]
        print(f"the best sequence on {args.check} other seeds: mean loss {np.mean(checked):.2f} = "
              f"{np.mean(checked) / rand:.3f} of the random mean (sd {np.std(checked):.2f})")
    episode = run_episode(
        _robot, lambda x, t: _command(plan[t]), seconds, seed=args.seed, record_sensors=False
    )
    margins = task.success_margins(episode.states, _robot.state_space)
    print("its success criterion (error / tolerance, <= 1 passes; sim.tasks.Task.success_margins): "
          + ", ".join(f"{k} {v:.2f}" for k, v in margins.items())
          + f" -> {'met' if all(v <= 1 for v in margins.values()) else 'not met'}")
    print("best commands (left amplitude, left offset, right amplitude, right offset) per period:")
    for t, row in enumerate(best_plan.reshape(seconds, 4)):
        print(f"  {t:3d}: " + " ".join(f"{v:6.2f}" for v in row))


if __name__ == "__main__":
    main()
