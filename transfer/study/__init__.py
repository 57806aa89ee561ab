"""The transfer study engine: a study YAML → every transfer setup on source and target → Table I.

Public surface (everything else is private)::

    from transfer.study import load_study, run_study

    study = load_study("studies/quickstart.yaml", overrides={"executor.workers": 2})
    run = run_study(study, report=True)          # or: swimgait run studies/quickstart.yaml
    run.records                                   # every iteration record (a DataFrame)

- :func:`load_study` / :class:`Study`: the validated study (schema in ``transfer.study._config``).
  **Precedence: built-in defaults < the study YAML < command-line flags** (``overrides``).
- :func:`run_study` / :func:`resume_study`: run or continue a study on an executor (``process`` — the
  default local process pool —, ``ray``, or ``serial``); re-running skips finished work.
- :class:`ResultsStore`: the results directory (layout in ``transfer.study._store``).
- :func:`merge_results`: finished slices of one study (fewer seeds, tasks or setups each, run apart; or of
  other studies that compute its units the same way) merged into one results directory that every report
  reads.
- :func:`plan_units` / :class:`Unit`: the work units and their dependencies, including the iteration
  numbering (iteration 0 = a non-random initial policy run as is; iteration k >= 1 = the k-th episode of
  a policy optimised on the target's model).

The transfer setups (Meger et al. 2015, Sec. IV-D): seed experience ``REAL-RAND`` (J random episodes on
the target), ``SIM-RAND`` (J random episodes in the simulator), ``SIM-ALL`` (all experience of the
simulated run from SIM-RAND), ``MIXED-ALL`` (REAL-RAND plus the trace of the simulated run bootstrapped
from it); initial policy ``RAND``, ``SIM-FROM-SIM`` (the simulated run from SIM-RAND), ``SIM-FROM-REAL``
(the simulated run from REAL-RAND). The two simulated runs per (task, seed) are computed once and shared
by every setup.

Beyond the paper (``docs/beyond-table1.md``): the same sources drawn from the *calibrated* simulator
(``SIM-CAL-RAND``, ``SIM-CAL-ALL``, ``MIXED-CAL-ALL``, ``SIM-CAL-FROM-SIM``, ``SIM-CAL-FROM-REAL``; the
source fitted in the loop to each (task, seed)'s REAL-RAND episodes, per the study's ``calibration``), and
a prior mean of the target's dynamics GP fitted to a simulator's experience, named as a third part
(``REAL-RAND/RAND/GP-SIM-PRIOR``, ``.../GP-SIM-CAL-PRIOR``). The names are tabled in
``transfer.study._config``; calibrations and priors are shared units too.
"""

from transfer.study._config import (
    EXPERIENCES,
    INITIAL_POLICIES,
    PAPER_SETUPS,
    PRIOR_MEANS,
    Setup,
    Study,
    load_study,
    parse_override,
    study_from_dict,
    study_from_yaml,
)
from transfer.study._engine import StudyError, StudyRun, make_report, resume_study, run_study, study_status
from transfer.study._executors import Executor, ProcessExecutor, RayExecutor, SerialExecutor, make_executor
from transfer.study._merge import merge_results
from transfer.study._store import ResultsError, ResultsStore
from transfer.study._units import Unit, plan_units

__all__ = [
    "EXPERIENCES",
    "INITIAL_POLICIES",
    "PAPER_SETUPS",
    "PRIOR_MEANS",
    "Executor",
    "ProcessExecutor",
    "RayExecutor",
    "ResultsError",
    "ResultsStore",
    "SerialExecutor",
    "Setup",
    "Study",
    "StudyError",
    "StudyRun",
    "Unit",
    "load_study",
    "make_executor",
    "make_report",
    "merge_results",
    "parse_override",
    "plan_units",
    "resume_study",
    "run_study",
    "study_from_dict",
    "study_from_yaml",
    "study_status",
]
