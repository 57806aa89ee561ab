"""Figures of a study (seaborn): learning curves per setup and state trajectories per task.

- :func:`plot_learning_curves`: cumulative loss per iteration per setup (the paper's Fig. 4 and 6), one
  panel per task plus the average over tasks: every seed as a thin line, the mean over seeds bold, and from
  :data:`MIN_SEEDS_FOR_BAND` seeds on a 95 % bootstrap band of that mean.
- :func:`plot_trajectories`: for one task and setup, the state entries the task targets over an episode,
  for chosen iterations, against labelled target lines; the last iteration's search prediction (mean
  ± 2 sd) beside what the robot did.
- :func:`plot_setup_comparison`: for one task, seed and iteration, one row per setup: what the robot did,
  what the search predicted (mean ± 2 sd) and the targets, side by side.

They read only a results directory (``transfer.study`` layout) and write PNG files. A directory whose
episode logs were not kept (only its records, like ``results/table1-reduced``) still gets its learning
curves; :func:`plot_study` says which figures it could not draw and why.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from transfer.study._store import ResultsStore, atomic_write

ANGLE_ENTRIES = ("roll", "pitch", "yaw")

MIN_SEEDS_FOR_BAND = 3
"""Fewest seeds a learning curve's confidence band is drawn from (with fewer: the seeds and their mean)."""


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


def _finish(fig, path: str | Path) -> Path:
    """Lay the figure out, write it atomically, close it; returns the path."""
    fig.tight_layout()
    out = _save(fig, Path(path))
    _pyplot().close(fig)
    return out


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
    n_seeds = int(sel.groupby("setup")["seed"].nunique().min())
    band = ("ci", 95) if n_seeds >= MIN_SEEDS_FOR_BAND else None
    palette = dict(zip(order, sns.color_palette(n_colors=len(order)), strict=False))
    for ax, panel in zip(axes.flat, panels, strict=False):
        part = data[data["panel"] == panel]
        if n_seeds > 1:  # every seed, thin
            sns.lineplot(
                data=part, x="iteration", y="episode_loss", hue="setup", hue_order=order, palette=palette,
                units="seed", estimator=None, lw=0.7, alpha=0.35, ax=ax, legend=False,
            )
        sns.lineplot(
            data=part,
            x="iteration",
            y="episode_loss",
            hue="setup",
            hue_order=order,
            palette=palette,
            marker="o",
            errorbar=band,
            n_boot=1000,
            seed=0,
            lw=2,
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
    if band:
        title += f"; {n_seeds} seeds: each thin, their mean bold, band 95 % CI of the mean"
    elif n_seeds > 1:
        title += f"; {n_seeds} seeds: each thin, their mean bold (no band below {MIN_SEEDS_FOR_BAND} seeds)"
    else:
        title += f"; one seed (no band below {MIN_SEEDS_FOR_BAND} seeds)"
    fig.suptitle(title, y=1.0 + 0.08 / nrow)
    out = _save(fig, Path(path))
    plt.close(fig)
    return out


GRID = (("yaw", "roll", "pitch"), ("yaw_rate", "roll_rate", "pitch_rate"))
"""Trajectory panels: attitude angles on top, their rates below."""


def _unit_folder(results: str | Path, task: int, setup: str, seed: int) -> tuple[str, Path]:
    from transfer.study._config import Setup
    from transfer.study._units import Unit

    unit = Unit("target", int(task), int(seed), Setup.model_validate(setup))
    return unit.id, ResultsStore(results).unit_dir(unit.id)


def target_episodes(results: str | Path, task: int, setup: str, seed: int) -> dict[int, object]:
    """The target episodes of one learning run, by iteration (``sim.interface.Episode`` values).

    Raises:
        FileNotFoundError: the run's episode logs are not in the results directory.
    """
    from transfer.study._worker import read_episodes

    unit, folder = _unit_folder(results, task, setup, seed)
    folder = folder / "episodes"
    if not folder.exists():
        raise FileNotFoundError(
            f"no episodes for {unit} under {folder}: this results directory keeps no episode logs for it "
            "(only its records), so its trajectories cannot be drawn"
        )
    return {int(p.stem.split("_")[1]): read_episodes(p)[0] for p in sorted(folder.glob("iter_*.parquet"))}


def search_prediction(
    results: str | Path, task: int, setup: str, seed: int, iteration: int
) -> pd.DataFrame | None:
    """What the search predicted for one iteration's episode: rows ``step, entry, mean, sd``, or ``None`` if
    the results do not hold it (iteration 0, or results written before predictions were recorded)."""
    from transfer.study._store import read_parquet

    _, folder = _unit_folder(results, task, setup, seed)
    path = folder / "predictions" / f"iter_{int(iteration):03d}.parquet"
    if not path.exists():
        return None
    return read_parquet(path, "the search's predicted states", "Plot without it, or rerun the unit")


def _target_label(name: str, value: float) -> str:
    if name in ANGLE_ENTRIES and abs(abs(value) - np.pi) < 1e-9:
        return f"target {name} = ±π"
    if name in ANGLE_ENTRIES and abs(abs(value) - np.pi / 2) < 1e-9:
        return f"target {name} = {'-' if value < 0 else ''}π/2"
    unit = " rad/s" if name.endswith("_rate") else (" m" if name == "depth" else " rad")
    return f"target {name} = {value:g}{unit}"


def _draw_target(ax, name: str, target: dict[str, float]) -> None:
    if name not in target:
        return
    value = float(target[name])
    ax.axhline(value, color="k", ls="--", lw=1, label=_target_label(name, value))
    if name in ANGLE_ENTRIES and abs(abs(value) - np.pi) < 1e-9:
        ax.axhline(-value, color="k", ls="--", lw=1)  # the same angle the other way round


def _draw_prediction(ax, prediction: pd.DataFrame | None, name: str, dt: float, color: Any) -> bool:
    if prediction is None:
        return False
    part = prediction[prediction["entry"] == name].sort_values("step")
    if part.empty:
        return False
    t = part["step"].to_numpy() * dt
    m, sd = part["mean"].to_numpy(), part["sd"].to_numpy()
    ax.plot(t, m, color=color, ls=":", lw=1.5, label="predicted mean")
    ax.fill_between(t, m - 2 * sd, m + 2 * sd, color=color, alpha=0.15, lw=0, label="predicted ± 2 sd")
    return True


def _unit_of(name: str) -> str:
    return "rad/s" if name.endswith("_rate") else ("m" if name == "depth" else "rad")


def plot_trajectories(
    results: str | Path,
    path: str | Path,
    *,
    task: int,
    setup: str,
    seed: int = 0,
    iterations: Sequence[int] | None = None,
) -> Path:
    """State trajectories of one task and setup for chosen iterations, against the task's target; the
    last chosen iteration's search prediction (mean ± 2 sd) is drawn beside it when recorded.

    Args:
        results: a results directory.
        path: the image to write.
        task: task number.
        setup: ``"EXPERIENCE/POLICY"``.
        seed: which seed's run.
        iterations: iterations to draw (default: the first, middle and last recorded).

    Returns:
        ``path``.

    Raises:
        FileNotFoundError: the run's episode logs are not in the results directory.
        ValueError: an iteration was not recorded.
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
    dt = float(first.metadata.get("control_period") or 1.0)
    prediction = search_prediction(results, task, setup, seed, iterations[-1])
    fig, axes = plt.subplots(2, 3, figsize=(11.5, 5.6), squeeze=False, sharex=True)
    palette = sns.color_palette("viridis", n_colors=len(iterations))
    for r, row in enumerate(GRID):
        for c, name in enumerate(row):
            ax = axes[r, c]
            if name not in names:
                ax.set_visible(False)
                continue
            j = names.index(name)
            for color, k in zip(palette, iterations, strict=True):
                states = episodes[k].states[:, j]
                ax.plot(np.arange(len(states)) * dt, states, color=color, lw=1.6, label=f"iteration {k}")
            _draw_prediction(ax, prediction, name, dt, palette[-1])
            _draw_target(ax, name, t_obj.target)
            ax.set_title(name)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(_unit_of(name))
            ax.legend(fontsize="x-small", loc="best")
    predicted = "" if prediction is None else f"; dotted: the search's prediction for {iterations[-1]}"
    fig.suptitle(
        f"task {task} ({t_obj.name}), {setup}, seed {seed}: iterations {list(iterations)}{predicted}"
    )
    return _finish(fig, path)


def plot_setup_comparison(
    results: str | Path,
    path: str | Path,
    *,
    task: int,
    setups: Sequence[str],
    seed: int = 0,
    iteration: int | None = None,
) -> Path:
    """One task, seed and iteration under several setups side by side (a row per setup): what the robot
    did (solid), what the search predicted (dotted mean, band ± 2 sd) and the targets (dashed, labelled),
    for the entries the task's loss weighs.

    Args:
        results: a results directory.
        path: the image to write.
        task: task number.
        setups: the setups, one row each (``"EXPERIENCE/POLICY"``).
        seed: which seed's runs.
        iteration: which iteration (default: the last one every setup recorded).

    Returns:
        ``path``.

    Raises:
        FileNotFoundError: a run's episode logs are not in the results directory.
        ValueError: the iteration was not recorded for every setup.
    """
    import seaborn as sns

    from sim.tasks import get_task

    plt = _pyplot()
    t_obj = get_task(task)
    runs = {s: target_episodes(results, task, s, seed) for s in setups}
    common = sorted(set.intersection(*(set(eps) for eps in runs.values())))
    if not common:
        raise ValueError(f"no iteration recorded for every setup of task {task}, seed {seed}")
    k = common[-1] if iteration is None else int(iteration)
    if k not in common:
        raise ValueError(f"iteration {k} is not recorded for every setup; common iterations: {common}")
    first = runs[setups[0]][k]
    names = list(first.metadata.get("state_names") or [])
    dt = float(first.metadata.get("control_period") or 1.0)
    entries = [n for n in names if n in t_obj.target and t_obj.weights.get(n, 0) > 0 and n != "depth"]
    colors = sns.color_palette(n_colors=len(setups))
    fig, axes = plt.subplots(
        len(setups), len(entries), figsize=(3.8 * len(entries), 2.6 * len(setups)), squeeze=False,
        sharex=True, sharey="col",
    )
    for i, (setup, color) in enumerate(zip(setups, colors, strict=True)):
        episode = runs[setup][k]
        prediction = search_prediction(results, task, setup, seed, k)
        for j, name in enumerate(entries):
            ax = axes[i, j]
            states = episode.states[:, names.index(name)]
            ax.plot(np.arange(len(states)) * dt, states, color=color, lw=1.8, label="robot")
            _draw_prediction(ax, prediction, name, dt, color)
            _draw_target(ax, name, t_obj.target)
            ax.set_title(f"{setup}: {name}" if j == 0 else name, fontsize="small")
            ax.set_ylabel(_unit_of(name))
            if i == len(setups) - 1:
                ax.set_xlabel("time (s)")
            if i == 0:
                ax.legend(fontsize="x-small", loc="best")
    fig.suptitle(f"task {task} ({t_obj.name}), seed {seed}, iteration {k}: the robot against the search's "
                 "prediction, per setup")
    return _finish(fig, path)


def plot_pass_rates(rates: Any, path: str | Path, title: str = "") -> Path:
    """Pass rate of each task's criterion per learning iteration with its 95 % Wilson band (one panel per
    robot when ``rates`` has a ``robot`` column), from :func:`transfer.report.pass_rates` tables.

    Args:
        rates: a pass-rate table (``task, iteration, rate, lo, hi``; optionally ``robot``).
        path: the image to write.
        title: the figure's title.

    Returns:
        ``path``.
    """
    import seaborn as sns

    plt = _pyplot()
    frame = rates.copy()
    if "robot" not in frame:
        frame["robot"] = ""
    robots = list(dict.fromkeys(frame["robot"]))
    fig, axes = plt.subplots(1, len(robots), figsize=(5.5 * len(robots), 3.8), squeeze=False, sharey=True)
    tasks = sorted(int(t) for t in frame["task"].unique())
    colors = dict(zip(tasks, sns.color_palette(n_colors=len(tasks)), strict=False))
    for ax, robot in zip(axes.flat, robots, strict=True):
        part = frame[frame["robot"] == robot]
        for task in tasks:
            t = part[part["task"] == task].sort_values("iteration")
            if t.empty:
                continue
            ax.plot(t["iteration"], t["rate"], marker="o", color=colors[task], label=f"task {task}")
            ax.fill_between(t["iteration"], t["lo"], t["hi"], color=colors[task], alpha=0.12, lw=0)
        ax.axhline(0.75, color="k", ls="--", lw=0.8, label="3/4 (the goal)")
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("learning iteration")
        ax.set_title(robot or "pass rate")
        ax.set_ylabel("share of seeds meeting the task's criterion")
    axes.flat[0].legend(fontsize="x-small", ncol=2)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_study(
    results: str | Path,
    *,
    setup: str | None = None,
    seed: int | None = None,
    iterations: Sequence[int] | None = None,
    folder: str | Path | None = None,
    skipped: list[str] | None = None,
) -> list[Path]:
    """All figures of a study: ``learning_curves.png``; per task ``trajectories_task<T>.png`` (one setup,
    several iterations) and, with several setups, ``setups_task<T>.png`` (the setups side by side).

    Args:
        results: a results directory.
        setup: setup of the trajectory figures (default tabula rasa if present, else the first).
        seed: seed of the trajectory figures (default the first).
        iterations: iterations drawn in the trajectory figures.
        folder: where to write (default ``RESULTS/report``).
        skipped: if given, one line is appended per figure that could not be drawn, saying why (a results
            directory that keeps only its records has no trajectories).

    Returns:
        The files written.

    Raises:
        ValueError: ``setup`` is not in the results, or ``iterations`` were not recorded.
    """
    store = ResultsStore(results)
    records = store.records()
    folder = Path(folder) if folder is not None else store.root / "report"
    study = store.study()
    target = records[records["kind"] == "target"]
    setups = [s.name for s in study.setups if s.name in set(target["setup"])]
    out = [plot_learning_curves(records, folder / "learning_curves.png", setups=setups)]
    chosen = setup or ("REAL-RAND/RAND" if "REAL-RAND/RAND" in setups else setups[0])
    if chosen not in setups:
        raise ValueError(f"setup {chosen!r} not in these results; they have {setups}")
    seed = int(target["seed"].min()) if seed is None else seed
    notes = skipped if skipped is not None else []
    for task in sorted(int(t) for t in target["task"].unique()):
        try:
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
        except FileNotFoundError as exc:
            notes.append(f"trajectories_task{task}.png: {exc}")
            continue
        if len(setups) > 1:
            try:
                out.append(
                    plot_setup_comparison(
                        results, folder / f"setups_task{task}.png", task=task, setups=setups, seed=seed,
                        iteration=iterations[-1] if iterations else None,
                    )
                )
            except (FileNotFoundError, ValueError) as exc:
                notes.append(f"setups_task{task}.png: {exc}")
    return out
