"""Demo: simulate a few hand-written two-flipper maneuvers and plot them.

Run: ``python -m sim.demo [OUT_DIR] [--seconds N]`` (default ``runs/demo``, 20 s). Writes
``demo_swim.png`` (yaw, roll, pitch, depth and the path seen from above for each maneuver) and
``demo_swim.parquet`` (the episode logs, schema in :mod:`sim.logs`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sim.interface import run_episode  # noqa: E402
from sim.logs import episode_to_frame, write_log  # noqa: E402
from sim.robots import make_source_robot  # noqa: E402

MANEUVERS = {
    "straight (symmetric flapping)": np.array([0.8, 2.5, 0, 0, 0.8, 2.5, 0, 0]),
    "U-turn (left flipper only)": np.array([1.0, 3.5, 0, 0, 0.0, 0.0, 0, 0]),
    "roll (opposite offsets)": np.array([1.0, 3.5, 0, 1.2, 1.0, 3.5, 0, -1.2]),
}


def main(out_dir: str = "runs/demo", seconds: int = 20) -> Path:
    """Simulate each maneuver for ``seconds`` control periods; returns the figure's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot = make_source_robot()
    fig, axes = plt.subplots(1, 5, figsize=(20, 4))
    frames = []
    for i, (label, command) in enumerate(MANEUVERS.items()):
        path = []

        def policy(x, t, command=command, path=path):
            path.append(robot.true_position())
            return command

        episode = run_episode(robot, policy, seconds, seed=i, metadata={"task": label})
        path.append(robot.true_position())
        frames.append(
            episode_to_frame(episode, i, state_names=robot.state_space, command_names=robot.command_space)
        )
        t = np.arange(seconds + 1) * robot.control_period
        for ax, col in zip(axes[:4], (5, 3, 4, 6), strict=True):
            ax.plot(t, np.degrees(episode.states[:, col]) if col < 6 else episode.states[:, col], label=label)
        xy = np.array(path)
        axes[4].plot(xy[:, 0], xy[:, 1], label=label)
    for ax, title in zip(
        axes, ("yaw (deg)", "roll (deg)", "pitch (deg)", "depth (m)", "path from above (m)"), strict=True
    ):
        ax.set_title(title)
        ax.grid(alpha=0.3)
    for ax in axes[:4]:
        ax.set_xlabel("time (s)")
    axes[4].set_aspect("equal", adjustable="datalim")
    axes[0].legend(fontsize=8)
    fig.suptitle("swimgait demo: the Aqua-like swimmer under constant two-flipper commands")
    fig.tight_layout()
    figure = out / "demo_swim.png"
    fig.savefig(figure, dpi=110)
    write_log(out / "demo_swim.parquet", frames)
    print(f"wrote {figure} and {out / 'demo_swim.parquet'}")
    return figure


def cli(argv: list[str] | None = None) -> Path:
    """Parse the command line (``--help`` prints what the demo does) and run :func:`main`."""
    parser = argparse.ArgumentParser(prog="python -m sim.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("out_dir", nargs="?", default="runs/demo", help="folder for the figure and the log")
    parser.add_argument("--seconds", type=int, default=20, help="control periods per maneuver")
    args = parser.parse_args(argv)
    if args.seconds < 1:
        parser.error(f"--seconds must be a positive number of control periods (got {args.seconds})")
    return main(args.out_dir, args.seconds)


if __name__ == "__main__":
    cli()
