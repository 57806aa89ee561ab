"""Where trials are evaluated: in this process, in worker processes, or as Ray tasks.

Each returns the same values in the same order (the replay is deterministic), so the choice changes only
the wall time. ``serial`` replays a whole batch of settings in one batched ``mujoco.rollout`` call per
control period; ``process`` and ``ray`` give each worker one setting (its episodes batched).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from sim.errors import ConfigError
from transfer._ray import init_ray
from transfer.calibration._config import ExecutionSection
from transfer.calibration._problem import CalibrationProblem

__all__ = ["Executor", "make_executor"]

_WORKER_PROBLEM: CalibrationProblem | None = None


def _init_worker(problem: CalibrationProblem) -> None:
    global _WORKER_PROBLEM
    _WORKER_PROBLEM = problem


def _evaluate_one(setting: Mapping[str, float]) -> float:
    assert _WORKER_PROBLEM is not None
    return float(_WORKER_PROBLEM.evaluate([setting]).objective[0])


class Executor:
    """Evaluates batches of settings on a problem's training episodes.

    Args:
        problem: the calibration problem.
    """

    def __init__(self, problem: CalibrationProblem) -> None:
        self.problem = problem
        self.rollouts = 0
        """Episode replays run so far (settings x training episodes)."""

    def __call__(self, settings: Sequence[Mapping[str, float]]) -> list[float]:
        """Objective of each setting, in order (inf where the replay diverged)."""
        values = self._map(settings)
        self.rollouts += len(settings) * len(self.problem.train)
        return values

    def _map(self, settings: Sequence[Mapping[str, float]]) -> list[float]:
        return [float(v) for v in self.problem.evaluate(settings).objective]

    def close(self) -> None:
        """Release workers."""


class _ProcessExecutor(Executor):
    def __init__(self, problem: CalibrationProblem, workers: int) -> None:
        super().__init__(problem)
        self._pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(problem,),
        )

    def _map(self, settings: Sequence[Mapping[str, float]]) -> list[float]:
        return list(self._pool.map(_evaluate_one, [dict(s) for s in settings]))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class _RayExecutor(Executor):
    def __init__(self, problem: CalibrationProblem, workers: int, address: str | None) -> None:
        super().__init__(problem)
        try:
            import ray
        except ImportError:
            raise ConfigError("execution.executor: ray needs Ray; pip install -e '.[ray]'") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            init_ray(ray, address, workers)
        self._problem_ref = ray.put(problem)

        @ray.remote(num_cpus=1)
        def evaluate(problem: CalibrationProblem, setting: dict[str, float]) -> float:
            return float(problem.evaluate([setting]).objective[0])

        self._remote: Any = evaluate

    def _map(self, settings: Sequence[Mapping[str, float]]) -> list[float]:
        refs = [self._remote.remote(self._problem_ref, dict(s)) for s in settings]
        return [float(v) for v in self._ray.get(refs)]

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()


def make_executor(problem: CalibrationProblem, execution: ExecutionSection) -> Executor:
    """The executor ``execution`` names (``process`` with one worker runs in this process)."""
    if execution.executor == "ray":
        return _RayExecutor(problem, execution.workers, execution.address)
    if execution.executor == "process" and execution.workers > 1:
        return _ProcessExecutor(problem, execution.workers)
    return Executor(problem)
