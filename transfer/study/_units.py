"""Work units and their dependency graph.

A study is cut into units, each run once, in dependency order, on any executor:

=================  ======================================================  ===========================
unit kind          what it does                                            needs
=================  ======================================================  ===========================
``target-rand``    J random-command episodes on the target (REAL-RAND)     -
``source-rand``    J random-command episodes on the simulator (SIM-RAND)   -
``sim-from-sim``   PILCO in the simulator from SIM-RAND, ``sim_iterations``  ``source-rand``
                   iterations: gives SIM-FROM-SIM and SIM-ALL
``sim-from-real``  PILCO in the simulator from REAL-RAND, ``sim_iterations``  ``target-rand``
                   iterations: gives SIM-FROM-REAL and MIXED-ALL
``target``         PILCO on the target for one setup, ``target_iterations``  what the setup uses
=================  ======================================================  ===========================

There is one unit of each shared kind per (task, seed), made only if some setup needs it, and shared by
every setup that does: a simulated run is never repeated per setup. A ``target`` unit exists per
(setup, task, seed).

Iteration numbering in a ``target`` unit: iteration ``k >= 1`` is the ``k``-th target episode whose
policy was optimised on the target's GP model. A setup whose initial policy is not random first runs that
policy once, as it is, on the target: iteration ``0``. (A random initial policy has no iteration 0; the
random bootstrap episodes are the seed experience, not iterations.)

Seeds: every unit's learner seed is derived from (study seed, task, unit kind) only, so all setups of one
(task, seed) share their random episodes and their learner seed: comparisons between setups are paired.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transfer.study._config import Setup, Study

SHARED_KINDS: tuple[str, ...] = ("target-rand", "source-rand", "sim-from-sim", "sim-from-real")
_KIND_CODE = {"target-rand": 1, "source-rand": 2, "sim-from-sim": 3, "sim-from-real": 4, "target": 5}
_DEPS = {"sim-from-sim": ("source-rand",), "sim-from-real": ("target-rand",)}


@dataclass(frozen=True)
class Unit:
    """One work unit.

    Args:
        kind: ``target-rand``, ``source-rand``, ``sim-from-sim``, ``sim-from-real`` or ``target``.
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
        return tuple(Unit(k, self.task, self.seed).id for k in _DEPS.get(self.kind, ()))

    @property
    def uses_target(self) -> bool:
        """Whether the unit runs episodes on the target robot (it queues in single-robot mode)."""
        return self.kind in ("target-rand", "target")

    def planned_iterations(self, study: Study) -> int:
        """Iterations (episodes for ``*-rand``) the unit will record when finished."""
        if self.kind.endswith("-rand"):
            return study.learning.bootstrap_episodes
        if self.kind.startswith("sim-"):
            return study.learning.sim_iterations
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
    needed = study.sim_runs_needed
    # sim-from-real needs target-rand even when no setup seeds from REAL-RAND directly.
    if "sim-from-real" in needed:
        needed = needed | {"target-rand"}
    if "sim-from-sim" in needed:
        needed = needed | {"source-rand"}
    units: list[Unit] = []
    for kind in SHARED_KINDS:
        if kind in needed:
            units += [Unit(kind, t, s) for t in study.tasks for s in study.seeds]
    for setup in study.setups:
        units += [Unit("target", t, s, setup) for t in study.tasks for s in study.seeds]
    return units
