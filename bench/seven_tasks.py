"""All seven tasks learned tabula rasa, on the source simulator and on the default ``real`` target: pass
rates of each task's criterion per learning iteration, with 95 % Wilson intervals.

Runs ``studies/seven_tasks.yaml`` twice through the study engine (so it is resumable: run it again after a
kill and it continues), once with the source simulator as the robot (profile ``identical``) and once on the
``real`` target, then writes ``pass_rates.csv`` (task, iteration, robot, n, passed, rate, lo, hi, and the
run criterion ``learned`` on each task's last iteration), ``success.csv`` (every run and iteration with the
criterion margins), ``outcomes.csv`` (why each run learned or not: ``transfer.report.run_outcomes``),
``calibration.csv`` (each learning episode's largest |z| per angle:
``transfer.report.prediction_calibration``) and ``pass_rates.png`` into ``--output``.

A run "learned" its task when its last iteration's episode meets the task's criterion
(``sim.tasks.Task.success``: every targeted angle within 20 degrees over the last 3 s, or the mean rate
within 30 % over the second half) and the mean loss of its last three iterations is at most half of its
random episodes' mean, both in the task's own loss (``sim.tasks.Task.loss``), whatever loss the learner
optimises (``learning.loss_width`` shapes it).

    python bench/seven_tasks.py [--seeds 12 | --seeds 4-15] [--tasks 1 2 3 4 5 6 7] [--robots source real]
    nohup python bench/seven_tasks.py > seven_tasks.log 2>&1 &      # in the background; resumable

The whole protocol (7 tasks x 12 seeds x 2 robots = 168 learning runs of 5-10 min on one core) outlasts a
working session, so it can run in slices, each its own resumable study, and the slices' tables merge into
one set of pass rates (a unit's result does not depend on the other tasks in its study):

    python bench/seven_tasks.py --tasks 1 --output results/seven-tasks/task1
    python bench/seven_tasks.py --tasks 2 3 --output results/seven-tasks/task2-3
    python bench/seven_tasks.py --merge results/seven-tasks/task1 results/seven-tasks/task2-3 \
        --output results/seven-tasks

Units another results directory already computed (the tabula rasa units of a ``studies/table1.yaml`` run
on tasks 1, 3, 4, 6 are this bench's units on ``real``: the same learner and seeds) are copied, not run:

    python bench/seven_tasks.py --tasks 3 --robots real --reuse results/table1-slices/seed4

A learner change is judged against the adopted learner on the same seeds, paired (``transfer.report.
compare_learners``: runs learned, criterion met in the last three iterations, the misses' outcomes, the
seeds only one learned, and the fit + search seconds of their records):

    python bench/seven_tasks.py --compare results/seven-tasks/tuning-loss-width/width1 \
        results/seven-tasks/tuning-hold-rate/hold10
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

from transfer.plots import plot_pass_rates  # noqa: E402
from transfer.report import (  # noqa: E402
    RUN_OUTCOMES,
    compare_learners,
    pass_rates,
    prediction_calibration,
    run_outcomes,
    task_success,
)
from transfer.study import load_study, run_study  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROFILE = {"source": "identical", "real": "real"}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--seeds", default=None, help="seeds per task: N (0..N-1) or A-B (A..B); default: the study's (4-15)"
    )
    parser.add_argument("--tasks", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7])
    parser.add_argument("--robots", nargs="+", default=["source", "real"], choices=sorted(PROFILE))
    parser.add_argument("--workers", type=int, default=2, help="learning runs at once")
    parser.add_argument("--output", type=Path, default=ROOT / "results" / "seven-tasks")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="extra study override k=v")
    parser.add_argument("--reuse", type=Path, nargs="+", default=[], metavar="RESULTS",
                        help="results directories whose finished units with the same computation are copied "
                             "in (e.g. a studies/table1.yaml run: its tabula rasa units are this bench's "
                             "units on `real`)")
    parser.add_argument("--merge", type=Path, nargs="+", default=None, metavar="SLICE",
                        help="run nothing: merge the tables of these slice outputs into --output")
    parser.add_argument("--compare", type=Path, nargs=2, default=None, metavar=("A", "B"),
                        help="run nothing: compare two finished outputs of this bench, paired")
    args = parser.parse_args()
    if args.compare is not None:
        compare(*args.compare)
        return
    if args.merge is not None:
        merge(args.merge, args.output)
        return
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}", flush=True)
    from transfer.study import parse_override

    extra = dict(parse_override(s) for s in args.sets)
    seeds: int | list[int] | None = None
    if args.seeds is not None and "-" in args.seeds:
        first, last = (int(v) for v in args.seeds.split("-"))
        seeds = list(range(first, last + 1))
    elif args.seeds is not None:
        seeds = int(args.seeds)
    successes = []
    calibrations = []
    for robot in args.robots:
        out = args.output / robot
        study = load_study(
            ROOT / "studies" / "seven_tasks.yaml",
            overrides={
                "output": str(out),
                **({} if seeds is None else {"seeds": seeds}),
                "tasks": args.tasks,
                "executor.workers": args.workers,
                "target.profile": PROFILE[robot],
                **extra,
            },
        )
        started = time.time()
        run = run_study(study, progress=False, reuse=args.reuse)
        print(
            f"{robot}: {len(run.completed)} units run, {len(run.skipped)} already finished "
            f"({len(run.reused)} copied from --reuse), "
            f"{time.time() - started:.0f} s -> {out}",
            flush=True,
        )
        successes.append(task_success(out).assign(robot=robot))
        calibrations.append(prediction_calibration(out).assign(robot=robot))
    summarise(pd.concat(successes, ignore_index=True), pd.concat(calibrations, ignore_index=True),
              args.output)


def merge(slices: list[Path], output: Path) -> None:
    """Merges the ``success.csv`` and ``calibration.csv`` of slice outputs (each a run of this bench on
    some tasks) into ``output``'s tables and figure; a (robot, task, seed) in two slices is an error."""
    success, z = [], []
    for folder in slices:
        for name, into in (("success.csv", success), ("calibration.csv", z)):
            path = folder / name
            if not path.exists():
                raise SystemExit(f"{path}: not found (a slice is a finished output of this bench)")
            into.append(pd.read_csv(path))
    success_all = pd.concat(success, ignore_index=True)
    runs = success_all.drop_duplicates(["robot", "task", "seed", "iteration"])
    if len(runs) != len(success_all):
        twice = success_all[success_all.duplicated(["robot", "task", "seed", "iteration"], keep=False)]
        first = twice.iloc[0]
        raise SystemExit(f"robot {first['robot']}, task {first['task']}, seed {first['seed']} is in more "
                         "than one slice: merge slices of disjoint tasks or seeds")
    print(f"merging {len(slices)} slices: {success_all.groupby(['robot', 'task', 'seed']).ngroups} runs")
    summarise(success_all, pd.concat(z, ignore_index=True), output)


def compare(a: Path, b: Path) -> None:
    """Prints :func:`transfer.report.compare_learners` of two finished outputs (``success.csv``) and the
    fit + search seconds of each one's runs per robot (every study's ``records.parquet`` under it, not the
    units' own, its robot read off the folder it lies in, ``source`` or ``real``)."""
    tables = []
    for folder in (a, b):
        path = folder / "success.csv"
        if not path.exists():
            raise SystemExit(f"{path}: not found (compare finished outputs of this bench)")
        tables.append(pd.read_csv(path))
    try:
        table = compare_learners(*tables)
    except ValueError as err:
        raise SystemExit(f"cannot compare {a} with {b}: {err}") from None
    print(f"A: {a}\nB: {b}\n")
    print(table.to_string(index=False))
    print("\nfit + search seconds of the learning iterations (from records.parquet), per robot:")
    for name, folder in (("A", a), ("B", b)):
        seconds: dict[str, float] = {}
        for path in sorted(folder.glob("**/records.parquet")):
            if "units" in path.relative_to(folder).parts:
                continue  # a unit's own records: its study's records.parquet holds them too
            robot = next((p for p in reversed(path.relative_to(folder).parts[:-1]) if p in PROFILE), "?")
            r = pd.read_parquet(path, columns=["phase", "fit_seconds", "optimise_seconds"])
            r = r[r["phase"] != "bootstrap"]
            seconds[robot] = seconds.get(robot, 0.0) + float((r["fit_seconds"] + r["optimise_seconds"]).sum())
        print(f"  {name}: " + (", ".join(f"{k} {v:.0f} s" for k, v in seconds.items()) or "no records"))


def summarise(success: pd.DataFrame, z: pd.DataFrame, output: Path) -> None:
    """Writes ``pass_rates.csv``, ``success.csv``, ``outcomes.csv``, ``calibration.csv`` and
    ``pass_rates.png`` into ``output`` from every run's per-iteration success rows (``robot`` column) and
    every learning episode's largest |z|, and prints the summary."""
    by_robot = [g.sort_values(["task", "seed", "iteration"], kind="stable", ignore_index=True)
                for _, g in success.groupby("robot", sort=False)]  # robots in the order they ran
    success = pd.concat(by_robot, ignore_index=True)
    rates = pd.concat([pass_rates(g).assign(robot=g["robot"].iloc[0]) for g in by_robot], ignore_index=True)
    output.mkdir(parents=True, exist_ok=True)
    rates.to_csv(output / "pass_rates.csv", index=False)
    success.to_csv(output / "success.csv", index=False)
    outcomes = pd.concat([run_outcomes(g).assign(robot=g["robot"].iloc[0]) for g in by_robot if len(g)],
                         ignore_index=True)
    outcomes.to_csv(output / "outcomes.csv", index=False)
    z.to_csv(output / "calibration.csv", index=False)
    plot_pass_rates(
        rates,
        output / "pass_rates.png",
        title="Tabula rasa, two back flippers: pass rate "
        "of each task's criterion over seeds (95 % Wilson band)",
    )
    last = rates.dropna(subset=["learned"])
    print("\nper task, after the last iteration (learned = criterion met and loss halved):")
    for r in last.itertuples(index=False):
        print(
            f"  {r.robot:6s} task {r.task}: criterion {r.passed}/{r.n}, learned {r.learned:.2f} "
            f"(95 % Wilson {r.learned_lo:.2f}-{r.learned_hi:.2f})"
        )
    print("\nwhy runs did not learn (runs per outcome; transfer.report.RUN_OUTCOMES):")
    counts = outcomes.groupby(["robot", "task", "outcome"]).size().unstack(fill_value=0)
    print(counts.to_string())
    for key, meaning in RUN_OUTCOMES.items():
        print(f"  {key}: {meaning}")
    if len(z):
        print("\nthe model's calibration: share of learning episodes whose largest |z| of each angle against "
              "the search's predicted marginals is at most 3 (goal: 0.9)")
        print(z.groupby(["robot", "angle"])["max_abs_z"].agg(
            median="median", within_3=lambda v: float((v <= 3).mean()), episodes="size").round(2).to_string())
    print(f"written: {output / 'pass_rates.csv'}, {output / 'outcomes.csv'}, {output / 'pass_rates.png'}")


if __name__ == "__main__":
    main()
