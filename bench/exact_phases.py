"""Benchmark the exact PLC phases (``learning.exact_phases``) against the GP modelling them, same process.

Run: ``python bench/exact_phases.py [--points 120 240 300] [--horizon 20] [--repeats 5] [--threads 1]``.

The swimmer's learner state (``S = 11``) ends with the two back flippers' PLC oscillator phases, which
advance by exactly ``2 pi T f`` over a control period (``sim.plc.plc_phase_advances``). By default the
dynamics GP models them as two more outputs (``E = 11``, 66 output pairs in moment matching); with
``linear_outputs`` they are exact and the GP models ``E = 9`` (45 pairs). For each size: random-command
episodes from the MuJoCo source (seed 0), both models fitted on the same data (the study's GP options:
command phases), then the policy search's unit of work, one ``T``-step analytic rollout of a 10-basis RBF
policy with its gradient (the task-1 loss, the GP noise as process noise, noisy policy input), timed
``--repeats`` times each, alternating, best of the repeats. Also printed: the fit time, and how far the
GP's predicted phase moments are from the exact ones along the rollout (mean and sd, radians).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _machine import machine_line

from dynamics_models import GPDynamicsModel
from sim.interface import random_policy, run_episode
from sim.plc import plc_command_phases, plc_phase_advances
from sim.robots import make_source_robot
from sim.tasks import get_task
from transfer.pilco import RBFPolicy, SaturatingLoss, rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, nargs="+", default=[120, 240, 300])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {machine_line()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    robot = make_source_robot()
    T = args.horizon
    rng = np.random.default_rng(0)
    episodes = [run_episode(robot, random_policy(robot.command_space, rng), T, seed=k)
                for k in range(max(args.points) // T)]
    phases = plc_command_phases(robot.command_space, robot.control_period)
    linear = plc_phase_advances(robot.state_space, robot.command_space, robot.control_period)
    loss = SaturatingLoss.from_task(get_task(1), robot.state_space)
    ss = robot.state_space
    m0 = torch.as_tensor(episodes[0].states[0])
    s0 = 1e-4 * torch.eye(ss.dim, dtype=torch.float64)
    print(f"S = {ss.dim}, F = {robot.command_space.dim}, T = {T}; exact entries: "
          f"{[ss.names[j] for j, _ in linear]}")
    print(f"{'n':>5} {'model':>12} {'E':>3} {'fit s':>7} {'rollout+grad ms':>16} {'ratio':>6}")
    for n in args.points:
        data = episodes[: n // T]
        models = {}
        for label, opts in (("GP phases", {}), ("exact", {"linear_outputs": linear})):
            t0 = time.perf_counter()
            model = GPDynamicsModel(ss, robot.command_space.dim, command_phases=phases, **opts)
            models[label] = model.fit(data)
            models[label].fit_seconds = time.perf_counter() - t0
        policy = RBFPolicy.random(ss, robot.command_space, 10, seed=1, init_state_mean=m0.numpy(),
                                  init_state_std=np.ones(ss.dim))
        times: dict[str, list[float]] = {k: [] for k in models}
        preds = {}
        for _ in range(args.repeats):
            for label, model in models.items():
                sn2 = model.noise_variances()
                policy.zero_grad()
                t0 = time.perf_counter()
                r = rollout(policy, model, loss, m0, s0, T, 0.5 * sn2, sn2)
                r.objective.backward()
                times[label].append(time.perf_counter() - t0)
                preds[label] = r
        base = min(times["GP phases"])
        for label, model in models.items():
            best = min(times[label])
            print(f"{n:>5} {label:>12} {len(model.outputs):>3} {model.fit_seconds:7.2f} {1000 * best:16.1f} "
                  f"{base / best:6.2f}")
        idx = [j for j, _ in linear]
        gp, ex = preds["GP phases"], preds["exact"]
        with torch.no_grad():
            dm = (gp.means[..., idx] - ex.means[..., idx]).abs().max()
            sd_gp, sd_ex = (r.covs[..., idx, idx].clamp_min(0).sqrt() for r in (gp, ex))
            dsd = (sd_gp - sd_ex).abs().max()
        print(f"{'':>5} phases along the rollout, GP against exact: mean off by up to {float(dm):.3f} rad, "
              f"sd by up to {float(dsd):.3f} rad")


if __name__ == "__main__":
    main()
