"""Does a learning run's model know a controller that does the task? The model's view of the task's
hand-written controller beside the policy its search returned.

Run: ``python bench/model_knows_controller.py RESULTS UNIT [--seed 123] [--angle-rate-mean roll ...]
[--gp JSON]``.

Loads the unit's checkpoint (``RESULTS/units/UNIT/learner.ckpt``: the state after its last finished
iteration), refits its GP on the experience it holds (the fit the next iteration would make), and runs two
controllers on the robot the unit learned on (the study's target for ``target`` units, the source
simulator otherwise), one seeded episode each: the task's hand-written controller
(``tests/task_controllers.py``) and the run's current policy. For each it prints

- the loss on the robot (the learner's loss, summed over ``t = 1..T``);
- the loss of the model's closed-loop mean trajectory (``x_{t+1} = x_t + E[Delta | x_t, u_t]`` with the
  controller acting on the predicted state): what the model believes the controller does, in one number
  that treats both controllers alike (the hand controller is not an RBF policy, so it has no analytic
  moment-matched J; the policy's is printed too);
- the one-step predictions along the robot's episode for roll, pitch, yaw and their rates: the mean
  difference per period on the robot and in the model, and the share of steps with ``|z| > 3``.

With ``--angle-rate-mean`` the same experience is also fitted by a GP whose prior mean of those angles'
change is the control period times their body rate (the study option ``learning.angle_rate_mean``), and
the two controllers are printed for that model too, with the roll angle every 4 periods on the robot and
in each model's mean trajectory. With ``--gp`` likewise for a GP with those options on top of the learner's
(``'{"ignored_states": ["roll"]}'``: a model blind to the roll angle, which carries what it learns at one
roll angle to every other).

Reading it: if the model's mean trajectory scores the hand controller far below the policy, the search
ended where its own model knows a better controller (a search failure); if the model scores the hand
controller near or above the policy while the robot scores it far below, the model does not know what the
controller does (it has no data there: a model or exploration failure).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from task_controllers import controller  # noqa: E402

from sim.interface import Episode, run_episode  # noqa: E402
from sim.tasks import get_task  # noqa: E402
from transfer.study import ResultsStore  # noqa: E402
from transfer.study._worker import build_source_robot, build_target_robot, load_learner  # noqa: E402

ANGLES = ("roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "yaw")


def mean_trajectory(model, policy, x0: np.ndarray, horizon: int) -> np.ndarray:
    """`(T + 1) x S` states of the model's closed-loop mean prediction from ``x0`` under ``policy``."""
    xs = [np.asarray(x0, dtype=np.float64)]
    with torch.no_grad():
        for t in range(horizon):
            x = xs[-1]
            u = np.asarray(policy(x, t), dtype=np.float64)
            mean, _ = model.predict(torch.as_tensor(x[None]), torch.as_tensor(u[None]))
            xs.append(x + mean[0].numpy())
    return np.stack(xs)


def one_step(model, ep: Episode, names: tuple[str, ...]) -> dict[str, tuple[float, float, float]]:
    """``{state: (robot's mean difference, model's mean difference, share |z| > 3)}`` along ``ep``."""
    x = torch.as_tensor(np.asarray(ep.states[:-1], dtype=np.float64))
    u = torch.as_tensor(np.asarray(ep.commands, dtype=np.float64))
    with torch.no_grad():
        mean, var = model.predict(x, u, include_noise=True)
    d = np.asarray(ep.states[1:] - ep.states[:-1])
    out = {}
    for name in ANGLES:
        if name in names:
            i = names.index(name)
            z = (d[:, i] - mean[:, i].numpy()) / np.sqrt(var[:, i].numpy())
            out[name] = (float(d[:, i].mean()), float(mean[:, i].mean()), float(np.mean(np.abs(z) > 3)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path)
    parser.add_argument("unit")
    parser.add_argument("--seed", type=int, default=123, help="the robot episodes' seed")
    parser.add_argument("--angle-rate-mean", nargs="+", default=[], choices=("roll", "pitch", "yaw"),
                        help="also refit with this linear prior mean (learning.angle_rate_mean)")
    parser.add_argument("--gp", type=json.loads, default=None, metavar="JSON",
                        help='also refit with these GPDynamicsModel options on top of the learner\'s, e.g. '
                        '\'{"ignored_states": ["roll"]}\'')
    args = parser.parse_args()
    print(f"machine: {cpu_model()}")
    store = ResultsStore(args.results)
    study = store.study()
    rows = store.records()
    rows = rows[rows["unit"] == args.unit]
    if rows.empty:
        raise SystemExit(f"{args.results} has no records of unit {args.unit!r}")
    kind, task_number = str(rows["kind"].iloc[0]), int(rows["task"].iloc[0])
    task = get_task(task_number)
    source = build_source_robot(study)
    robot = build_target_robot(study, task=task_number) if kind == "target" else source
    learner = load_learner(store.unit_dir(args.unit) / "learner.ckpt", source)
    n_data = sum(e.length for e in learner.experience)
    print(f"{args.unit} (task {task_number}, {robot.metadata().get('profile', 'robot')}): "
          f"{len(learner.records)} records, {n_data} transitions; refitting the GP")
    learner.fit_model()
    names = tuple(robot.state_space.names)
    horizon = learner.config.horizon
    loss = learner.loss
    with torch.no_grad():
        analytic = float(learner.predict().objective)
    hand = controller(task, robot.state_space)
    policy = learner.policy
    models = [("learner's model", learner.model)]
    if args.angle_rate_mean:
        from dynamics_models import GPDynamicsModel
        from sim.sensors import angle_rate_means

        options = {**learner.config.gp_options, "linear_mean": angle_rate_means(
            robot.state_space, robot.command_space.dim, args.angle_rate_mean, robot.control_period)}
        model = GPDynamicsModel(robot.state_space, robot.command_space.dim, **options)
        models.append((f"angle_rate_mean {args.angle_rate_mean}", model.fit(learner.experience)))
    if args.gp:
        from dynamics_models import GPDynamicsModel

        options = {**learner.config.gp_options, **args.gp}
        model = GPDynamicsModel(robot.state_space, robot.command_space.dim, **options)
        models.append((f"gp {json.dumps(args.gp)}", model.fit(learner.experience)))
    roll = names.index("roll")
    episodes = {label: run_episode(robot, ctrl, horizon, seed=args.seed)
                for label, ctrl in (("hand controller", hand), ("current policy", policy))}
    for model_label, model in models:
        print(f"{model_label}:")
        for label, ctrl in (("hand controller", hand), ("current policy", policy)):
            ep = episodes[label]
            traj = mean_trajectory(model, ctrl, ep.states[0], horizon)
            line = (f"  {label}: robot loss {loss.episode_cost(ep.states):.2f}, "
                    f"model mean-trajectory loss {loss.episode_cost(traj):.2f}")
            if ctrl is policy and model is learner.model:
                line += f", analytic J {analytic:.2f}"
            print(line)
            print(f"    roll every 4 periods: robot {np.round(ep.states[::4, roll], 2).tolist()}, "
                  f"model {np.round(traj[::4, roll], 2).tolist()}")
            for name, (real, pred, share) in one_step(model, ep, names).items():
                print(f"    {name:10s} per period: robot {real:+.3f}, model {pred:+.3f}; "
                      f"|z| > 3 in {share:.0%}")


if __name__ == "__main__":
    main()
