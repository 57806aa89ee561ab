"""The calibration's outputs: ``calibrated.yaml``, ``params.csv``, ``heldout.csv``, ``report.md`` and the
trajectory overlays (``overlay.png``, seaborn), all written atomically into the calibration directory."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from sim.discrepancy import SIGNALS
from sim.hydro import HydroParams
from sim.replay import replay_state_names
from transfer.calibration._analysis import Analysis
from transfer.calibration._directory import atomic_write
from transfer.calibration._problem import CalibrationProblem

__all__ = ["CALIBRATED_FILE", "overlay_frame", "parameter_table", "write_outputs"]

CALIBRATED_FILE = "calibrated.yaml"
"""The calibrated source simulator: ``hydro: {name: value}``, what a study's ``source.hydro`` may name."""


def parameter_table(problem: CalibrationProblem, a: Analysis) -> pd.DataFrame:
    """One row per fitted parameter: unit, range, source value, estimate, uncertainties, identifiability
    and, where the logs record it, the true value and the estimate's error."""
    units = {row["name"]: row["unit"] for row in HydroParams.spec()}
    rows = []
    for n, lo, hi in zip(problem.names, problem.low, problem.high, strict=True):
        row: dict[str, Any] = {
            "parameter": n,
            "unit": units[n],
            "low": lo,
            "high": hi,
            "source": a.start[n],
            "estimate": a.estimate[n],
            "sd_curvature": a.gn_sd[n],
            "near_min": a.spread[n][0],
            "near_max": a.spread[n][1],
            "rise": a.rise[n],
            "identifiable": a.identifiable[n],
        }
        if n in a.truth:
            row["true"] = a.truth[n]
            row["error_pct"] = 100 * (a.estimate[n] - a.truth[n]) / a.truth[n] if a.truth[n] else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def _calibrated_yaml(problem: CalibrationProblem, a: Analysis, identity: Mapping[str, Any]) -> str:
    base = problem.base.to_dict()
    default = HydroParams().to_dict()
    hydro = {k: v for k, v in base.items() if v != default[k]}
    hydro.update(a.estimate)
    header = (
        f"# Calibrated source simulator (swimgait calibrate, hash {identity['hash']}).\n"
        "# Name this file as a study's source: `source: "
        ""
        f"{{hydro: {identity['directory']}/{CALIBRATED_FILE}}}`.\n"
        f"# Best training objective {a.best_value:.6g}; held-out objective "
        f"{np.mean(a.heldout_before):.6g} -> "
        f"{np.mean(a.heldout_after):.6g}.\n"
    )
    return header + yaml.safe_dump({"hydro": {k: float(v) for k, v in hydro.items()}}, sort_keys=False)


def overlay_frame(problem: CalibrationProblem, a: Analysis) -> pd.DataFrame:
    """Long-form trajectories of the first held-out episode: ``time_s, entry, value, trajectory`` (logged,
    source, calibrated replay) for the body state and the encoders."""
    ep = problem.held_out[0]
    pred = problem.predict([a.start, a.estimate], [ep])[:, 0]
    names = replay_state_names(ep.flippers)[: 7 + len(ep.flippers)]
    t = np.arange(ep.length + 1) * ep.control_period
    frames = []
    for label, states in (("logged", ep.states), ("source", pred[0]), ("calibrated", pred[1])):
        for j, name in enumerate(names):
            frames.append(
                pd.DataFrame({"time_s": t, "entry": name, "value": states[:, j], "trajectory": label})
            )
    out = pd.concat(frames, ignore_index=True)
    out.insert(0, "episode", ep.key)
    return out


def _overlay(df: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="paper")
    grid = sns.relplot(
        data=df,
        x="time_s",
        y="value",
        hue="trajectory",
        col="entry",
        col_wrap=3,
        kind="line",
        facet_kws={"sharey": False},
        height=1.9,
        aspect=1.5,
        hue_order=["logged", "source", "calibrated"],
        palette=["black", "tab:red", "tab:blue"],
    )
    grid.set_titles("{col_name}")
    title = f"held-out episode {df['episode'].iloc[0]}: logged, source and calibrated replay"
    grid.figure.suptitle(title, y=1.02)
    atomic_write(path, lambda tmp: grid.figure.savefig(tmp, dpi=90, bbox_inches="tight", format="png"))
    plt.close(grid.figure)


def _markdown(
    problem: CalibrationProblem, a: Analysis, table: pd.DataFrame, summary: Mapping[str, Any]
) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, bool | np.bool_):
            return "yes" if v else "**no**"
        if isinstance(v, float | np.floating):
            return f"{v:.4g}"
        return str(v)

    cols = [
        "parameter",
        "unit",
        "low",
        "high",
        "source",
        "estimate",
        "sd_curvature",
        "near_min",
        "near_max",
        "rise",
        "identifiable",
    ] + [c for c in ("true", "error_pct") if c in table.columns]
    lines = [
        "# Calibration report",
        "",
        f"Logs: {summary['episodes_train']} training and {summary['episodes_heldout']} held-out episodes "
        f"({summary['logs']}); hash `{summary['hash']}`. Sampler {summary['sampler']} (seed "
        f"{summary['seed']}), "
        f"{summary['trials']} trials ({summary['stopped']}); multiple shooting: "
        f"{summary['shooting_horizon'] or 'none'}.",
        "",
        "## Parameters",
        "",
        "`sd_curvature`: Gauss-Newton standard error (independent-noise assumption: a lower bound); "
        f"`near_min`/`near_max`: range of the {a.n_near} trials within the near-optimum band; "
        "`rise`: relative "
        "objective rise for a move of the identifiability step with the other parameters re-fitted.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for _, row in table.iterrows():
        lines.append("| " + " | ".join(fmt(row[c]) for c in cols) + " |")
    before, after = float(np.mean(a.heldout_before)), float(np.mean(a.heldout_after))
    lines += [
        "",
        "## Objective",
        "",
        "| | source | calibrated |",
        "|---|---|---|",
        f"| training objective | {a.train_before:.4g} | {a.best_value:.4g} |",
        f"| held-out objective (mean over episodes) | {before:.4g} | {after:.4g} |",
    ]
    for s in SIGNALS:
        lines.append(
            f"| held-out {s} RMS (x sensor noise) | {a.signals_before[s]:.3g} | {a.signals_after[s]:.3g} |"
        )
    lines += [
        "",
        f"Held-out error reduction: **{100 * a.heldout_reduction:.1f} %**. Per episode: `heldout.csv`. "
        f"Trajectories: `overlay.png`.",
        "",
        "## Warnings",
        "",
    ]
    lines += [f"- {w}" for w in a.warnings] or ["- none"]
    lines += [
        "",
        "## Cost",
        "",
        f"{summary['rollouts']} episode replays ({summary['simulated_seconds']:.0f} simulated seconds) in "
        f"{summary['search_seconds']:.1f} s of search: {summary['rollouts_per_second']:.1f} replays/s, "
        f"{summary['realtime_factor']:.0f}x real time ({summary['cpu']}).",
        "",
    ]
    return "\n".join(lines)


def write_outputs(
    directory: Path, problem: CalibrationProblem, a: Analysis, summary: Mapping[str, Any]
) -> dict[str, Path]:
    """Write every output file; returns them by kind."""
    table = parameter_table(problem, a)
    paths = {
        "calibrated": directory / CALIBRATED_FILE,
        "params": directory / "params.csv",
        "heldout": directory / "heldout.csv",
        "report": directory / "report.md",
        "overlay": directory / "overlay.png",
    }
    text = _calibrated_yaml(problem, a, summary)
    atomic_write(paths["calibrated"], lambda tmp: tmp.write_text(text))
    atomic_write(paths["params"], lambda tmp: table.to_csv(tmp, index=False))
    held = pd.DataFrame(
        {
            "episode": [ep.key for ep in problem.held_out],
            "objective_source": a.heldout_before,
            "objective_calibrated": a.heldout_after,
        }
    )
    atomic_write(paths["heldout"], lambda tmp: held.to_csv(tmp, index=False))
    md = _markdown(problem, a, table, summary)
    atomic_write(paths["report"], lambda tmp: tmp.write_text(md))
    traj = overlay_frame(problem, a)
    paths["overlay_data"] = directory / "overlay.csv"
    atomic_write(paths["overlay_data"], lambda tmp: traj.to_csv(tmp, index=False))
    _overlay(traj, paths["overlay"])
    return paths
