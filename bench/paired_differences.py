"""Each setup against tabula rasa, paired over seeds: the table a transfer study's answer needs.

Run: ``python bench/paired_differences.py RESULTS [--baseline REAL-RAND/RAND] [--resamples 20000]``.

Reads ``RESULTS/records.parquet`` (a finished or merged study; its units need not be there) and prints
three Markdown tables of the target runs' episode losses (the task's loss summed over the episode, as
Table I's), each setup minus the baseline, paired by seed, with a 95 % percentile bootstrap interval over
the seeds (``transfer.report.bootstrap_ci``, the report's own, ``--resamples`` resamples, seeded):

- the task-averaged mean over all learning iterations (Table I's mean), with on how many seeds the setup
  is below the baseline and each seed's difference;
- the same per task;
- the task-averaged mean over the first three and over the last three iterations: where a difference
  comes from (a better start, or a better end).

``swimgait table`` gives the interval over (task, seed) pairs and P(beats tabula rasa); this one resamples
whole seeds, the unit that is drawn at random (the tasks of one seed share its random episodes and
simulated runs). With 5 seeds the interval is coarse: read it beside the per-seed values.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from transfer.report import bootstrap_ci
from transfer.study import PAPER_SETUPS


def per_seed(records: pd.DataFrame, first: int = 1, last: int | None = None) -> pd.DataFrame:
    """Mean target episode loss of learning iterations ``first..last`` per (setup, task, seed).

    Returns:
        A frame indexed by (setup, task) with one column per seed.
    """
    r = records[(records.kind == "target") & (records.phase == "learning") & (records.iteration >= first)]
    if last is not None:
        r = r[r.iteration <= last]
    return r.groupby(["setup", "task", "seed"]).episode_loss.mean().unstack("seed")


def _cell(d: np.ndarray, resamples: int) -> str:
    lo, hi = bootstrap_ci(d, n_boot=resamples)
    mark = "**" if hi < 0 or lo > 0 else ""
    return f"{mark}{d.mean():+.2f} [{lo:+.2f}, {hi:+.2f}]{mark}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path)
    parser.add_argument("--baseline", default="REAL-RAND/RAND")
    parser.add_argument("--resamples", type=int, default=20000)
    args = parser.parse_args()
    records = pd.read_parquet(args.results / "records.parquet")
    full = per_seed(records)
    present = set(full.index.get_level_values("setup"))
    if args.baseline not in present:
        raise SystemExit(f"{args.results}: no target runs of the baseline {args.baseline!r}; "
                         f"setups: {sorted(present)}")
    paper = ["/".join(pair) for pair in PAPER_SETUPS]  # the paper's rows first, in its order
    setups = [s for s in paper + sorted(present - set(paper)) if s in present and s != args.baseline]
    tasks = [int(t) for t in sorted(set(full.index.get_level_values("task")))]
    seeds = [int(s) for s in full.columns]
    print(f"{args.results}: seeds {seeds}, tasks {tasks}; minus {args.baseline}, 95 % bootstrap CI over "
          f"seeds ({args.resamples} resamples); bold: the interval excludes 0\n")

    averaged = full.groupby("setup").mean()
    base = averaged.loc[args.baseline].to_numpy()
    print(f"| setup | mean loss | minus {args.baseline} | below it | per seed |\n|---|---|---|---|---|")
    print(f"| {args.baseline} | {base.mean():.2f} | - | - | - |")
    for s in setups:
        d = averaged.loc[s].to_numpy() - base
        print(f"| {s} | {averaged.loc[s].mean():.2f} | {_cell(d, args.resamples)} | "
              f"{int((d < 0).sum())} of {len(d)} | " + " / ".join(f"{v:+.2f}" for v in d) + " |")

    print("\nper task, mean over the learning iterations, minus the baseline ("
          + ", ".join(f"task {t}: {full.loc[(args.baseline, t)].mean():.2f}" for t in tasks) + ")\n")
    print("| setup | " + " | ".join(f"task {t}" for t in tasks) + " |\n|---" * 1 + "|---" * len(tasks) + "|")
    for s in setups:
        cells = [_cell(full.loc[(s, t)].to_numpy() - full.loc[(args.baseline, t)].to_numpy(),
                       args.resamples) for t in tasks]
        print(f"| {s} | " + " | ".join(cells) + " |")

    n_iter = int(records[(records.kind == "target") & (records.phase == "learning")].iteration.max())
    for name, first, last in (("first three", 1, 3), ("last three", n_iter - 2, n_iter)):
        part = per_seed(records, first, last).groupby("setup").mean()
        b = part.loc[args.baseline].to_numpy()
        print(f"\n{name} iterations ({first}-{last}), task-averaged; {args.baseline} {b.mean():.2f}\n")
        print(f"| setup | mean loss | minus {args.baseline} |\n|---|---|---|")
        for s in setups:
            cell = _cell(part.loc[s].to_numpy() - b, args.resamples)
            print(f"| {s} | {part.loc[s].mean():.2f} | {cell} |")


if __name__ == "__main__":
    main()
