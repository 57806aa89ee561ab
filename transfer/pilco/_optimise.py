"""Policy optimisation: L-BFGS (strong Wolfe line search) with restarts and budgets.

Each start runs ``torch.optim.LBFGS`` on the policy's parameters until it converges, uses up
``max_iterations`` L-BFGS iterations (each one line search: pilcoV0.9's positive ``opt.length``) or
``max_evaluations`` objective evaluations (pilcoV0.9's negative ``opt.length``; default torch's own cap of
1.25 x ``max_iterations``), or the shared wall-clock budget ``max_seconds`` runs out (a clock that ends
searches makes the results depend on the machine's speed and load; a warning says so when it happens). Every
objective evaluation with a finite value and finite gradient is a candidate; the best one over all starts is
loaded into the policy at the end, so the policy never ends with non-finite parameters. A *bad* trial point
(non-finite objective or gradient, or an exception such as a failed Cholesky or an indefinite covariance,
typical of wild line-search extrapolations) is reported to L-BFGS as a high value with zero slope so the
line search backs off; a start ends after ``max_bad_trials`` bad points in a row, or at a bad starting
point. An exception at the very first evaluation of the first start propagates (a real error). Results
are reproducible when the iteration budget, not the clock, ends each start.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from transfer.pilco._policy import BasePolicy

log = logging.getLogger(__name__)


class _StopStart(Exception):
    """Internal: end the current start (non-finite value, or the clock ran out)."""


@dataclass
class OptimiseResult:
    """Outcome of :func:`optimise_policy`.

    Args:
        objective: best objective found (``inf`` if no evaluation was finite).
        initial_objective: objective at the initial parameters (``nan`` if not finite).
        params: flat best parameters (loaded into the policy).
        n_evaluations: objective evaluations over all starts.
        seconds: wall-clock time spent.
        best_start: index of the start that gave the best objective (0 = the initial parameters).
        start_objectives: best objective of each start.
        stopped_by_clock: whether the time budget ended the search.
        n_bad_trials: trial points with a non-finite value or gradient, or an exception.
    """

    objective: float
    initial_objective: float
    params: np.ndarray
    n_evaluations: int
    seconds: float
    best_start: int
    start_objectives: list[float] = field(default_factory=list)
    stopped_by_clock: bool = False
    n_bad_trials: int = 0


class _Search:
    """State shared by the starts of one :func:`optimise_policy` call."""

    def __init__(self, policy: BasePolicy, objective: Callable[[], Tensor], max_seconds: float,
                 penalty: float, max_bad_trials: int) -> None:
        self.policy, self.objective = policy, objective
        self.params = list(policy.parameters())
        self.max_seconds, self.penalty, self.max_bad_trials = max_seconds, penalty, max_bad_trials
        self.t0 = time.perf_counter()
        self.best_value, self.best_params, self.best_start = float("inf"), policy.get_params(), 0
        self.n_evals = self.n_bad = 0
        self.initial_value = float("nan")
        self.clock = False

    def out_of_time(self) -> bool:
        if time.perf_counter() - self.t0 >= self.max_seconds:
            self.clock = True
        return self.clock

    def run_start(
        self, k: int, max_iterations: int, history_size: int, max_evaluations: int | None = None
    ) -> float:
        """One L-BFGS run from the policy's current parameters; returns its best value."""
        opt = torch.optim.LBFGS(
            self.params, lr=1.0, max_iter=max_iterations, max_eval=max_evaluations,
            history_size=history_size,
            line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12,
        )
        this = {"value": float("inf"), "evals": 0, "bad_run": 0}

        def closure() -> Tensor:
            if self.out_of_time():
                raise _StopStart("time budget")
            opt.zero_grad()
            first = this["evals"] == 0
            why = ""
            try:
                value = self.objective()
                self.n_evals += 1
                this["evals"] += 1
                if torch.isfinite(value):
                    value.backward()
                    if all(p.grad is None or bool(torch.all(torch.isfinite(p.grad))) for p in self.params):
                        v = float(value.detach())
                        if self.n_evals == 1:
                            self.initial_value = v
                        this["value"] = min(this["value"], v)
                        this["bad_run"] = 0
                        if v < self.best_value:
                            self.best_value, self.best_start = v, k
                            self.best_params = self.policy.get_params()
                        return value
                    why = "non-finite gradient"
                else:
                    why = f"objective {value.item()}"
            except (RuntimeError, ValueError) as exc:  # a failed Cholesky, an indefinite covariance, ...
                if k == 0 and first:
                    raise  # fails at the starting point: a real error, not a wild trial point
                why = f"{type(exc).__name__}: {exc}"
            # a bad trial point: report a high value with zero slope so the line search backs off
            self.n_bad += 1
            this["bad_run"] += 1
            log.debug("start %d: bad trial point (%s)", k, why)
            if first or this["bad_run"] > self.max_bad_trials:
                raise _StopStart(why)
            opt.zero_grad(set_to_none=False)
            ref = this["value"] if math.isfinite(this["value"]) else 0.0
            return torch.tensor(ref + self.penalty * (1.0 + abs(ref)), dtype=torch.float64)

        try:
            opt.step(closure)
        except _StopStart as why:
            log.info("start %d stopped: %s", k, why)
        log.info("start %d: best objective %.6g", k, this["value"])
        return this["value"]


def optimise_policy(
    policy: BasePolicy,
    objective: Callable[[], Tensor],
    *,
    max_iterations: int = 100,
    restarts: int = 0,
    max_seconds: float = float("inf"),
    restart_params: Callable[[int], np.ndarray] | None = None,
    history_size: int = 50,
    penalty: float = 10.0,
    max_bad_trials: int = 10,
    plateau: float = float("inf"),
    plateau_restarts: int = 0,
    max_evaluations: int | None = None,
    restart_above: float = -float("inf"),
) -> OptimiseResult:
    """Minimise ``objective()`` over ``policy``'s parameters.

    Args:
        policy: optimised in place; ends holding the best parameters found.
        objective: scalar tensor function of the policy's current parameters (e.g. a rollout's ``J``).
        max_iterations: L-BFGS iterations per start.
        restarts: extra starts after the one from the policy's current parameters.
        max_seconds: wall-clock budget for all starts together, seconds.
        restart_params: ``restart_params(k)`` gives the flat initial parameters of start ``k >= 1``
            (required when ``restarts > 0``).
        history_size: L-BFGS memory.
        penalty: a bad trial point (non-finite value or gradient, or an exception) is reported as the
            start's best value plus ``penalty * (1 + |best|)`` with a zero gradient, so the line search
            shrinks its step instead of failing.
        max_bad_trials: a start ends after this many bad trial points in a row (or a bad first point).
        plateau: an objective value at or above which the search counts as stuck on the loss's saturated
            plateau (where the gradient vanishes and L-BFGS stops within an evaluation or two).
        plateau_restarts: at most this many further starts from ``restart_params`` while the best value
            found is at or above ``plateau`` (after the ``restarts``); they stop as soon as one gets below.
        max_evaluations: objective evaluations per start (``None``: torch's 1.25 x ``max_iterations``).
        restart_above: the ``restarts`` run only while the best value found is at or above this (a search
            whose first start already found a good enough policy skips them); default: always.

    Returns:
        :class:`OptimiseResult`.
    """
    if (restarts > 0 or plateau_restarts > 0) and restart_params is None:
        raise ValueError("restart_params is needed when restarts > 0 or plateau_restarts > 0")
    search = _Search(policy, objective, max_seconds, penalty, max_bad_trials)
    start_best: list[float] = []
    for k in range(restarts + 1 + plateau_restarts):
        if k > restarts and not search.best_value >= plateau:
            break
        if 0 < k <= restarts and search.best_value < restart_above:
            continue  # good enough already: skip the restarts (plateau starts keep their own rule)
        if search.out_of_time():
            break
        if k > 0:
            policy.set_params(restart_params(k))  # type: ignore[misc]
        start_best.append(search.run_start(k, max_iterations, history_size, max_evaluations))
        if search.clock:
            break
    policy.set_params(search.best_params)
    if search.clock:
        log.warning(
            "the policy search stopped on its %.0f s clock before its iteration budget: its result depends "
            "on this machine's speed and load (raise max_seconds, or lower max_iterations, to make it "
            "reproducible)", max_seconds,
        )
    return OptimiseResult(
        objective=search.best_value,
        initial_objective=search.initial_value,
        params=search.best_params,
        n_evaluations=search.n_evals,
        seconds=time.perf_counter() - search.t0,
        best_start=search.best_start,
        start_objectives=start_best,
        stopped_by_clock=search.clock,
        n_bad_trials=search.n_bad,
    )
