"""Figures of a study (seaborn): learning curves per setup and state trajectories per task.

- :func:`plot_learning_curves`: cumulative loss per iteration per setup (the paper's Fig. 4 and 6), one
  panel per task plus the average over tasks, the band a 95% interval over seeds.
- :func:`plot_trajectories`: for one task and setup, the state entries the task targets (yaw, roll, their
  rates, ...) over an episode, for chosen iterations, against the target (dashed).

Both read only a results directory (``transfer.study`` layout) and write PNG files.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from transfer.study._store import ResultsStore, atomic_write

ANGLE_ENTRIES = ("roll", "pitch", "yaw")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int = 120) -> Path:
    path = Path(path)
    atomic_write(
        path, lambda p: fig.savefig(p, dpi=dpi, bbox_inches="tight", format=path.suffix[1:] or "png")
    )
    return path


def plot_learning_curves(
    records: pd.DataFrame,
    path: str | Path,
    *,
    include_initial: bool = True,
    setups: Sequence[str] | None = None,
) -> Path:
    """Cumulative loss per target iteration, one line per setup.

    Args:
        records: a study's records (``ResultsStore.records()``).
        path: the image to write (``.png``, ``.pdf``, ``.svg``).
        include_initial: also draw iteration 0 (a non-random initial policy run as is).
        setups: order of the setups in the legend (default: as they appear in the records).

    Returns:
        ``path``.
    """
    import seaborn as sns

    plt = _pyplot()
    sel = records[records["kind"] == "target"]
    if not include_initial:
        sel = sel[sel["iteration"] >= 1]
    if sel.empty:
        raise ValueError("no target iterations to plot (has the study run?)")
    tasks = sorted(int(t) for t in sel["task"].unique())
    avg = sel.groupby(["setup", "seed", "iteration"], sort=False)["episode_loss"].mean().reset_index()
    avg["panel"] = "mean over tasks"
    per_task = sel[["setup", "seed", "iteration", "episode_loss", "task"]].copy()
    per_task["panel"] = "task " + per_task["task"].astype(str)
    data = pd.concat([avg, per_task.drop(columns="task")], ignore_index=True)
    panels = (["mean over tasks"] if len(tasks) > 1 else []) + [f"task {t}" for t in tasks]
    ncol = min(3, len(panels))
    nrow = int(np.ceil(len(panels) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False, sharex=True)
    from matplotlib.ticker import MaxNLocator

    order = list(setups) if setups is not None else list(dict.fromkeys(sel["setup"]))
    for ax, panel in zip(axes.flat, panels, strict=False):
        sns.lineplot(
            data=data[data["panel"] == panel],
            x="iteration",
            y="episode_loss",
            hue="setup",
            hue_order=order,
            marker="o",
            errorbar=("ci", 95),
            ax=ax,
            legend=panel == panels[0],
        )
        ax.set_title(panel)
        ax.set_ylabel("cumulative loss")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if include_initial:
            ax.axvline(0.5, color="0.7", lw=0.8, ls=":")
    spare = list(axes.flat)[len(panels) :]
    for ax in spare:
        ax.set_visible(False)
    if axes.flat[0].get_legend() is not None:  # in a spare panel, else below the figure
        handles, labels = axes.flat[0].get_legend_handles_labels()
        axes.flat[0].get_legend().remove()
        legend = {"fontsize": "small", "title": "setup (seed experience / initial policy)"}
        if spare:
            spare[0].set_visible(True)
            spare[0].axis("off")
            spare[0].legend(handles, labels, loc="center", **legend)
        else:
            fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, **legend)
    title = "Target learning curves" + (" (iteration 0: initial policy as is)" if include_initial else "")
    fig.suptitle(title, y=1.0 + 0.08 / nrow)
    out = _save(fig, Path(path))
    plt.close(fig)
    return out


GRID = (("yaw", "roll", "pitch"), ("yaw_rate", "roll_rate", "pitch_rate"))
"""Trajectory panels: attitude angles on top, their rates below."""


def target_episodes(results: str | Path, task: int, setup: str, seed: int) -> dict[int, object]:
    """The target episodes of one learning run, by iteration (``sim.interface.Episode`` values)."""
    from sim.logs import read_episodes
    from transfer.study._config import Setup
    from transfer.study._units import Unit

    unit = Unit("target", int(task), int(seed), Setup.model_validate(setup))
    folder = ResultsStore(results).unit_dir(unit.id) / "episodes"
    out: dict[int, object] = {}
    if not folder.exists():
        raise FileNotFoundError(f"no episodes for {unit.id} under {folder}")
    for path in sorted(folder.glob("iter_*.parquet")):
        out[int(path.stem.split("_")[1])] = read_episodes(path)[0]
    return out


def plot_trajectories(
    results: str | Path,
    path: str | Path,
    *,
    task: int,
    setup: str,
    seed: int = 0,
    iterations: Sequence[int] | None = None,
) -> Path:
    """State trajectories of one task and setup for chosen iterations, against the task's target.

    Args:
        results: a results directory.
        path: the image to write.
        task: task number.
        setup: ``"EXPERIENCE/POLICY"``.
        seed: which seed's run.
        iterations: iterations to draw (default: the first, middle and last recorded).

    Returns:
        ``path``.
    """
    import seaborn as sns

    from sim.tasks import get_task

    plt = _pyplot()
    episodes = target_episodes(results, task, setup, seed)
    if not episodes:
        raise ValueError(f"no episodes recorded for task {task}, setup {setup}, seed {seed}")
    available = sorted(episodes)
    if iterations is None:
        learned = [k for k in available if k >= 1] or available
        iterations = sorted({learned[0], learned[len(learned) // 2], learned[-1]})
    missing = [k for k in iterations if k not in episodes]
    if missing:
        raise ValueError(f"iterations {missing} not recorded; available: {available}")
    t_obj = get_task(task)
    first = episodes[iterations[0]]
    names = list(first.metadata.get("state_names") or [])
    rows = []
    for k in iterations:
        ep = episodes[k]
        dt = float(ep.metadata.get("control_period") or 1.0)
        for j, name in enumerate(names):
            for step, value in enumerate(ep.states[:, j]):
                rows.append({"iteration": str(k), "time": step * dt, "entry": name, "value": value})
    data = pd.DataFrame(rows)
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.2), squeeze=False, sharex=True)
    palette = sns.color_palette("viridis", n_colors=len(iterations))
    for r, row in enumerate(GRID):
        for c, name in enumerate(row):
            ax = axes[r, c]
            if name not in names:
                ax.set_visible(False)
                continue
            sns.lineplot(
                data=data[data["entry"] == name],
                x="time",
                y="value",
                hue="iteration",
                palette=palette,
                ax=ax,
                legend=(r, c) == (0, 0),
            )
            if name in t_obj.target:
                ax.axhline(t_obj.target[name], color="k", ls="--", lw=1)
                if name in ANGLE_ENTRIES and abs(t_obj.target[name]) > 1e-9:
                    ax.axhline(-t_obj.target[name], color="k", ls=":", lw=0.8)  # same angle, other way
            ax.set_title(name + (" (target dashed)" if name in t_obj.target else ""))
            ax.set_xlabel("time (s)")
            ax.set_ylabel("rad/s" if name.endswith("_rate") else "rad")
    fig.suptitle(f"task {task} ({t_obj.name}), {setup}, seed {seed}: iterations {list(iterations)}")
    fig.tight_layout()
    out = _save(fig, Path(path))
    plt.close(fig)
    return out


def plot_study(
    results: str | Path,
    *,
    setup: str | None = None,
    seed: int | None = None,
    iterations: Sequence[int] | None = None,
    folder: str | Path | None = None,
) -> list[Path]:
    """All figures of a study: ``learning_curves.png`` and ``trajectories_task<T>.png`` per task.

    Args:
        results: a results directory.
        setup: setup of the trajectory figures (default tabula rasa if present, else the first).
        seed: seed of the trajectory figures (default the first).
        iterations: iterations drawn in the trajectory figures.
        folder: where to write (default ``RESULTS/report``).

    Returns:
        The files written.
    """
    store = ResultsStore(results)
    records = store.records()
    folder = Path(folder) if folder is not None else store.root / "report"
    from transfer.study._config import study_from_yaml

    study = study_from_yaml(store.study_yaml(), source=str(store.root / "study.yaml"))
    target = records[records["kind"] == "target"]
    setups = [s.name for s in study.setups if s.name in set(target["setup"])]
    out = [plot_learning_curves(records, folder / "learning_curves.png", setups=setups)]
    chosen = setup or ("REAL-RAND/RAND" if "REAL-RAND/RAND" in setups else setups[0])
    if chosen not in setups:
        raise ValueError(f"setup {chosen!r} not in these results; they have {setups}")
    seed = int(target["seed"].min()) if seed is None else seed
    for task in sorted(int(t) for t in target["task"].unique()):
        out.append(
            plot_trajectories(
                results,
                folder / f"trajectories_task{task}.png",
                task=task,
                setup=chosen,
                seed=seed,
                iterations=iterations,
            )
        )
    return out
