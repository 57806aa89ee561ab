"""``collect``: record episode logs from a robot, as a user would on the real one.

The robot is a target profile (``sim.robots.TARGET_PROFILES``, or ``source``) or, with an explicit opt-in,
``import:module:factory`` (a function returning a :class:`~sim.interface.Robot`: a physical robot's
driver). Commands are the paper's random ones (a fresh uniform command each period, seeded) or a policy
saved as JSON by the learner (``policies/iter_KKK.json`` or ``policy.json`` of a study's results).
"""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sim.errors import ConfigError
from sim.interface import Robot, random_policy, run_episode
from sim.logs import episode_to_frame, write_log

__all__ = ["LOG_FILE", "collect_logs", "make_robot"]

LOG_FILE = "episodes.parquet"
"""The file :func:`collect_logs` writes in its output folder."""


def make_robot(spec: str, *, allow_import: bool = False) -> Robot:
    """The robot ``spec`` names: ``source``, a target profile, or ``import:module:factory``.

    Raises:
        ConfigError: unknown profile; an import without ``allow_import``; a factory that cannot be imported
            or does not return a Robot.
    """
    if spec.startswith("import:"):
        target = spec[len("import:") :]
        if target.count(":") != 1 or not all(target.split(":")):
            raise ConfigError(f"--robot import:module:factory (got {spec!r})")
        if not allow_import:
            raise ConfigError(
                f"--robot {spec} would import and run code ({target}); pass --allow-import if you trust it"
            )
        module_name, attr = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ConfigError(f"--robot {spec}: module {module_name!r} cannot be imported ({exc})") from None
        factory = getattr(module, attr, None)
        if not callable(factory):
            raise ConfigError(f"--robot {spec}: module {module_name!r} has no callable {attr!r}")
        robot = factory()
        if not isinstance(robot, Robot):
            raise ConfigError(f"--robot {spec}: the factory returned {type(robot).__name__}, not a sim Robot")
        return robot
    from sim.robots import TARGET_PROFILES, make_source_robot, make_target_robot

    if spec == "source":
        return make_source_robot()
    if spec not in TARGET_PROFILES:
        raise ConfigError(
            f"--robot {spec!r}: unknown; valid: source, {', '.join(TARGET_PROFILES)} or import:module:factory"
        )
    return make_target_robot(spec)


def _policy(
    commands: str | os.PathLike[str], robot: Robot, rng: np.random.Generator
) -> tuple[Callable[[np.ndarray, int], np.ndarray], str]:
    if str(commands) == "random":
        return random_policy(robot.command_space, rng), "random"
    path = Path(commands)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"--commands {str(path)!r}: cannot read the policy ({exc.strerror})") from None
    except ValueError as exc:
        raise ConfigError(f"--commands {str(path)!r}: not JSON ({exc})") from None
    from transfer.pilco import BasePolicy

    if not isinstance(data, dict):
        raise ConfigError(f"--commands {str(path)!r}: a policy JSON is a mapping (policies/iter_KKK.json)")
    policy = BasePolicy.from_dict(data)
    if tuple(policy.command_space.names) != tuple(robot.command_space.names):
        raise ConfigError(
            f"--commands {str(path)!r}: the policy commands {list(policy.command_space.names)}; the robot "
            f"takes {list(robot.command_space.names)}"
        )
    if tuple(policy.state_space.names) != tuple(robot.state_space.names):
        raise ConfigError(
            f"--commands {str(path)!r}: the policy reads the state "
            f"{list(policy.state_space.names)}; the robot "
            f"gives {list(robot.state_space.names)}"
        )
    return policy, f"policy:{path.name}"


def collect_logs(
    robot: str | Robot,
    episodes: int,
    output: str | os.PathLike[str],
    *,
    commands: str | os.PathLike[str] = "random",
    length: int = 20,
    seed: int = 0,
    allow_import: bool = False,
) -> Path:
    """Run ``episodes`` episodes on a robot and write them to ``output/episodes.parquet``.

    Args:
        robot: a robot, or its spec (:func:`make_robot`).
        episodes: how many (>= 1).
        output: the log folder (created; an existing ``episodes.parquet`` there is never overwritten).
        commands: ``"random"`` (seeded uniform commands) or a policy JSON file.
        length: control periods per episode.
        seed: episode ``k`` resets with seed ``seed + k``; the random commands draw from ``seed`` too.
        allow_import: let ``robot = "import:module:factory"`` import and run that code.

    Returns:
        The log file written.

    Raises:
        ConfigError: bad arguments, or the log file exists already.
    """
    if episodes < 1:
        raise ConfigError(f"--episodes {episodes}: record at least one episode")
    if length < 1:
        raise ConfigError(f"--length {length}: an episode is at least one control period")
    path = Path(output) / LOG_FILE
    if path.exists():
        raise ConfigError(f"{path} exists; collect into a new folder (nothing was overwritten)")
    bot = make_robot(robot, allow_import=allow_import) if isinstance(robot, str) else robot
    rng = np.random.default_rng(seed)
    policy, kind = _policy(commands, bot, rng)
    frames = []
    for k in range(episodes):
        ep = run_episode(bot, policy, length, seed=seed + k, metadata={"commands": kind})
        frames.append(episode_to_frame(ep, k, state_names=bot.state_space, command_names=bot.command_space))
    return write_log(path, frames)
