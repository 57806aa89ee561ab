"""bench/paired_differences.py: seed-paired differences and their bootstrap interval."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pandas as pd

BENCH = Path(__file__).resolve().parents[1] / "bench" / "paired_differences.py"
_spec = importlib.util.spec_from_file_location("paired_differences", BENCH)
paired = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(paired)


def _records() -> pd.DataFrame:
    rows = []
    for seed in (4, 5, 6):
        for task in (1, 3):
            for it in (0, 1, 2, 3):
                for setup, offset in (("REAL-RAND/RAND", 0.0), ("MIXED-ALL/SIM-FROM-REAL", -1.0 - seed)):
                    rows.append({"kind": "target", "phase": "initial" if it == 0 else "learning",
                                 "setup": setup, "task": task, "seed": seed, "iteration": it,
                                 "episode_loss": 10.0 + task + it + offset})
    rows.append({"kind": "sim-from-sim", "phase": "learning", "setup": None, "task": 1, "seed": 4,
                 "iteration": 1, "episode_loss": 99.0})  # not a target run: left out
    return pd.DataFrame(rows)


def test_per_seed_means_the_learning_iterations_of_target_runs_only() -> None:
    m = paired.per_seed(_records())
    assert list(m.columns) == [4, 5, 6]
    assert m.loc[("REAL-RAND/RAND", 3), 4] == 10.0 + 3 + 2.0  # iterations 1-3, the initial policy left out
    assert m.loc[("MIXED-ALL/SIM-FROM-REAL", 1), 6] == 11.0 + 2.0 - 7.0
    late = paired.per_seed(_records(), first=3, last=3)
    assert late.loc[("REAL-RAND/RAND", 1), 5] == 14.0


def test_the_script_prints_the_paired_tables(tmp_path) -> None:
    _records().to_parquet(tmp_path / "records.parquet")
    out = subprocess.run([sys.executable, str(BENCH), str(tmp_path), "--resamples", "500"],
                         capture_output=True, text=True, check=True).stdout
    assert "| MIXED-ALL/SIM-FROM-REAL | 8.00 | **-6.00 [" in out  # -(1 + seed), seeds 4-6
    assert "3 of 3 | -5.00 / -6.00 / -7.00 |" in out
    bad = subprocess.run([sys.executable, str(BENCH), str(tmp_path), "--baseline", "NONE/RAND"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "NONE/RAND" in bad.stderr and "REAL-RAND/RAND" in bad.stderr
