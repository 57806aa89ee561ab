"""Headless rendering of a swimmer episode: a filmstrip image (paper Fig. 1-2) and optionally a video.

Uses MuJoCo's offscreen renderer; on a machine without a display set ``MUJOCO_GL=egl`` (Debian's Mesa
EGL packages) or ``MUJOCO_GL=osmesa``. :func:`render_episode` replays commands on a simulated robot with
the episode's seed and renders the physics state every ``1 / fps`` seconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.errors import ConfigError
from sim.swimmer import SwimmerRobot


def check_video_backend(path: str | Path) -> None:
    """Raise unless imageio can write a video to ``path``: ``.gif`` needs Pillow (a matplotlib dependency),
    ``.mp4`` (and other ffmpeg formats) an ffmpeg plugin (``pip install 'swimgait[video]'``, which installs
    imageio-ffmpeg, or PyAV).

    Raises:
        ConfigError: naming what to install, or the formats that work.
    """
    import importlib.util

    suffix = Path(path).suffix.lower()
    if suffix == ".gif":
        if importlib.util.find_spec("PIL") is None:
            raise ConfigError(f"writing {path} needs Pillow: pip install pillow")
        return
    if suffix not in (".mp4", ".mkv", ".webm", ".avi", ".mov"):
        raise ConfigError(f"video {path}: unknown format {suffix!r}; write .mp4 or .gif")
    if importlib.util.find_spec("imageio_ffmpeg") is None and importlib.util.find_spec("av") is None:
        raise ConfigError(
            f"writing {path} needs ffmpeg for imageio: pip install 'swimgait[video]' (imageio-ffmpeg), or "
            "write a .gif instead (Pillow is installed with matplotlib)"
        )


def render_episode(
    robot: SwimmerRobot,
    commands: Sequence[np.ndarray] | np.ndarray,
    *,
    seed: int | None,
    filmstrip_path: str | Path,
    video_path: str | Path | None = None,
    n_panels: int = 6,
    fps: int = 10,
    camera: str = "chase",
    size: tuple[int, int] = (320, 400),
    title: str | None = None,
) -> Path:
    """Replay ``commands`` (`T x F`) from ``robot.reset(seed)`` and render it.

    Args:
        robot: a simulated swimmer (source or target).
        commands: the episode's commands, one per control period.
        seed: the episode's reset seed (same initial state as the logged episode).
        filmstrip_path: PNG to write: ``n_panels`` frames side by side, time under each.
        video_path: optional MP4/GIF to write at ``fps`` (needs imageio; ffmpeg for MP4).
        n_panels: frames in the filmstrip, evenly spaced over the episode.
        fps: frames rendered per simulated second.
        camera: a camera of scene.xml (``"chase"`` follows the robot, ``"top"`` looks down).
        size: ``(height, width)`` of one frame, pixels.
        title: text above the filmstrip.

    Returns:
        The filmstrip's path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco

    if video_path is not None:
        check_video_backend(video_path)
    commands = np.asarray(commands, dtype=np.float64)
    if commands.ndim != 2 or commands.shape[1] != robot.command_space.dim:
        raise ConfigError(f"commands must be (T, {robot.command_space.dim}); got {commands.shape}")
    names = [robot.model.camera(i).name for i in range(robot.model.ncam)]
    if camera not in names:
        raise ConfigError(f"unknown camera {camera!r}; valid: {', '.join(names)}")
    stride = max(1, round(1.0 / (fps * robot.config.timestep)))
    data = mujoco.MjData(robot.model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    frames, times = [], []
    with mujoco.Renderer(robot.model, *size) as renderer:

        def snap(state: np.ndarray, t: float) -> None:
            mujoco.mj_setState(robot.model, data, state, spec)
            mujoco.mj_forward(robot.model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
            times.append(t)

        robot.reset(seed)
        snap(robot.last_period_states[0], 0.0)
        for k, u in enumerate(commands):
            robot.step(u)
            for j in range(stride - 1, len(robot.last_period_states), stride):
                snap(robot.last_period_states[j], k * robot.control_period + (j + 1) * robot.config.timestep)
    picks = np.linspace(0, len(frames) - 1, n_panels).round().astype(int)
    fig, axes = plt.subplots(1, n_panels, figsize=(2.6 * n_panels, 2.6 * size[0] / size[1] + 0.6))
    for ax, i in zip(np.atleast_1d(axes), picks, strict=True):
        ax.imshow(frames[i])
        ax.set_title(f"t = {times[i]:.1f} s", fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(filmstrip_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    if video_path is not None:
        import imageio.v3 as iio

        iio.imwrite(video_path, np.stack(frames), fps=fps)
    return out
