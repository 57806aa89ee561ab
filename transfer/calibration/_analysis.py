"""What a finished search says: estimates, their uncertainty, identifiability, misspecification.

- **Uncertainty, two ways.** (1) The spread of the trials near the optimum (objective within
  ``report.near_optimum`` of the best, relative): what the search saw. (2) The local curvature: the
  Jacobian ``G`` of the weighted normalised residual vector at the estimate (central differences, 1 % of
  each range), the Gauss-Newton Hessian ``H = 2 G^T G`` of the objective, and the covariance
  ``J_best / N (G^T G)^-1`` (``N`` compared readings): the standard errors of independent sensor noise.
  Trajectory residuals are correlated in time, so these standard errors are a lower bound.
- **Identifiability.** With the quadratic model, moving parameter ``i`` by ``d`` (``report.identifiability_
  step`` of its estimate) and re-fitting the others raises the objective by ``d^2 / (G^T G)^-1_ii``. A
  parameter is *identifiable from these logs* when that rise is at least ``report.identifiability_rise``
  of the best objective. Flat directions: eigenvectors of the Hessian in those step units whose rise is
  below the threshold; correlated pairs: ``|corr| >= report.correlation_limit``.
- **Misspecification.** On the held-out episodes, each signal's residual RMS in units of its sensor noise;
  above ``report.misspecification_ratio`` no parameter setting in the ranges explains that signal (or the
  configured noise levels are wrong).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import optuna
from optuna.trial import TrialState

from sim.discrepancy import SIGNALS
from transfer.calibration._config import ReportSection
from transfer.calibration._problem import CalibrationProblem

__all__ = ["Analysis", "analyse", "jacobian"]


@dataclass
class Analysis:
    """The report's numbers (parameter order: ``problem.names``).

    Args:
        estimate: the best trial's parameters.
        start: the source's values.
        truth: the logs' recorded true values (simulated robots only; empty otherwise).
        best_value: the best objective on the training episodes.
        gn_sd: curvature standard error of each parameter (independent-noise assumption; a lower bound).
        spread: per parameter (min, max, sd) of the trials within ``near_optimum`` of the best.
        n_near: how many trials that is.
        rise: relative objective rise when the parameter moves by the identifiability step, others re-fitted.
        identifiable: rise >= the threshold.
        correlation: `n x n` correlation matrix from the curvature.
        flat: flat directions, each (relative rise, {name: component}).
        heldout_before: `E_h` held-out objective per episode, source parameters.
        heldout_after: likewise at the estimate.
        signals_before: held-out residual RMS per signal (noise units), source parameters.
        signals_after: likewise at the estimate.
        train_before: training objective at the source's values.
        warnings: the report's warnings, each with its evidence.
        rollouts: episode replays the analysis ran.
    """

    estimate: dict[str, float]
    start: dict[str, float]
    truth: dict[str, float]
    best_value: float
    gn_sd: dict[str, float]
    spread: dict[str, tuple[float, float, float]]
    n_near: int
    rise: dict[str, float]
    identifiable: dict[str, bool]
    correlation: np.ndarray
    flat: list[tuple[float, dict[str, float]]]
    heldout_before: np.ndarray
    heldout_after: np.ndarray
    signals_before: dict[str, float]
    signals_after: dict[str, float]
    train_before: float
    warnings: list[str] = field(default_factory=list)
    rollouts: int = 0

    @property
    def heldout_reduction(self) -> float:
        """Fraction by which calibration lowered the held-out objective (1: to zero)."""
        before = float(np.mean(self.heldout_before))
        return 1.0 - float(np.mean(self.heldout_after)) / before if before > 0 else 0.0


def jacobian(
    problem: CalibrationProblem, estimate: Mapping[str, float], rel_step: float = 0.01
) -> tuple[np.ndarray, np.ndarray, float]:
    """Central-difference Jacobian of the weighted normalised residuals at ``estimate``.

    Args:
        problem: the calibration problem (training episodes).
        estimate: the point.
        rel_step: step, as a fraction of each parameter's search range (one-sided at a range end).

    Returns:
        ``(G, residuals, objective)``: `N x n` Jacobian (per unit of each parameter), the `N` residuals
        at ``estimate`` and its objective.
    """
    names = problem.names
    settings = [dict(estimate)]
    steps = []
    for n, lo, hi in zip(names, problem.low, problem.high, strict=True):
        h = rel_step * (hi - lo)
        up = min(estimate[n] + h, hi)
        down = max(estimate[n] - h, lo)
        settings += [{**estimate, n: up}, {**estimate, n: down}]
        steps.append(up - down)
    d = problem.evaluate(settings)
    r = d.residuals
    g = np.stack([(r[1 + 2 * i] - r[2 + 2 * i]) / steps[i] for i in range(len(names))], axis=1)
    return g, r[0], float(d.objective[0])


def analyse(problem: CalibrationProblem, study: optuna.Study, report: ReportSection) -> Analysis:
    """Everything :mod:`transfer.calibration._report` writes, from the finished ``study``."""
    names = problem.names
    complete = [
        t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if t.value is not None
    ]
    best = min(complete, key=lambda t: (t.value, t.number))
    estimate = {n: float(best.params[n]) for n in names}
    start = problem.start()
    rollouts = 0

    near = [t for t in complete if t.value <= best.value * (1 + report.near_optimum)]
    values = np.array([[t.params[n] for n in names] for t in near])
    spread = {
        n: (float(values[:, i].min()), float(values[:, i].max()), float(values[:, i].std()))
        for i, n in enumerate(names)
    }

    g, r, j_best = jacobian(problem, estimate)
    rollouts += (2 * len(names) + 1) * len(problem.train)
    gtg = g.T @ g
    cov_unit = np.linalg.pinv(gtg, rcond=1e-12, hermitian=True)  # (G^T G)^-1
    n_obs = r.size
    cov = j_best / max(n_obs, 1) * cov_unit
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    steps = np.array(
        [
            report.identifiability_step * (abs(estimate[n]) if abs(estimate[n]) > 1e-12 else (hi - lo))
            for n, lo, hi in zip(names, problem.low, problem.high, strict=True)
        ]
    )
    diag = np.diag(cov_unit)
    rise = {
        n: float(steps[i] ** 2 / diag[i] / j_best) if diag[i] > 0 else float("inf")
        for i, n in enumerate(names)
    }
    identifiable = {n: rise[n] >= report.identifiability_rise for n in names}
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_unit / np.sqrt(np.outer(diag, diag))
    scaled = gtg * np.outer(steps, steps)  # objective rise along a unit step vector (J = r^T r)
    eigval, eigvec = np.linalg.eigh(scaled)
    flat = []
    for k in range(len(names)):
        rel = float(eigval[k] / j_best)
        if rel < report.identifiability_rise:
            v = eigvec[:, k] / np.abs(eigvec[:, k]).max()
            flat.append((rel, {n: float(v[i]) for i, n in enumerate(names) if abs(v[i]) >= 0.2}))

    d = problem.evaluate([start, estimate], problem.held_out)
    train0 = problem.evaluate([start]).objective[0]
    rollouts += 2 * len(problem.held_out) + len(problem.train)
    signals_before = dict(zip(SIGNALS, d.per_signal[0].tolist(), strict=True))
    signals_after = dict(zip(SIGNALS, d.per_signal[1].tolist(), strict=True))

    truth = {n: problem.train[0].truth[n] for n in names if n in problem.train[0].truth}
    out = Analysis(
        estimate=estimate,
        start=start,
        truth=truth,
        best_value=float(best.value),
        gn_sd={n: float(sd[i]) for i, n in enumerate(names)},
        spread=spread,
        n_near=len(near),
        rise=rise,
        identifiable=identifiable,
        correlation=corr,
        flat=flat,
        heldout_before=d.per_episode[0],
        heldout_after=d.per_episode[1],
        signals_before=signals_before,
        signals_after=signals_after,
        train_before=float(train0),
        rollouts=rollouts,
    )
    out.warnings = _warnings(problem, out, report)
    return out


def _warnings(problem: CalibrationProblem, a: Analysis, report: ReportSection) -> list[str]:
    names = problem.names
    step = f"{report.identifiability_step:.0%}"
    out = []
    weak = [n for n in names if not a.identifiable[n]]
    if weak:
        evidence = ", ".join(f"{n} {a.rise[n]:.3g}" for n in weak)
        out.append(
            f"not identifiable from these logs: {', '.join(weak)}. Moving each by {step} of its "
            "estimate (the "
            ""
            f"others re-fitted) raises the objective by less than {report.identifiability_rise:.0%} "
            "of its best "
            f"value {a.best_value:.4g} (relative rise: {evidence}); their estimates are not to be trusted."
        )
    for rel, comp in a.flat:
        if len(comp) > 1:
            text = " ".join(f"{v:+.2f}*{n}" for n, v in comp.items())
            out.append(
                f"flat direction: {text} (in steps of {step} of each estimate) raises the objective by only "
                f"{rel:.3g} of its best value: the logs determine these parameters only in combination."
            )
    n = len(names)
    for i in range(n):
        for j in range(i + 1, n):
            c = a.correlation[i, j]
            if np.isfinite(c) and abs(c) >= report.correlation_limit:
                out.append(
                    f"correlated: {names[i]} and {names[j]} (correlation {c:+.3f} from the curvature at the "
                    "estimate): the logs trade one against the other."
                )
    for name, lo, hi in zip(names, problem.low, problem.high, strict=True):
        v = a.estimate[name]
        if min(v - lo, hi - v) <= 0.01 * (hi - lo):
            out.append(
                f"{name} = {v:.4g} ends at its search range [{lo:g}, {hi:g}]: widen the range, or the model "
                "compensates for something it lacks."
            )
    bad = {s: v for s, v in a.signals_after.items() if v > report.misspecification_ratio}
    if bad:
        text = ", ".join(f"{s} {v:.1f}x (source {a.signals_before[s]:.1f}x)" for s, v in bad.items())
        out.append(
            f"misspecification: no parameter setting in the ranges fits the logs. Held-out residual RMS at "
            f"the estimate, in units of each signal's sensor noise: {text}; above "
            f"{report.misspecification_ratio:g}x the simulator lacks something the robot does (or the noise "
            "levels in objective.noise are wrong). Treat the estimates as an effective fit, not as the "
            "robot's parameters."
        )
    return out
