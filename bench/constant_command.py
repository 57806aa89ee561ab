"""What a learning run's model predicts for constant commands, beside the policy its search returned.

Run: ``python bench/constant_command.py RESULTS UNIT [--command A f phi b ...] [--roll-torque 1 -1 0]``.

Loads the unit's checkpoint (``RESULTS/units/UNIT/learner.ckpt``, the state after its last finished
iteration), refits its GP on the experience it holds (the fit the next iteration would make), and prints
the predicted cumulative loss J of the current policy and of constant commands: each ``--command`` (one PLC
vector per flipper, in the command space's order) and each ``--roll-torque`` (both back flippers at full
amplitude and frequency, phase 0, offsets ``+-pi/2`` opposite: ``+1`` rolls positive, i.e. clockwise seen
from behind, as ``tests/task_controllers.py``'s ``body_command``). Says whether the search's landscape holds a
better point than the one it ended at, under its own model. No robot runs.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

from transfer.pilco import LinearPolicy  # noqa: E402
from transfer.study import ResultsStore  # noqa: E402
from transfer.study._worker import build_source_robot, load_learner  # noqa: E402


def pre_command(command: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The pre-command ``x`` (``|x| <= pi/2``) whose squash ``(9 sin x + sin 3x) / 8`` gives ``command``."""
    v = np.clip(2 * (command - low) / (high - low) - 1, -1.0, 1.0)
    lo, hi = np.full_like(v, -math.pi / 2), np.full_like(v, math.pi / 2)
    for _ in range(60):  # the squash is increasing on [-pi/2, pi/2]: bisection
        mid = 0.5 * (lo + hi)
        below = (9 * np.sin(mid) + np.sin(3 * mid)) / 8 < v
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path)
    parser.add_argument("unit")
    parser.add_argument("--command", type=float, nargs="+", action="append", default=[])
    parser.add_argument("--roll-torque", type=float, nargs="*", default=[1.0, -1.0])
    args = parser.parse_args()
    print(f"machine: {cpu_model()}")
    store = ResultsStore(args.results)
    study = store.study()
    if study.target.profile != "identical":
        print(
            f"note: the study's target is profile {study.target.profile!r}; the model is the target's, "
            "the checkpoint is loaded on the source simulator (no episodes are run)"
        )
    robot = build_source_robot(study)
    learner = load_learner(store.unit_dir(args.unit) / "learner.ckpt", robot)
    n_data = sum(e.length for e in learner.experience)
    print(f"{args.unit}: {len(learner.records)} records, {n_data} transitions; refitting the GP")
    learner.fit_model()
    cs = robot.command_space
    low, high = np.asarray(cs.low, dtype=float), np.asarray(cs.high, dtype=float)
    print(f"  current policy: predicted J {float(learner.predict().objective):.2f}")
    commands = [np.asarray(c, dtype=float) for c in args.command]
    for torque in args.roll_torque:
        if cs.dim != 8:
            raise SystemExit("--roll-torque needs the two back flippers (8 commands)")
        b = torque * math.pi / 2
        commands.append(np.array([1.0, high[1], 0.0, b, 1.0, high[5], 0.0, -b]))
    for command in commands:
        if command.shape != (cs.dim,):
            raise SystemExit(f"a command has {cs.dim} entries ({', '.join(cs.names)}); got {command.size}")
        policy = LinearPolicy(robot.state_space, cs, bias=pre_command(command, low, high))
        j = float(learner.predict(policy).objective)
        print(
            f"  constant {np.round(policy(np.zeros(robot.state_space.dim)), 2).tolist()}: predicted J {j:.2f}"
        )


if __name__ == "__main__":
    main()
