"""Work units and their dependency graph.

A study is cut into units, each run once, in dependency order, on any executor:

=================  ==========================================================  =========================
unit kind          what it does                                                needs
=================  ==========================================================  =========================
``target-rand``    J random-command episodes on the target (REAL-RAND)         -
``source-rand``    J random-command episodes on the simulator (SIM-RAND)       -
``sim-from-sim``   PILCO in the simulator from SIM-RAND, ``sim_iterations``    ``source-rand``
                   iterations: gives SIM-FROM-SIM and SIM-ALL
``sim-from-real``  PILCO in the simulator from REAL-RAND: gives SIM-FROM-REAL  ``target-rand``
                   and MIXED-ALL
``calibration``    the source simulator's HydroParams fitted to the REAL-RAND  ``target-rand``
                   episodes (``transfer.calibration``; ``calibrated.yaml``)
``cal-rand``       J random-command episodes on the calibrated simulator       ``calibration``
                   (SIM-CAL-RAND)
``cal-from-sim``   PILCO in the calibrated simulator from SIM-CAL-RAND: gives  ``cal-rand``,
                   SIM-CAL-FROM-SIM and SIM-CAL-ALL                            ``calibration``
``cal-from-real``  PILCO in the calibrated simulator from REAL-RAND: gives     ``target-rand``,
                   SIM-CAL-FROM-REAL and MIXED-CAL-ALL                         ``calibration``
``prior-sim``      a GP fitted to ``sim-from-sim``'s experience (GP-SIM-PRIOR)  ``sim-from-sim``
``prior-cal``      a GP fitted to ``cal-from-sim``'s experience                ``cal-from-sim``
                   (GP-SIM-CAL-PRIOR)
``target``         PILCO on the target for one setup, ``target_iterations``    what the setup uses
=================  ==========================================================  =========================

There is one unit of each shared kind per (task, seed), made only if some setup needs it (directly or
through another shared unit), and shared by every setup that does: a simulated run, a calibration or a
prior is never repeated per setup. A ``target`` unit exists per (setup, task, seed).

Iteration numbering in a ``target`` unit: iteration ``k >= 1`` is the ``k``-th target episode whose
policy was optimised on the target's GP model. A setup whose initial policy is not random first runs that
policy once, as it is, on the target: iteration ``0``. (A random initial policy has no iteration 0; the
random bootstrap episodes are the seed experience, not iterations.)

Seeds: every unit's learner seed is derived from (study seed, task, unit kind) only, so all setups of one
(task, seed) share their random episodes and their learner seed: comparisons between setups are paired.
A run on the calibrated simulator has the seed of its uncalibrated twin (``cal-rand`` that of
``source-rand``, ``cal-from-sim`` that of ``sim-from-sim``, ``cal-from-real`` that of ``sim-from-real``):
they draw the same random commands and episode seeds and differ only in the simulator's parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from transfer.study._config import Setup, Study

SHARED_KINDS: tuple[str, ...] = (
    "target-rand", "source-rand", "sim-from-sim", "sim-from-real",
    "calibration", "cal-rand", "cal-from-sim", "cal-from-real", "prior-sim", "prior-cal",
)
"""The shared unit kinds, in dependency order."""

RANDOM_KINDS = frozenset({"target-rand", "source-rand", "cal-rand"})
"""Units of J random-command episodes."""

SIM_RUN_KINDS = frozenset({"sim-from-sim", "sim-from-real", "cal-from-sim", "cal-from-real"})
"""Learning runs in a simulator (source or calibrated): each hands a policy and its experience on."""

CALIBRATED_KINDS = frozenset({"cal-rand", "cal-from-sim", "cal-from-real"})
"""Units that run on the calibrated simulator."""

PRIOR_KINDS = frozenset({"prior-sim", "prior-cal"})
"""Units that fit a GP prior mean to a simulated run's experience."""

_KIND_CODE = {
    "target-rand": 1, "source-rand": 2, "sim-from-sim": 3, "sim-from-real": 4, "target": 5,
    # a calibrated run shares its uncalibrated twin's seed (module docstring)
    "cal-rand": 2, "cal-from-sim": 3, "cal-from-real": 4,
    "calibration": 6, "prior-sim": 7, "prior-cal": 7,
}
_DEPS = {
    "sim-from-sim": ("source-rand",),
    "sim-from-real": ("target-rand",),
    "calibration": ("target-rand",),
    "cal-rand": ("calibration",),
    "cal-from-sim": ("calibration", "cal-rand"),
    "cal-from-real": ("target-rand", "calibration"),
    "prior-sim": ("sim-from-sim",),
    "prior-cal": ("cal-from-sim",),
}


def shared_closure(kinds: frozenset[str] | set[str]) -> frozenset[str]:
    """The shared unit kinds ``kinds`` read, directly or through each other, ``kinds`` included.

    Args:
        kinds: shared unit kinds (:data:`SHARED_KINDS`), e.g. a setup's :attr:`Setup.needs`.

    Returns:
        ``kinds`` and every kind they depend on (``calibration`` and ``sim-from-real`` read
        ``target-rand``; ``cal-from-sim`` reads ``calibration`` and ``cal-rand``; ...).
    """
    out = set(kinds)
    todo = list(kinds)
    while todo:
        for dep in _DEPS.get(todo.pop(), ()):
            if dep not in out:
                out.add(dep)
                todo.append(dep)
    return frozenset(out)


def reads_target_episodes(setup: Setup) -> bool:
    """Whether a target run of ``setup`` reads the target's random episodes (REAL-RAND), as data or through a
    unit made from them (a simulated run from REAL-RAND, a calibration against them)."""
    return "target-rand" in shared_closure(setup.needs)


@dataclass(frozen=True)
class Unit:
    """One work unit.

    Args:
        kind: one of :data:`SHARED_KINDS` or ``target``.
        task: task number.
        seed: the study seed.
        setup: the transfer setup (``target`` units only).
    """

    kind: str
    task: int
    seed: int
    setup: Setup | None = None

    @property
    def id(self) -> str:
        """File-name-safe id (``target-rand_task1_seed0``, ``target_REAL-RAND__RAND_task1_seed0``)."""
        middle = f"_{self.setup.slug}" if self.setup is not None else ""
        return f"{self.kind}{middle}_task{self.task}_seed{self.seed}"

    @property
    def deps(self) -> tuple[str, ...]:
        """Ids of the units this one reads."""
        if self.kind == "target":
            assert self.setup is not None
            return tuple(Unit(k, self.task, self.seed).id for k in SHARED_KINDS if k in self.setup.needs)
        deps = _DEPS.get(self.kind, ())
        return tuple(Unit(k, self.task, self.seed).id for k in SHARED_KINDS if k in deps)

    @property
    def uses_target(self) -> bool:
        """Whether the unit runs episodes on the target robot (it queues in single-robot mode)."""
        return self.kind in ("target-rand", "target")

    def planned_iterations(self, study: Study) -> int:
        """Iterations (episodes for ``*-rand``; one step for a calibration or a prior) the unit will record
        when finished."""
        if self.kind in RANDOM_KINDS:
            return study.learning.bootstrap_episodes
        if self.kind in SIM_RUN_KINDS:
            return study.learning.sim_iterations
        if self.kind == "calibration" or self.kind in PRIOR_KINDS:
            return 1
        assert self.setup is not None
        return study.learning.target_iterations + (0 if self.setup.policy == "RAND" else 1)

    def learner_seed(self) -> int:
        """The learner's seed: a function of (study seed, task, kind) only (see the module docstring)."""
        entropy = [self.seed, self.task, _KIND_CODE[self.kind], 0x5717]
        return int(np.random.SeedSequence(entropy).generate_state(1)[0])

    def to_dict(self) -> dict:
        """Plain form (for sending to workers)."""
        return {
            "kind": self.kind,
            "task": self.task,
            "seed": self.seed,
            "setup": None if self.setup is None else self.setup.name,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Unit:
        """Inverse of :meth:`to_dict`."""
        setup = None if data.get("setup") is None else Setup.model_validate(data["setup"])
        return cls(data["kind"], int(data["task"]), int(data["seed"]), setup)


def plan_units(study: Study) -> list[Unit]:
    """All units of a study, in a dependency-respecting order (shared units first).

    Args:
        study: the resolved study.

    Returns:
        Units such that every unit's dependencies come before it.
    """
    needed = set(study.sim_runs_needed)
    # and what those read in turn (sim-from-real needs target-rand even when no setup seeds from it)
    for kind in reversed(SHARED_KINDS):
        if kind in needed:
            needed |= set(_DEPS.get(kind, ()))
    units: list[Unit] = []
    for kind in SHARED_KINDS:
        if kind in needed:
            units += [Unit(kind, t, s) for t in study.tasks for s in study.seeds]
    for setup in study.setups:
        units += [Unit("target", t, s, setup) for t in study.tasks for s in study.seeds]
    return units


def units_finished_by_records(study: Study, records: pd.DataFrame) -> set[str]:
    """The units of ``study`` that a results directory's records show finished, for a directory kept without
    its ``units/`` folder (committed results, a merge): every unit that records its iterations and has all
    it planned (:meth:`Unit.planned_iterations`), and every calibration or prior fit (they record none)
    whose (task, seed)'s recording units all finished.

    Args:
        study: the directory's study.
        records: its ``records.parquet`` (``unit`` column; one row per recorded iteration).
    """
    counts = records.groupby("unit").size().to_dict() if len(records) else {}
    units = plan_units(study)
    silent = {"calibration"} | PRIOR_KINDS
    done = {u.id for u in units
            if u.kind not in silent and counts.get(u.id, 0) >= u.planned_iterations(study)}
    complete = {(u.task, u.seed) for u in units}
    for u in units:
        if u.kind not in silent and u.id not in done:
            complete.discard((u.task, u.seed))
    return done | {u.id for u in units if u.kind in silent and (u.task, u.seed) in complete}
