"""Benchmark the dynamics-GP fit (``GPDynamicsModel.fit``) against the number of transitions.

Run: ``python bench/bench_gp_fit.py [--sizes 100 300 600] [--source auto|swimmer|synthetic] [--threads 1]
[--botorch-max 300] [--seed 0]``.

Swimmer sizes (``S = 9``: 7 body entries with 3 angles, 2 flipper encoders; ``F = 8``: 20 GP inputs,
9 outputs), random-command episodes of
``--horizon`` periods (the MuJoCo source simulator, or the synthetic stand-in of ``bench_learning.py``).
For each ``n``, in one process (ratios are comparable even on busy shared cores):

* ``botorch``: the original fit (``fitter="botorch"``: botorch's batched L-BFGS-B on gpytorch's exact
  marginal likelihood + hypCurb penalty), cold start; only for ``n <= --botorch-max`` (it is slow);
* ``direct cold``: the default fit (scipy L-BFGS-B per output, analytic gradients), pilco's initialisation;
* ``direct warm``: the default fit warm-started from a model fitted on the first ``n - horizon``
  transitions, as :class:`transfer.pilco.PILCOLearner` refits each iteration after one new episode (past
  ``300 + horizon`` points the previous model is sparse too, and its pseudo-inputs start the FITC fit).

Reported per row: total fit seconds, of which the FITC pseudo-input optimisation (``n > 300``), the
hyperparameter L-BFGS evaluations (summed over outputs; botorch's batched evaluations cover all outputs)
and the penalised negative log marginal likelihood per point (summed over outputs; lower is better), and
the FITC negative log marginal likelihood the pseudo-inputs reached (scaled units; lower is better).
The first fit in the process also pays the one-off scipy / gpytorch imports; a warm-up fit excludes them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_learning import cpu_model, make_robot  # noqa: E402

from dynamics_models import GPDynamicsModel  # noqa: E402
from sim.interface import random_policy, run_episode  # noqa: E402


def timed_fit(robot, episodes, *, init=None, **options) -> dict:
    """Fit a fresh model; returns seconds (total and FITC part), evaluations and loss per point."""
    model = GPDynamicsModel(robot.state_space, robot.command_space.dim, **options)
    fitc = [0.0]
    inner = model._fit_inducing

    def fit_inducing(*a, **k):
        t = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            fitc[0] += time.perf_counter() - t

    model._fit_inducing = fit_inducing  # instance attribute: times the pseudo-input optimisation only
    t0 = time.perf_counter()
    model.fit(episodes, init=init)
    total = time.perf_counter() - t0
    attempts = [s for s in model.fit_log if "hyperparameter attempt" in s]
    loss = float(re.search(r"loss/point (\S+)", attempts[-1]).group(1))
    evals = sum(int(m.group(1)) for s in attempts if (m := re.search(r"\((\d+) evaluations\)", s)))
    fitc_log = [s for s in model.fit_log if "FITC NLML" in s]
    fitc_nlml = float(re.search(r"-> (\S+) with", fitc_log[-1]).group(1)) if fitc_log else None
    return {"model": model, "fit_s": total, "fitc_s": fitc[0], "attempts": len(attempts),
            "evaluations": evals or None, "loss_per_point": loss, "fitc_nlml": fitc_nlml}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 600])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--source", choices=("auto", "swimmer", "synthetic"), default="auto")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--botorch-max", type=int, default=300, help="run the botorch fit only up to this n")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {cpu_model()}; {os.cpu_count()} logical CPUs; load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    robot, description = make_robot(args.source)
    print(f"data source: {description}")
    rng = np.random.default_rng(args.seed)
    n_eps = max(args.sizes) // args.horizon
    episodes = [run_episode(robot, random_policy(robot.command_space, rng), args.horizon, seed=args.seed + i)
                for i in range(n_eps)]
    timed_fit(robot, episodes[:2], seed=args.seed)  # warm-up: imports
    timed_fit(robot, episodes[:2], seed=args.seed, fitter="botorch")
    rows = []
    print(f"{'n':>5} {'fit':<12} {'total s':>9} {'FITC s':>8} {'evals':>6} {'loss/pt':>10} {'FITC NLML':>11}")
    for n in args.sizes:
        k = n // args.horizon
        eps = episodes[:k]
        runs = []
        if n <= args.botorch_max:
            runs.append(("botorch", timed_fit(robot, eps, seed=args.seed, fitter="botorch")))
        runs.append(("direct cold", timed_fit(robot, eps, seed=args.seed)))
        if k > 1:
            prev = timed_fit(robot, eps[:-1], seed=args.seed + 1)["model"]
            runs.append(("direct warm", timed_fit(robot, eps, seed=args.seed, init=prev)))
        for name, r in runs:
            fitc = "-" if r["fitc_nlml"] is None else f"{r['fitc_nlml']:.6g}"
            print(f"{n:>5} {name:<12} {r['fit_s']:9.2f} {r['fitc_s']:8.2f} {r['evaluations'] or '-':>6} "
                  f"{r['loss_per_point']:10.4g} {fitc:>11}", flush=True)
            rows.append({"n": n, "fit": name, **{k2: v for k2, v in r.items() if k2 != "model"}})
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
