"""Continue a finished learning run from its checkpoint: more iterations, or another search budget.

Run: ``python bench/continue_unit.py UNIT_DIR [--iterations N] [--budget ITERATIONSxRESTARTS ...]``.

``UNIT_DIR`` is a target unit of a results directory (``RESULTS/units/target_<SETUP>_task<T>_seed<S>``,
with its ``learner.ckpt``); the study is ``RESULTS/study.yaml``, so the robot is the one the run drove
(its target profile and held command entries). Nothing in the results directory is written.

- Without ``--budget``: ``--iterations`` more iterations with the run's own settings, printing each
  episode's loss and the search's predicted loss. Is a run at iteration 10 cut off or levelled off?
- With ``--budget``: for each budget, one more iteration from the same checkpoint with that many L-BFGS
  iterations per start and that many restarts (``20x2`` is the seven tasks' learner, ``100x0`` one long
  start). Is the last search limited by its budget? The restarts' level (``restart_level``) still applies.

Both are seeded as the run was, so a repeat prints the same figures. Example (task 6 on ``real``, seed 8):
``python bench/continue_unit.py results/.../real/units/target_REAL-RAND__RAND_task6_seed8 --budget 20x2
100x0``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from transfer.study import study_from_yaml  # noqa: E402
from transfer.study._worker import build_target_robot, learners_robot, load_learner  # noqa: E402


def budget(text: str) -> tuple[int, int]:
    """``'20x2'`` -> (20 L-BFGS iterations per start, 2 restarts)."""
    try:
        iterations, restarts = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a budget is ITERATIONSxRESTARTS, e.g. 20x2 or 100x0 (got {text!r})") from None
    if iterations < 1 or restarts < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: at least 1 iteration and 0 restarts")
    return iterations, restarts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("unit", type=Path, help="a target unit's folder, with its learner.ckpt")
    parser.add_argument("--iterations", type=int, default=5, help="more iterations (without --budget)")
    parser.add_argument("--budget", type=budget, nargs="+", help="ITERATIONSxRESTARTS, one iteration each")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    checkpoint = args.unit / "learner.ckpt"
    study_file = args.unit.parent.parent / "study.yaml"
    for path in (checkpoint, study_file):
        if not path.is_file():
            sys.exit(f"{path} is missing: UNIT must be RESULTS/units/<a target unit> of a finished run")
    name = args.unit.name
    if not name.startswith("target_") or "_task" not in name:
        sys.exit(f"{name}: not a target unit (target_<SETUP>_task<T>_seed<S>)")
    setup, rest = name[len("target_"):].rsplit("_task", 1)
    if setup.count("__") > 1:
        sys.exit(f"{name}: setups with a GP prior mean are not supported (the checkpoint lacks the prior)")
    task = int(rest.split("_")[0])
    study = study_from_yaml(study_file.read_text(), source=str(study_file), check_output=False)

    def learner():
        robot = learners_robot(build_target_robot(study, task=task), study, task)
        return load_learner(checkpoint, robot)

    if args.budget is None:
        run = learner()
        for _ in range(args.iterations):
            t0 = time.perf_counter()
            rec = run.iterate()
            print(f"{name} iteration {rec.iteration}: loss {rec.episode_loss:.3f}, predicted "
                  f"{rec.predicted_loss:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
        return
    for iterations, restarts in args.budget:
        run = learner()
        run.config = run.config.model_copy(update={"max_iterations": iterations, "restarts": restarts})
        t0 = time.perf_counter()
        rec = run.iterate()
        starts = ", ".join(f"{v:.3f}" for v in run.last_optimisation.start_objectives)
        print(f"{name} budget {iterations}x(1+{restarts}), iteration {rec.iteration}: loss "
              f"{rec.episode_loss:.3f}, predicted {rec.predicted_loss:.3f}, start objectives [{starts}] "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
