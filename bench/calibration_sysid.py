"""optuna (``swimgait calibrate``) beside ``mujoco.sysid`` (MuJoCo's Gauss-Newton system identification) on
the same logs, parameters and objective.

Run after ``python bench/calibration.py --target parametric --episodes 10``:
``python bench/calibration_sysid.py [--calibration runs/calibration-parametric-cmaes]``
(``pip install -e '.[sysid]'``: ``mujoco[sysid]``).

``mujoco.sysid.optimize`` (backend ``mujoco``: ``mujoco.minimize.least_squares``, a bounded Levenberg-
Marquardt/Gauss-Newton with finite-difference Jacobians) minimises the same weighted, noise-normalised
residual vector as the optuna search (``sim.discrepancy``; its sum of squares is the objective), computed
by the same batched replay (``sim.replay``: each finite-difference column is one more setting of one
batched ``mujoco.rollout`` per control period). ``mujoco.sysid``'s own rollout (``sysid_rollout``, with
``Parameter`` modifiers on the ``MjSpec``) cannot drive this swimmer: its servos' references, the
armature projection and the gust are set between control periods in Python (``sim.swimmer``), so the
residual function is ours and the optimiser and the confidence intervals (``calculate_intervals``) are
``mujoco.sysid``'s. The parameters are searched in units of their ranges (0..1). It starts from the source's
values, as the optuna search's first trial does. Prints the machine, the sizes, one table (estimates with
``mujoco.sysid``'s 95 % intervals, the truth, the held-out objective, simulator replays, wall time).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _machine import machine_line

from transfer.calibration import build_problem, load_calibration_config

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibration", type=Path, default=ROOT / "runs" / "calibration-parametric-cmaes")
    ap.add_argument("--max-iters", type=int, default=30)
    args = ap.parse_args()
    try:
        from mujoco import sysid
    except ImportError:
        raise SystemExit("mujoco.sysid needs the sysid extra: pip install -e '.[sysid]'") from None
    if not hasattr(sysid, "optimize"):
        raise SystemExit("mujoco.sysid is missing its dependencies: pip install -e '.[sysid]'")

    summary = json.loads((args.calibration / "summary.json").read_text())
    config = load_calibration_config(args.calibration / "config.yaml")
    logs = [Path(p) for p in json.loads((args.calibration / "identity.json").read_text())["logs"]]
    problem = build_problem(config, logs)
    names, low, high = problem.names, np.array(problem.low), np.array(problem.high)
    print(f"machine: {machine_line()}")
    print(f"sizes: {len(problem.train)} fitted and {len(problem.held_out)} held-out episodes of "
          f"{problem.train[0].length} periods ({', '.join(sorted({p.name for p in logs}))}); parameters "
          f"{', '.join(names)}")

    def values(u: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(names, low + u * (high - low), strict=True)}

    replays = {"n": 0}

    def residual_fn(x: np.ndarray, params: object) -> tuple[list[np.ndarray], None, None]:
        """``x``: `n` or `n x k` points in range units; the residuals `m` or `m x k` (one batched replay)."""
        pts = np.atleast_2d(np.asarray(x, dtype=np.float64).T).T if np.ndim(x) == 1 else np.asarray(x)
        pts = pts.reshape(len(names), -1)
        d = problem.evaluate([values(pts[:, j]) for j in range(pts.shape[1])])
        replays["n"] += pts.shape[1] * len(problem.train)
        r = d.residuals.T  # m x k
        return [r[:, 0] if np.ndim(x) == 1 else r], None, None

    start = problem.start()
    u0 = (np.array([start[n] for n in names]) - low) / (high - low)
    params = sysid.ParameterDict({
        n: sysid.Parameter(n, nominal=float(u0[i]), min_value=0.0, max_value=1.0)
        for i, n in enumerate(names)
    })
    t0 = time.perf_counter()
    opt, result = sysid.optimize(params, residual_fn, optimizer="mujoco", verbose=False,
                                 max_iters=args.max_iters)
    wall = time.perf_counter() - t0
    u = opt.as_vector()
    r_star, _, _ = residual_fn(u, opt)
    _, half = sysid.calculate_intervals(r_star, result.jac)
    estimate = values(u)
    half = np.asarray(half) * (high - low)
    held = problem.evaluate([start, estimate, summary["estimate"]], problem.held_out).per_episode.mean(axis=1)
    truth = problem.train[0].truth

    print()
    print("| parameter | true | source | optuna (CMA-ES) | error % | mujoco.sysid | 95 % interval "
          "| error % |")
    print("|---|---|---|---|---|---|---|---|")
    for i, n in enumerate(names):
        t = truth.get(n, float("nan"))
        o, s = summary["estimate"][n], estimate[n]
        print(f"| {n} | {t:.4g} | {start[n]:.4g} | {o:.4g} | {100 * (o - t) / t:+.1f} | {s:.4g} | "
              f"±{half[i]:.3g} | {100 * (s - t) / t:+.1f} |")
    print()
    print("| | optuna (CMA-ES) | mujoco.sysid |")
    print("|---|---|---|")
    print(f"| held-out objective (source {held[0]:.4g}) | {held[2]:.4g} | {held[1]:.4g} |")
    print(f"| held-out reduction | {100 * (1 - held[2] / held[0]):.1f} % | "
          f"{100 * (1 - held[1] / held[0]):.1f} % |")
    print(f"| simulator replays (episodes) | {summary['rollouts'] + summary['analysis_rollouts']} | "
          f"{replays['n']} |")
    print(f"| wall time, s | {summary['search_seconds'] + summary['analysis_seconds']:.0f} | {wall:.0f} |")


if __name__ == "__main__":
    main()
