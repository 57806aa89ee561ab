"""``swimgait render``: a filmstrip (and optionally a video) of one recorded target iteration.

The iteration's logged commands are replayed open loop on a fresh target robot built from the study,
from the logged reset seed, so the picture shows the episode that was recorded (the simulator is
deterministic given the seed). Rendering is headless (``MUJOCO_GL=egl`` or ``osmesa``).
"""

from __future__ import annotations

import os
from pathlib import Path

from sim.errors import ConfigError
from transfer.study._config import Setup
from transfer.study._store import ResultsStore
from transfer.study._units import Unit


def render_iteration(
    results: str | Path,
    *,
    task: int,
    setup: str,
    iteration: int,
    seed: int = 0,
    video: bool = False,
    output: str | Path | None = None,
) -> list[Path]:
    """Render one target iteration of a results directory.

    Args:
        results: a results directory.
        task: task number.
        setup: ``"EXPERIENCE/POLICY"``.
        iteration: the target iteration (0 = a non-random initial policy as is).
        seed: the study seed of the run.
        video: also write an MP4 next to the image.
        output: the image (default ``RESULTS/report/render_task<T>_<setup>_seed<S>_iter<K>.png``).

    Returns:
        The files written.

    Raises:
        ConfigError: unknown setup, or the study's target is not a simulated robot.
        FileNotFoundError: the iteration was not recorded.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    store = ResultsStore(results)
    study = store.study()
    try:
        setup_obj = Setup.model_validate(setup)
    except Exception as exc:  # pydantic's message lists the valid values
        raise ConfigError(f"--setup {setup!r}: {exc}") from None
    if setup_obj.name not in [s.name for s in study.setups]:
        raise ConfigError(
            f"setup {setup_obj.name} is not in this study; its setups: "
            + ", ".join(s.name for s in study.setups)
        )
    if task not in study.tasks:
        raise ConfigError(f"task {task} is not in this study; its tasks: {list(study.tasks)}")
    if study.target.import_ is not None:
        raise ConfigError(
            "render replays episodes in the simulator; this study's target is an imported robot"
        )
    unit = Unit("target", task, seed, setup_obj)
    path = store.unit_dir(unit.id) / "episodes" / f"iter_{iteration:03d}.parquet"
    if not path.exists():
        have = sorted(p.stem for p in path.parent.glob("iter_*.parquet")) if path.parent.exists() else []
        raise FileNotFoundError(
            f"iteration {iteration} of {unit.id} was not recorded ({path}); recorded: {have}"
        )
    from sim.logs import read_episodes
    from sim.render import render_episode
    from transfer.study._worker import build_target_robot, learners_robot

    episode = read_episodes(path)[0]
    robot = learners_robot(build_target_robot(study), study, task)
    image = (
        Path(output)
        if output is not None
        else store.root / "report" / f"render_task{task}_{setup_obj.slug}_seed{seed}_iter{iteration}.png"
    )
    image.parent.mkdir(parents=True, exist_ok=True)
    movie = image.with_suffix(".mp4") if video else None
    render_episode(
        robot,
        episode.commands,
        seed=episode.metadata.get("seed"),
        filmstrip_path=image,
        video_path=movie,
        title=f"task {task}, {setup_obj.name}, seed {seed}, iteration {iteration}",
    )
    robot.close()
    return [image] + ([movie] if movie is not None else [])
