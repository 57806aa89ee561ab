"""The robot link's cost and its queue under load (loopback only).

1. Per step: the same seeded episodes on the ``real`` target in process, over the link without TLS, and
   over the link with TLS (a self-signed certificate made with ``openssl``); the wall time per control
   period and the link's overhead against in process, same process, same machine.
2. Load: a small study (task 1, tabula rasa, ``--seeds`` seeds, 4-step episodes, 2 iterations) whose
   target is one robot server, run with ``--learners`` worker processes: every learner queues for the one
   robot. Printed: the robot's utilisation, each learner's episodes and waits, and how many episodes
   started in the order they were requested (the queue's fairness: first come, first served).

    python bench/bench_remote.py [--episodes 20] [--learners 8] [--seeds 8]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

from sim.interface import run_episode  # noqa: E402
from sim.remote import RemoteRobot, RobotServer, self_signed_certificate, write_token  # noqa: E402
from sim.robots import make_target_robot  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _policy(x, t):
    return np.array([1.0, 3.5, 0.0, 0.3 * np.sin(t), 0.6, 2.5, 0.0, -0.2])


def _per_step(robot, episodes: int, length: int = 20) -> float:
    started = time.perf_counter()
    for k in range(episodes):
        run_episode(robot, _policy, length, seed=k)
    return (time.perf_counter() - started) / (episodes * length)


def per_step(episodes: int, folder: Path) -> None:
    token = "b" * 40
    local = _per_step(make_target_robot("real"), episodes)
    with RobotServer(make_target_robot("real"), token=token) as server:
        plain = _per_step(RemoteRobot(server.address, token=token, episode_length=20), episodes)
    cert, key = self_signed_certificate(folder)
    with RobotServer(make_target_robot("real"), token=token, tls_cert=str(cert), tls_key=str(key)) as server:
        port = server.address.rsplit(":", 1)[1]
        tls = _per_step(
            RemoteRobot(f"localhost:{port}", token=token, tls_ca=cert, episode_length=20), episodes
        )
    print(f"per control period ({episodes} episodes x 20 periods of the real target):")
    print(f"  in process       {local * 1e3:7.2f} ms")
    print(
        f"  link, loopback   {plain * 1e3:7.2f} ms  (+{(plain - local) * 1e3:.2f} ms, {plain / local:.2f}x)"
    )
    print(f"  link, TLS        {tls * 1e3:7.2f} ms  (+{(tls - local) * 1e3:.2f} ms, {tls / local:.2f}x)")
    print("  (a control period of the robot is 1000 ms)")


def load(learners: int, seeds: int, folder: Path) -> None:
    import pandas as pd

    from transfer.report import robot_utilisation
    from transfer.study import load_study, run_study
    from transfer.study._worker import build_target_robot

    token_file = folder / "robot.token"
    token = write_token(token_file)
    out = folder / "load"
    overrides = {
        "output": str(out),
        "name": "remote-load",
        "tasks": [1],
        "setups": ["REAL-RAND/RAND"],
        "seeds": seeds,
        "robot.episode_length": 4,
        "learning.bootstrap_episodes": 2,
        "learning.target_iterations": 2,
        "learning.policy.n_basis": 3,
        "learning.optimiser.max_iterations": 3,
        "executor.workers": learners,
    }
    plain = load_study(ROOT / "studies" / "smoke.yaml", overrides=overrides)
    with RobotServer(build_target_robot(plain), token=token, max_queue=4 * learners) as server:
        study = load_study(
            ROOT / "studies" / "smoke.yaml",
            overrides={
                **overrides,
                "target": {"remote": {"address": server.address, "token_file": str(token_file)}},
            },
        )
        started = time.time()
        run_study(study, progress=False)
        seconds = time.time() - started
    util = robot_utilisation(out)
    log = pd.read_parquet(out / "robot.parquet")
    log["wait"] = log["start"] - log["requested"]
    per = log.groupby("unit")["wait"].agg(["count", "mean"])
    waits = per["mean"].to_numpy()
    by_request = log.sort_values("requested")["episode"].tolist()
    by_start = log.sort_values("start")["episode"].tolist()
    in_order = sum(a == b for a, b in zip(by_request, by_start, strict=True))
    print(
        f"load: {learners} learner processes, {len(per)} units, {util['episodes']} target episodes, "
        f"{seconds:.0f} s"
    )
    print(
        f"  robot utilisation {util['utilisation']:.0%} of {util['span_seconds']:.0f} s; mean wait "
        f"{util['mean_wait_seconds']:.2f} s; longest queue {util['max_queue']}"
    )
    print(
        f"  per unit: episodes {per['count'].min()}-{per['count'].max()}, mean wait "
        f"{waits.min():.2f}-{waits.max():.2f} s, longest wait {log['wait'].max():.2f} s"
    )
    print(f"  first come, first served: {in_order} of {len(log)} episodes started in request order")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=20, help="episodes per way of reaching the robot")
    parser.add_argument("--learners", type=int, default=8, help="learner processes sharing the robot")
    parser.add_argument("--seeds", type=int, default=8, help="seeds of the load study (a unit pair each)")
    parser.add_argument("--skip-load", action="store_true", help="only the per-step figures")
    args = parser.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as tmp:
        per_step(args.episodes, Path(tmp))
        if not args.skip_load:
            load(args.learners, args.seeds, Path(tmp))


if __name__ == "__main__":
    main()
