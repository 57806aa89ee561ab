"""Held-out one-step error of the dynamics GP on the swimmer, with and without the encoders in the state.

Run: ``python bench/model_error.py [--train 15] [--test 6] [--horizon 20] [--seed 0] [--threads 1]``.

Random-command episodes (``sim.interface.random_policy``, as in PILCO's bootstrap) from the source
simulator: ``--train`` episodes to fit :class:`dynamics_models.GPDynamicsModel`, ``--test`` others (other
episode seeds, other commands) to score it. Both state layouts see the same episodes: the body state is the
first 7 entries of the full one (the sensor noise streams are the same). For each body entry the table
gives the fitted noise standard deviation and the held-out RMSE of the predicted mean of
``x_{t+1} - x_t``, both as fractions of that difference's standard deviation on the test episodes (1.0: no
better than predicting the mean change). Hidden state shows as a large noise and RMSE fraction that more
data does not reduce.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from _machine import cpu_model

from dynamics_models import GPDynamicsModel
from sim.interface import Episode, random_policy, run_episode
from sim.robots import make_source_robot
from sim.sensors import BODY_STATE


def _episodes(n: int, seed0: int, horizon: int, rng: np.random.Generator) -> list[Episode]:
    robot = make_source_robot()  # with the encoders; the body state is its first 7 entries
    return [run_episode(robot, random_policy(robot.command_space, rng), horizon, seed=seed0 + i)
            for i in range(n)]


def _score(train: list[Episode], test: list[Episode], encoders: bool) -> dict[str, tuple[float, float]]:
    robot = make_source_robot(encoders_in_state=encoders)
    S = robot.state_space.dim

    def cut(eps: list[Episode]) -> list[Episode]:
        return [Episode(states=e.states[:, :S], commands=e.commands, metadata=e.metadata) for e in eps]

    model = GPDynamicsModel(robot.state_space, robot.command_space.dim, seed=0)
    model.fit(cut(train))
    te = cut(test)
    x = torch.as_tensor(np.concatenate([e.states[:-1] for e in te]))
    u = torch.as_tensor(np.concatenate([e.commands for e in te]))
    delta = np.concatenate([np.diff(e.states, axis=0) for e in te])
    mean, _ = model.predict(x, u)
    noise = model.hyperparameters()["noise_var"].sqrt().numpy()
    out = {}
    for j, name in enumerate(BODY_STATE.names):
        spread = delta[:, j].std()
        rmse = np.sqrt(np.mean((mean[:, j].numpy() - delta[:, j]) ** 2))
        out[name] = (noise[j] / spread, rmse / spread)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", type=int, default=15, help="training episodes")
    ap.add_argument("--test", type=int, default=6, help="held-out episodes")
    ap.add_argument("--horizon", type=int, default=20, help="control periods per episode")
    ap.add_argument("--seed", type=int, default=0, help="seeds the random commands")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {cpu_model()}; {os.cpu_count()} logical CPUs")
    rng = np.random.default_rng(args.seed)
    train = _episodes(args.train, 0, args.horizon, rng)
    test = _episodes(args.test, 10_000, args.horizon, rng)
    n_train = sum(e.length for e in train)
    print(f"{n_train} training transitions, {sum(e.length for e in test)} held out; "
          "each cell: noise std / held-out RMSE, as fractions of the difference's std")
    rows = {"body state (7)": _score(train, test, False), "with encoders (9)": _score(train, test, True)}
    print(f"{'state':18s} " + " ".join(f"{n:>11s}" for n in BODY_STATE.names))
    for label, res in rows.items():
        print(f"{label:18s} " + " ".join(f"{res[n][0]:5.2f}/{res[n][1]:5.2f}" for n in BODY_STATE.names))


if __name__ == "__main__":
    main()
