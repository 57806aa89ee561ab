"""Does a study run on Ray give the records a committed results directory holds?

Run: ``python bench/ray_equality.py RESULTS [--tasks 1] [--seeds 0] [--setups REAL-RAND/RAND ...]
[--workers 2] [--address HOST:PORT]``.

Re-runs a slice of ``RESULTS``'s own resolved study (``RESULTS/study.yaml``: the tasks, seeds and setups
given, everything else as the study ran) on a Ray cluster (a local one started here unless ``--address``
names one) into a temporary directory, then compares its records with the committed records of the same
units, column by column, without the wall times. A unit's records depend only on the study and the unit
(its seeds derive from the study seed, task and unit), so a slice reproduces the committed units exactly
when the executor does not change what runs: on the same machine (and same library versions) they are
equal bit for bit; another CPU may differ in the last digits through floating-point threading.

Prints the machine, the slice (units, target iterations), wall time, and per unit whether the records are
identical or the largest difference. Exits 1 when any unit differs.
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
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

from transfer.study import ResultsStore, run_study  # noqa: E402

TIMING = ["fit_seconds", "optimise_seconds", "episode_seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path)
    parser.add_argument("--tasks", type=int, nargs="+", default=None, help="default: the study's first task")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="default: the study's first seed")
    parser.add_argument("--setups", nargs="+", default=None, help="default: the study's setups")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--address", default=None, help="a running Ray cluster (default: start a local one)")
    args = parser.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}", flush=True)

    store = ResultsStore(args.results)
    study = store.study()
    committed = store.records().drop(columns=TIMING)
    with tempfile.TemporaryDirectory(prefix="ray-equality-") as tmp:
        out = Path(tmp) / "ray"
        data = study.model_dump()
        data["output"] = str(out)
        data["tasks"] = args.tasks or study.tasks[:1]
        data["seeds"] = args.seeds or study.seeds[:1]
        if args.setups:
            data["setups"] = args.setups
        data["executor"] = {
            **data["executor"],
            "kind": "ray",
            "workers": args.workers,
            "address": args.address,
        }
        sliced = type(study).model_validate(data)
        print(
            f"slice of {args.results}: tasks {sliced.tasks}, seeds {sliced.seeds}, "
            f"{len(sliced.setups)} setups, {sliced.learning.target_iterations} target iterations",
            flush=True,
        )
        started = time.time()
        run_study(sliced, progress=False)
        wall = time.time() - started
        got = ResultsStore(out).records().drop(columns=TIMING)
    units = sorted(set(got["unit"]))
    print(f"ray: {len(units)} units in {wall:.0f} s")
    differ = 0
    for unit in units:
        a = got[got["unit"] == unit].reset_index(drop=True)
        b = committed[committed["unit"] == unit].reset_index(drop=True)
        if b.empty:
            print(f"  {unit}: not in the committed records")
            differ += 1
            continue
        try:
            pd.testing.assert_frame_equal(a, b, check_exact=True)
            print(f"  {unit}: identical ({len(a)} records)")
        except AssertionError:
            num = [c for c in a.columns if pd.api.types.is_float_dtype(a[c])]
            worst = max(
                float(np.nanmax(np.abs(a[c].to_numpy() - b[c].to_numpy())))
                if len(a) == len(b)
                else float("inf")
                for c in num
            )
            print(f"  {unit}: DIFFERS (largest difference {worst:.3g})")
            differ += 1
    print(f"{len(units) - differ}/{len(units)} units identical to the committed records")
    sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
