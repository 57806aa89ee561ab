"""Final-yaw pass rates per learning iteration, from ``bench/learn_swimmer.py --out`` directories.

Run: ``python bench/criterion_rates.py NAME=DIR[,DIR ...] [NAME=DIR ...] [--tolerance DEG] [--target DEG]``.

The criterion's yaw half reads one episode, the last; across seeds its pass count has a chance spread of
about +-2.3 on 24 seeds. The rate over several late iterations uses more of each run, so it tells
configurations apart sooner. For each named configuration this prints the seeds whose 10 (or however
many) iterations are all there, the fraction of them within ``--tolerance`` of the target at the last
iteration and pooled over iterations 6 to the last, the median error there, the mean episode loss of the
last three iterations, and the rate at every iteration.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from transfer.report import wilson_interval


def load_runs(dirs: list[Path]) -> pd.DataFrame:
    """The learned iterations of every per-seed CSV (``task*_seed*.csv``, not the states) under ``dirs``."""
    frames = []
    for d in dirs:
        if not d.is_dir():
            raise SystemExit(f"{d}: not a directory (give learn_swimmer.py --out directories)")
        for f in sorted(d.glob("task*_seed*.csv")):
            if f.name.endswith("_states.csv"):
                continue
            x = pd.read_csv(f)
            frames.append(x[x.kind == "learned"])
    if not frames:
        raise SystemExit(f"no learning-curve CSVs in {', '.join(map(str, dirs))}")
    return pd.concat(frames, ignore_index=True)


def yaw_error_deg(final_yaw_deg: pd.Series, target_deg: float) -> pd.Series:
    """Absolute heading error, degrees in [0, 180] (headings wrap)."""
    return np.abs((final_yaw_deg - target_deg + 180.0) % 360.0 - 180.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("runs", nargs="+", metavar="NAME=DIR[,DIR]")
    parser.add_argument("--tolerance", type=float, default=20.0, help="degrees (issue 3: 20)")
    parser.add_argument("--target", type=float, default=180.0, help="target yaw, degrees (task 1: 180)")
    args = parser.parse_args()
    for item in args.runs:
        name, sep, dirs = item.partition("=")
        if not sep:
            raise SystemExit(f"give NAME=DIR[,DIR], got {item!r}")
        x = load_runs([Path(d) for d in dirs.split(",")])
        last = int(x.iteration.max())
        complete = x.groupby("seed").iteration.max()
        x = x[x.seed.isin(complete[complete == last].index)]
        x = x.assign(err=yaw_error_deg(x.final_yaw_deg, args.target))
        ok = x.err < args.tolerance
        first = min(6, last)
        late = x.iteration >= first
        per_iteration = " ".join(f"{ok[x.iteration == i].mean():.2f}" for i in range(1, last + 1))
        n_last, k_last = int((x.iteration == last).sum()), int(ok[x.iteration == last].sum())
        lo, hi = wilson_interval(k_last, n_last)
        print(
            f"{name}: {x.seed.nunique()} seeds; within {args.tolerance:g} deg at iteration {last} "
            f"{k_last}/{n_last} = {k_last / n_last:.2f} (95 % Wilson {lo:.2f}-{hi:.2f}), "
            f"over iterations {first}-{last} {ok[late].mean():.2f} "
            f"(median error {x.err[late].median():.1f} deg); mean loss of the last three "
            f"{x.episode_loss[x.iteration > last - 3].mean():.2f}\n  per iteration: {per_iteration}"
        )
        if "yaw_max_abs_z" in x and x.yaw_max_abs_z[late].notna().any():
            y = x[late]
            miss = np.abs(y.final_yaw_deg - y.predicted_final_yaw_deg)
            print(
                f"  the search's prediction, iterations {first}-{last}: predicted final-yaw sd median "
                f"{y.predicted_final_yaw_sd_deg.median():.1f} deg against a median miss of "
                f"{miss.median():.1f} deg; largest |z| of the yaw per episode median "
                f"{y.yaw_max_abs_z.median():.1f}, above 3 in "
                f"{(y.yaw_max_abs_z > 3).mean():.0%} of episodes"
            )


if __name__ == "__main__":
    main()
