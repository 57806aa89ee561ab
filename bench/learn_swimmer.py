"""Tabula rasa PILCO on the swimmer: does task 1 (U-turn) get learned with two flippers?

Run: ``python bench/learn_swimmer.py [--seeds 0 1 2] [--iterations 10] [--task 1] [--out runs/learn]
[--gp JSON] [--policy KIND] [--restarts R] [--max-iterations N] [--max-seconds S] [--body-state]
[--rate-weight W] [--width W [W ...]] [--narrow AFTER WIDTH] [--velocity] [--sensors JSON]
[--search-start-std STD] [--disturbance NAME=STD ...]
[--process-noise [NAME ...] | --no-process-noise] [--no-command-phases]``.
For each seed: J random bootstrap episodes on the source simulator, then N learning iterations. Prints the
learning curve (cumulative loss per episode, predicted loss, data size, fit/optimise seconds), the final
yaw against the target and against the search's prediction of it (mean, standard deviation, and the
largest |z| of the episode's yaw against the predicted marginals), and the issue-3 criterion: mean loss of
the last three iterations at most half the bootstrap episodes' mean, and final yaw within 20 degrees of the
target. Writes one CSV per seed (the learning curve) and one of the learned episodes' states.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from sim.plc import plc_command_phases
from sim.robots import make_source_robot
from sim.tasks import get_task
from transfer.pilco import LearnerConfig, PILCOLearner, SaturatingLoss


def process_noise(args: argparse.Namespace, robot) -> bool | tuple[str, ...]:
    """``LearnerConfig.process_noise`` from the flags (default: as a study, the encoders in the state)."""
    if args.no_process_noise:
        return False
    if args.process_noise is None:
        return tuple(n for n in robot.state_space.names if n.endswith("_encoder"))
    return tuple(args.process_noise) if args.process_noise else True


def disturbance_std(items: list[str]) -> dict[str, float]:
    """``LearnerConfig.disturbance_std`` from ``NAME=STD`` items."""
    out = {}
    for item in items:
        name, sep, std = item.partition("=")
        if not sep:
            raise SystemExit(f"--disturbance takes NAME=STD items (e.g. yaw_rate=0.02), got {item!r}")
        out[name] = float(std)
    return out


def gp_options(args: argparse.Namespace, robot) -> dict:
    """``LearnerConfig.gp_options`` from ``--gp`` and ``--no-command-phases``."""
    options = json.loads(args.gp)
    if not args.no_command_phases and "command_phases" not in options:
        options["command_phases"] = plc_command_phases(robot.command_space, robot.control_period)
    return options


def predicted_yaw(learner: PILCOLearner, states: np.ndarray) -> dict[str, float]:
    """How the search's prediction of the episode's yaw compares with what the robot did.

    ``learner.predict()`` after ``iterate()`` is the analytic rollout of the policy just run under the model
    it was optimised on (deterministic: it draws no random numbers, so the learning run is unchanged).
    Returns the predicted final yaw's mean and standard deviation (degrees) and the largest ``|z|`` of the
    episode's yaw against the predicted marginals over ``t = 1..T``: a calibrated model keeps it near 2-3.
    """
    i = learner.robot.state_space.index("yaw")
    rollout = learner.predict()
    mean = rollout.means[:, i].numpy()
    sd = np.sqrt(np.clip(rollout.covs[:, i, i].numpy(), 1e-18, None))
    z = (states[1:, i] - mean[1:]) / sd[1:]
    return dict(
        predicted_final_yaw_deg=float(np.degrees(mean[-1])),
        predicted_final_yaw_sd_deg=float(np.degrees(sd[-1])),
        yaw_max_abs_z=float(np.abs(z).max()),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--task", default="1")
    parser.add_argument("--bootstrap", type=int, default=5)
    parser.add_argument("--n-basis", type=int, default=20)
    parser.add_argument("--policy", choices=("rbf", "rbf_linear", "linear"), default="rbf",
                        help="LearnerConfig.policy (rbf_linear: an RBF network plus a linear feedback)")
    parser.add_argument("--max-iterations", type=int, default=60, help="L-BFGS iterations per optimisation")
    parser.add_argument("--max-seconds", type=float, default=120.0, help="time budget per optimisation")
    parser.add_argument("--restarts", type=int, default=0, help="extra optimiser starts from random policies")
    parser.add_argument("--process-noise", nargs="*", default=None, metavar="NAME",
                        help="LearnerConfig.process_noise: alone, every state entry; with names, those "
                        "entries; not given: the studies' default (the flipper encoders, when in the state)")
    parser.add_argument("--no-process-noise", action="store_true", help="no process noise (pilcoV0.9)")
    parser.add_argument("--no-command-phases", action="store_true",
                        help="the GP without sin/cos of each flipper's phase one period after its command "
                        "started (default: with them, as a study's learning.command_phases)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--body-state", action="store_true",
                        help="learner state without the flipper encoders (encoders_in_state=False)")
    parser.add_argument("--velocity", action="store_true",
                        help="learner state with the velocity log's surge/sway/heave readings "
                        "(SwimmerConfig.velocity_in_state; not the paper's sensors)")
    parser.add_argument("--rate-weight", type=float, default=0.0,
                        help="add zero-rate targets with this weight (1/(rad/s)^2) on the rates the task "
                        "leaves untargeted (an experiment on the loss; 0: the task as defined)")
    parser.add_argument("--width", type=float, nargs="+", default=None,
                        help="the saturating loss width, or several for a scale mixture (an experiment on "
                        "the loss; default: the task's)")
    parser.add_argument("--narrow", nargs=2, type=float, metavar=("AFTER", "WIDTH"), default=None,
                        help="from iteration AFTER + 1 on, the policy search uses the loss at WIDTH (an "
                        "experiment on the hold; episode losses and the criterion stay on the task's loss)")
    parser.add_argument("--search-start-std", type=float, default=0.0,
                        help="LearnerConfig.search_start_std: extra spread of the predictions' start state")
    parser.add_argument("--disturbance", nargs="+", default=[], metavar="NAME=STD",
                        help="LearnerConfig.disturbance_std: the rollouts add a random disturbance of this "
                        "standard deviation per period (state units) to these entries, e.g. yaw_rate=0.02")
    parser.add_argument("--sensors", default="{}",
                        help="SensorConfig overrides as JSON, e.g. '{\"gyro_noise\": 0.001}' "
                        "(an experiment on the robot; default: the source simulator's sensors)")
    parser.add_argument("--out", default="runs/learn")
    parser.add_argument("--gp", default="{}", help='GP options as JSON, e.g. \'{"max_exact_points": 100, '
                        '"n_inducing": 100, "inducing_iter": 50}\' (FITC, m = 100, past 100 points)')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    task = get_task(args.task)
    if args.rate_weight > 0:
        rates = [r for r in ("roll_rate", "pitch_rate", "yaw_rate") if r not in task.target]
        task = dataclasses.replace(
            task,
            target={**task.target, **{r: 0.0 for r in rates}},
            weights={**task.weights, **{r: args.rate_weight for r in rates}},
        )
    if args.width is not None:
        task = dataclasses.replace(task, width=args.width[0] if len(args.width) == 1 else tuple(args.width))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = []
    for seed in args.seeds:
        robot = make_source_robot(
            encoders_in_state=not args.body_state, velocity_in_state=args.velocity,
            sensor_overrides=json.loads(args.sensors),
        )
        loss = SaturatingLoss.from_task(task, robot.state_space)
        config = LearnerConfig(
            horizon=20,
            n_bootstrap=args.bootstrap,
            n_basis=args.n_basis,
            policy=args.policy,
            max_iterations=args.max_iterations,
            max_seconds=args.max_seconds,
            restarts=args.restarts,
            search_start_std=args.search_start_std,
            disturbance_std=disturbance_std(args.disturbance),
            process_noise=process_noise(args, robot),
            gp_options=gp_options(args, robot),
        )
        learner = PILCOLearner(robot, loss, config=config, seed=seed)
        t0 = time.perf_counter()
        boot = learner.bootstrap()
        boot_losses = [loss.episode_cost(ep.states) for ep in boot]
        rows = [
            dict(seed=seed, iteration=-(len(boot) - i), kind="bootstrap", episode_loss=c)
            for i, c in enumerate(boot_losses)
        ]
        print(
            f"seed {seed}: bootstrap losses {np.round(boot_losses, 2).tolist()} "
            f"(mean {np.mean(boot_losses):.2f})"
        )
        states: list[dict] = []
        for i in range(args.iterations):
            if args.narrow is not None and i == int(args.narrow[0]):
                narrow = dataclasses.replace(task, width=args.narrow[1])
                learner.loss = SaturatingLoss.from_task(narrow, robot.state_space)
            rec = learner.iterate()
            episode_loss = loss.episode_cost(rec.episode.states)  # the task's loss, whatever the search used
            names = robot.state_space.names
            states.extend(
                dict(iteration=rec.iteration, t=t, **dict(zip(names, x.tolist(), strict=True)))
                for t, x in enumerate(rec.episode.states)
            )
            yaw = float(np.degrees(rec.episode.states[-1, robot.state_space.index("yaw")]))
            pred = predicted_yaw(learner, rec.episode.states)
            rows.append(
                dict(
                    seed=seed,
                    iteration=rec.iteration,
                    kind="learned",
                    episode_loss=episode_loss,
                    predicted_loss=rec.predicted_loss,
                    n_data=rec.n_data,
                    fit_s=rec.fit_seconds,
                    optimise_s=rec.optimise_seconds,
                    final_yaw_deg=yaw,
                    **pred,
                )
            )
            print(
                f"  iter {rec.iteration:2d}: loss {episode_loss:6.2f} "
                f"predicted {rec.predicted_loss:6.2f} "
                f"n={rec.n_data:3d} fit {rec.fit_seconds:5.1f}s opt {rec.optimise_seconds:6.1f}s "
                f"final yaw {yaw:7.1f} deg (predicted {pred['predicted_final_yaw_deg']:6.1f} "
                f"+- {pred['predicted_final_yaw_sd_deg']:4.1f}, max |z| {pred['yaw_max_abs_z']:5.1f})",
                flush=True,
            )
        learned = [r["episode_loss"] for r in rows if r["kind"] == "learned"]
        target_yaw = np.degrees(task.target.get("yaw", 0.0))
        final_yaw = rows[-1]["final_yaw_deg"]
        yaw_err = abs(((final_yaw - target_yaw + 180) % 360) - 180)
        ok = np.mean(learned[-3:]) <= 0.5 * np.mean(boot_losses) and yaw_err <= 20
        res = dict(
            seed=seed,
            bootstrap_mean=float(np.mean(boot_losses)),
            last3_mean=float(np.mean(learned[-3:])),
            final_yaw_error_deg=float(yaw_err),
            passed=bool(ok),
            wall_s=time.perf_counter() - t0,
        )
        summary.append(res)
        print(f"seed {seed}: {json.dumps(res)}", flush=True)
        import pandas as pd

        pd.DataFrame(rows).to_csv(out / f"task{task.number}_seed{seed}.csv", index=False)
        pd.DataFrame(states).to_csv(out / f"task{task.number}_seed{seed}_states.csv", index=False)
    print("summary:", json.dumps(summary))
    passed = [r["seed"] for r in summary if r["passed"]]
    print(f"criterion held on {len(passed)} of {len(summary)} seeds: {passed}")


if __name__ == "__main__":
    main()
