"""Benchmark one full PILCO learning iteration (GP fit + policy optimisation) at swimmer sizes.

Run: ``python bench/bench_learning.py [--points 300] [--horizon 20] [--source auto|swimmer|synthetic]
[--max-iterations 100] [--threads N] [--task 1] [--seed 0] [--max-exact-points 300] [--n-inducing M]
[--inducing-iter K] [--body-state] [--no-phases] [--no-command-phases] [--steady]``.

Setup: the swimmer learner state (``S = 11``: three rates, three angles, depth, two flipper encoders, two
PLC oscillator phases; the angles and phases enter the GP and the policy as sin/cos, and the GP also sees
sin/cos of the two flippers' command phases, as a study's default ``learning.command_phases``:
``11 + 5 + 8 + 4 = 28`` inputs) and ``F = 8``
commands (two back flippers' PLC parameters); the synthetic stand-in has the body state only (``S = 7``).
Experience: ``points / horizon`` random-command episodes of ``horizon``
control periods from the MuJoCo source simulator (``sim.robots.make_source_robot``) or, when that cannot
be built (``--source auto``) or on request, from a synthetic robot with random smooth dynamics of the same
sizes (the output says which). One iteration is :meth:`transfer.pilco.PILCOLearner.iterate`: fit the
dynamics GP on all ``points`` transitions (exact GP: the default sparse threshold is 300 points;
``--max-exact-points 100 --n-inducing 100`` measures the FITC sparse GP with 100 pseudo-inputs), optimise
a 10-basis RBF policy with L-BFGS on the ``horizon``-step analytic rollout, then run one episode.
With ``--steady`` the learner starts from
``points - horizon`` transitions and runs one iteration first (its episode brings the data to ``points``);
the measured iteration is the second, as every iteration of a learning run after the first: its GP fit
warm-starts from the previous hyperparameters and its policy search continues from the previous policy.
Reported: fit seconds, optimisation seconds, L-BFGS evaluations, seconds per objective evaluation
(rollout forward + backward), and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch
from _machine import cpu_model

from sim.interface import CommandSpace, Robot, StateSpace, random_policy, run_episode
from sim.plc import plc_command_phases
from transfer.pilco import LearnerConfig, PILCOLearner, SaturatingLoss

SWIMMER_NAMES = ("roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "yaw", "depth")




class SyntheticSwimmer(Robot):
    """Random smooth dynamics with the swimmer's state and command sizes (no physics).

    ``rates' = 0.7 rates + 0.4 tanh(W [features(x), u_normalised] + b)`` (rad/s), angles integrate the
    new rates over the 1 s control period, depth drifts by ``0.05 tanh(w . z)`` m. Reset draws a small
    random initial state around depth 2 m.

    Args:
        seed: fixes the random dynamics (not the episodes).
    """

    name = "synthetic_swimmer"

    def __init__(self, seed: int = 0) -> None:
        self.state_space = StateSpace(SWIMMER_NAMES, ("rad/s",) * 3 + ("rad",) * 3 + ("m",), (3, 4, 5))
        names = tuple(f"{f}.{k}" for f in ("back_left", "back_right")
                      for k in ("amplitude", "frequency", "phase", "offset"))
        low = np.tile([0.0, 0.0, -np.pi, -1.0], 2)
        high = np.tile([1.0, 3.0, np.pi, 1.0], 2)
        self.command_space = CommandSpace(names, low, high)
        self.control_period = 1.0
        g = np.random.default_rng(seed)
        n_in = 4 + 6 + 8  # rates + depth, sin/cos of 3 angles, 8 commands
        self._W = g.normal(0.0, 0.6, size=(4, n_in))
        self._b = g.normal(0.0, 0.2, size=4)
        self._rng = np.random.default_rng(0)
        self._x = np.zeros(7)

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean `7` and covariance `7 x 7` of the reset state."""
        mean = np.zeros(7)
        mean[6] = 2.0
        return mean, np.diag([1e-4] * 3 + [1e-3] * 3 + [1e-3])

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Draw the initial state; ``seed`` fixes it."""
        self._rng = np.random.default_rng(seed)
        mean, cov = self.initial_state_distribution()
        self._x = self._rng.multivariate_normal(mean, cov)
        return self._x.copy()

    def step(self, command: np.ndarray) -> np.ndarray:
        """Advance one 1 s control period."""
        x = self._x
        cs = self.command_space
        un = 2.0 * (np.asarray(command) - cs.low) / (cs.high - cs.low) - 1.0
        z = np.concatenate([x[:3], [x[6] - 2.0], np.sin(x[3:6]), np.cos(x[3:6]), un])
        h = np.tanh(self._W @ z + self._b)
        rates = 0.7 * x[:3] + 0.4 * h[:3]
        new = np.concatenate([rates, x[3:6] + rates, [x[6] + 0.05 * h[3]]])
        self._x = new + self._rng.normal(0.0, 0.01, size=7)
        return self._x.copy()


def make_robot(source: str, encoders: bool = True, phases: bool = True) -> tuple[Robot, str]:
    """The swimmer simulator (``encoders``, ``phases``: with the flipper encoders, the PLC oscillator
    phases in its state), or the synthetic stand-in; returns the robot and a description."""
    if source in ("auto", "swimmer"):
        try:
            from sim.robots import make_source_robot

            return (make_source_robot(encoders_in_state=encoders, phases_in_state=phases),
                    "MuJoCo swimmer source simulator (sim.robots.make_source_robot)")
        except Exception as exc:  # noqa: BLE001 - any failure to build the simulator means: fall back
            if source == "swimmer":
                raise
            why = f"{type(exc).__name__}: {exc}"
            return SyntheticSwimmer(), f"synthetic random smooth dynamics (swimmer unavailable: {why})"
    return SyntheticSwimmer(), "synthetic random smooth dynamics (requested)"


def task_loss(robot: Robot, task: int) -> SaturatingLoss:
    """The paper task ``task`` as a loss on the robot's state."""
    from sim.tasks import get_task

    return SaturatingLoss.from_task(get_task(task), robot.state_space)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=300, help="training transitions (multiple of horizon)")
    ap.add_argument("--horizon", type=int, default=20, help="T, control periods")
    ap.add_argument("--source", choices=("auto", "swimmer", "synthetic"), default="auto")
    ap.add_argument("--max-iterations", type=int, default=LearnerConfig().max_iterations,
                    help="L-BFGS iterations of the policy search")
    ap.add_argument("--max-seconds", type=float, default=1800.0, help="policy search wall-clock budget, s")
    ap.add_argument("--n-basis", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--task", type=int, default=1, help="paper task number for the loss")
    ap.add_argument("--body-state", action="store_true", help="swimmer state without the flipper encoders")
    ap.add_argument("--no-phases", action="store_true",
                    help="swimmer state without the PLC oscillator phases (not Markov; for comparison)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-exact-points", type=int, default=None, help="GP: FITC above this many points")
    ap.add_argument("--n-inducing", type=int, default=None, help="GP: FITC pseudo-inputs")
    ap.add_argument("--inducing-iter", type=int, default=None, help="GP: L-BFGS iterations, pseudo-inputs")
    ap.add_argument("--no-command-phases", action="store_true",
                    help="GP without the flippers' command phases (a study's learning.command_phases: false)")
    ap.add_argument("--steady", action="store_true",
                    help="measure a learner's second iteration (GP fit warm-started, policy continued), "
                         "as in a learning run, instead of a fresh learner's first")
    args = ap.parse_args()
    gp_options = {k: v for k, v in (("max_exact_points", args.max_exact_points),
                                    ("n_inducing", args.n_inducing),
                                    ("inducing_iter", args.inducing_iter)) if v is not None}
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"machine: {cpu_model()}; {os.cpu_count()} logical CPUs; load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"python {platform.python_version()} on {platform.platform()}; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; numpy {np.__version__}")

    robot, description = make_robot(args.source, encoders=not args.body_state, phases=not args.no_phases)
    print(f"data source: {description}")
    n_episodes = max(1, args.points // args.horizon)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    episodes = [run_episode(robot, random_policy(robot.command_space, rng), args.horizon, seed=args.seed + i)
                for i in range(n_episodes)]
    sim_s = time.perf_counter() - t0
    n = sum(ep.length for ep in episodes)
    S, F = robot.state_space.dim, robot.command_space.dim
    A = len(robot.state_space.angle_indices)
    encoders = tuple(n for n in robot.state_space.names if n.endswith("_encoder"))  # a study's defaults
    if encoders and "command_phases" not in gp_options and not args.no_command_phases:
        gp_options["command_phases"] = plc_command_phases(robot.command_space, robot.control_period)
    n_gp = S + A + F + 2 * len(gp_options.get("command_phases", ()))
    print(f"sizes: S = {S} ({A} angles), F = {F}, GP inputs {n_gp}, policy inputs {S + A}, "
          f"n = {n} transitions from {n_episodes} episodes ({sim_s:.1f} s to simulate), T = {args.horizon}, "
          f"{args.n_basis} RBF basis functions")
    config = LearnerConfig(horizon=args.horizon, n_basis=args.n_basis, max_iterations=args.max_iterations,
                           max_seconds=args.max_seconds, gp_options=gp_options,
                           process_noise=encoders or False)
    learner = PILCOLearner(robot, task_loss(robot, args.task), config=config, seed=args.seed,
                           initial_experience=episodes[:-1] if args.steady else episodes)
    if args.steady:  # one iteration at n - T first: its episode brings the data to n, its GP warm-starts
        t0 = time.perf_counter()
        first = learner.iterate()
        print(f"first iteration (n = {first.n_data}, cold GP fit): {time.perf_counter() - t0:.2f} s "
              f"(fit {first.fit_seconds:.2f} s, {first.optimiser['n_evaluations']} evaluations in "
              f"{first.optimise_seconds:.2f} s); measured: the next one")
    t0 = time.perf_counter()
    rec = learner.iterate()
    total = time.perf_counter() - t0
    opt = rec.optimiser
    per_eval = rec.optimise_seconds / max(1, opt["n_evaluations"])
    sparse = learner.model.sparse
    m = learner.model.inducing.shape[0] if sparse else rec.n_data
    print(f"GP: {f'FITC sparse, m = {m} pseudo-inputs' if sparse else 'exact'} on {rec.n_data} points"
          f"{' (warm-started fit)' if args.steady else ''}")
    print(f"fit        {rec.fit_seconds:8.2f} s")
    print(f"optimise   {rec.optimise_seconds:8.2f} s  ({opt['n_evaluations']} objective evaluations, "
          f"{per_eval:.3f} s each = T-step rollout forward + backward; stopped by clock: "
          f"{opt['stopped_by_clock']})")
    print(f"iteration  {total:8.2f} s  (fit + optimise + one {args.horizon}-period episode)")
    print(f"objective  J {opt['initial_objective']} -> {rec.predicted_loss}; "
          f"episode loss {rec.episode_loss:.3f}")
    print(json.dumps({
        "source": "synthetic" if isinstance(robot, SyntheticSwimmer) else "swimmer",
        "n": rec.n_data, "T": args.horizon, "threads": torch.get_num_threads(), "fit_s": rec.fit_seconds,
        "optimise_s": rec.optimise_seconds, "evaluations": opt["n_evaluations"], "per_eval_s": per_eval,
        "iteration_s": total, "sparse": sparse, "centres": m, "steady": args.steady,
    }))


if __name__ == "__main__":
    main()
