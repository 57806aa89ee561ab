"""Calibrating the source simulator from logs of a target profile: accuracy, held-out error, speed.

Run: ``python bench/calibration.py --target parametric [--sampler tpe] [--trials 300] [-o DIR] [--fresh]``.

It records ``--episodes`` random-command episodes of ``--length`` control periods on the target (seeded;
``swimgait collect``), holds ``--held-out`` of them out, and fits the six parameters of
``calibrations/six.yaml`` (or ``--config``) with ``swimgait calibrate``'s engine, in this process (one
core). It prints the machine, the sizes, the wall time, the replays per second, the recovery table
(estimate against the true value the simulated target's logs record) and the report's warnings.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from _machine import machine_line

from transfer.calibration import collect_logs, load_calibration_config, parameter_table
from transfer.calibration._run import calibrate

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="parametric", help="target profile the logs come from")
    ap.add_argument("--config", type=Path, default=ROOT / "calibrations" / "six.yaml")
    ap.add_argument("--episodes", type=int, default=12, help="logged episodes (training + held out)")
    ap.add_argument("--held-out", type=int, default=2)
    ap.add_argument("--length", type=int, default=20, help="control periods (1 s) per episode")
    ap.add_argument("--seed", type=int, default=0, help="seed of the logged episodes")
    ap.add_argument("--sampler", choices=["tpe", "cmaes"], default=None, help="overrides the config's")
    ap.add_argument("--trials", type=int, default=None, help="overrides the config's budget")
    ap.add_argument("--shooting-horizon", type=int, default=None)
    ap.add_argument("-o", "--output", type=Path, default=None, help="calibration directory (default: runs/)")
    ap.add_argument("--fresh", action="store_true", help="delete the output directory first")
    args = ap.parse_args()

    print(f"machine: {machine_line()}")
    config = load_calibration_config(args.config)
    search = config.search.model_copy(
        update={k: v for k, v in (("sampler", args.sampler), ("trials", args.trials)) if v is not None}
    )
    objective = config.objective.model_copy(update={"shooting_horizon": args.shooting_horizon})
    config = config.model_copy(update={"search": search, "held_out": args.held_out, "objective": objective})
    out = args.output or ROOT / "runs" / f"calibration-{args.target}-{config.search.sampler}"
    logs = out.parent / f"{out.name}-logs"
    if args.fresh:
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(logs, ignore_errors=True)
    t0 = time.perf_counter()
    if not (logs / "episodes.parquet").exists():
        collect_logs(args.target, args.episodes, logs, length=args.length, seed=args.seed)
    collect_s = time.perf_counter() - t0
    print(
        f"sizes: {args.episodes} episodes x {args.length} periods of 1 s on target {args.target!r} "
        f"({args.episodes - args.held_out} fitted, {args.held_out} held out); {len(config.parameters)} "
        f"parameters; sampler {config.search.sampler}, {config.search.trials} trials in batches of "
        f"{config.search.batch_size}; shooting horizon {config.objective.shooting_horizon}"
    )
    t1 = time.perf_counter()
    result = calibrate(logs, config, out, progress=False)
    wall = time.perf_counter() - t1
    s = result.summary
    print(
        f"collect: {collect_s:.1f} s; calibrate: {wall:.1f} s wall (search {s['search_seconds']:.1f} s, "
        f"analysis {s['analysis_seconds']:.1f} s){' (resumed)' if result.resumed else ''}"
    )
    print(
        f"replays: {s['rollouts']} in the search ({s['rollouts_per_second']:.1f}/s, "
        f"{s['realtime_factor']:.0f}x real time), {s['analysis_rollouts']} in the analysis"
    )
    print(
        f"objective: training {s['train_before']:.4g} -> {s['best_value']:.4g}; held out "
        f"{s['heldout_before']:.4g} -> {s['heldout_after']:.4g} "
        f"({100 * s['heldout_reduction']:.1f} % lower)"
    )
    table = parameter_table(result.problem, result.analysis)
    cols = [
        c
        for c in (
            "parameter",
            "source",
            "true",
            "estimate",
            "error_pct",
            "sd_curvature",
            "rise",
            "identifiable",
        )
        if c in table.columns
    ]
    print(table[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    for w in s["warnings"]:
        print(f"warning: {w}")
    print(f"report: {result.paths['report']}")


if __name__ == "__main__":
    main()
