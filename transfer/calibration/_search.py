"""The optuna search: seeded TPE or CMA-ES, SQLite storage, exact resume, a patience stop, progress.

Reproducibility. Trials are proposed in batches of ``search.batch_size``: every proposal of a batch comes
from the same history (the trials finished before the batch) and from a sampler seeded with
``(search.seed, number of finished trials, position in the batch)``; the batch is evaluated (in parallel,
in any order) and told to the study in proposal order only when all of it is done. So the sequence of
trials is a function of the config and the logs only, not of the number of workers or of interruptions: a
killed calibration leaves its unfinished batch in the storage as RUNNING trials with their parameters,
and the resumed run evaluates those same parameters first, then goes on as the uninterrupted run would.
Each proposal is asked on an in-memory copy of the study and stored whole, in one transaction (parameters,
marks and the sampler's state): CMA-ES seeds a draw with the trial's number, so a trial half-written by a
kill would shift the numbers, and with them the draws, of everything after it.

Where the search starts. The source's own values are trial 0 with either sampler. CMA-ES's first
generation is centred on them too (``search.start: source``, :func:`cma_start`), or on the ranges' middle
(``start: middle``, optuna's default, what calibrations before the option did); TPE's first
``startup_trials`` are random. The first batch is drawn before any trial has finished, so its proposals
beside the source are independent draws with either sampler.

The budget (``search.trials``) and the patience stop (the best value has not improved for
``search.patience`` trials) are checked between batches, on the finished trials.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import optuna
from optuna.distributions import FloatDistribution
from optuna.trial import TrialState

from sim.errors import ConfigError
from transfer.calibration._config import SearchSection
from transfer.calibration._problem import CalibrationProblem

__all__ = ["STUDY_NAME", "SearchOutcome", "cma_start", "distributions", "finished_trials", "run_search"]

STUDY_NAME = "calibration"
"""The optuna study's name inside ``DIR/calibration.db``."""

Evaluate = Callable[[Sequence[Mapping[str, float]]], list[float]]
"""Scores a batch of parameter settings (non-finite: the replay diverged)."""


def distributions(problem: CalibrationProblem) -> dict[str, FloatDistribution]:
    """optuna's search space of the fitted parameters."""
    return {
        n: FloatDistribution(lo, hi, log=lg)
        for n, lo, hi, lg in zip(problem.names, problem.low, problem.high, problem.log, strict=True)
    }


def cma_start(problem: CalibrationProblem, search: SearchSection) -> dict[str, float] | None:
    """CMA-ES's initial mean (``search.start``): the source's values clipped into the ranges, or None for
    the ranges' middle (optuna's default)."""
    if search.start == "middle":
        return None
    start = problem.start()
    return {
        n: float(min(max(start[n], lo), hi))
        for n, lo, hi in zip(problem.names, problem.low, problem.high, strict=True)
    }


def _sampler(
    search: SearchSection, seed: int, x0: Mapping[str, float] | None = None
) -> optuna.samplers.BaseSampler:
    if search.sampler == "tpe":
        return optuna.samplers.TPESampler(
            seed=seed, n_startup_trials=search.startup_trials, multivariate=True
        )
    try:
        import cmaes  # noqa: F401
    except ImportError:
        raise ConfigError(
            "search.sampler: cmaes needs the `cmaes` package (a swimgait dependency); pip install cmaes"
        ) from None
    with warnings.catch_warnings():
        # optuna 4.9 deprecated x0 (to move to OptunaHub in 6.0; pyproject keeps optuna below 6): it is
        # still CMA-ES's own initial mean, which no other argument sets
        warnings.filterwarnings("ignore", message=".*`x0`", category=FutureWarning)
        return optuna.samplers.CmaEsSampler(
            x0=None if x0 is None else dict(x0),
            seed=seed,
            popsize=search.popsize,
            n_startup_trials=0,
            warn_independent_sampling=False,
        )


def _batch_seed(seed: int, finished: int, position: int) -> int:
    return int(np.random.SeedSequence([seed, finished, position]).generate_state(1)[0])


def finished_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Trials that were told (complete or failed), in trial-number order, less those a kill broke inside
    ``ask`` (their position was asked again)."""
    told = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.FAIL))
    return [t for t in told if not t.user_attrs.get("broken")]


def _stalled(trials: Sequence[optuna.trial.FrozenTrial], patience: int | None) -> bool:
    if patience is None:
        return False
    best, since = math.inf, 0
    for t in trials:
        value = t.value if t.state == TrialState.COMPLETE and t.value is not None else math.inf
        if value < best:
            best, since = value, 0
        else:
            since += 1
    return since >= patience


@dataclass
class SearchOutcome:
    """What one (possibly resumed) search run did.

    Args:
        study: the optuna study (all trials, earlier runs' included).
        evaluated: trials this run evaluated.
        seconds: wall time this run spent evaluating, seconds.
        stopped: why it ended: ``"budget"``, ``"patience"``.
    """

    study: optuna.Study
    evaluated: int
    seconds: float
    stopped: str


def run_search(
    problem: CalibrationProblem,
    search: SearchSection,
    storage: str,
    evaluate: Evaluate,
    *,
    progress: Callable[[int, int, float], None] | None = None,
) -> SearchOutcome:
    """Run (or continue) the search in ``storage`` until the budget or the patience stop.

    Args:
        problem: what is fitted.
        search: sampler, seed, budget, batch size, patience.
        storage: an optuna storage URL (``sqlite:///DIR/calibration.db``).
        evaluate: scores a batch of settings (serial, worker processes or Ray tasks).
        progress: called after each batch with (finished trials, budget, best value).

    Returns:
        The :class:`SearchOutcome`.
    """
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        study_name=STUDY_NAME, storage=storage, direction="minimize", load_if_exists=True
    )
    space = distributions(problem)
    start, x0 = problem.start(), cma_start(problem, search)
    inside = all(
        lo <= start[n] <= hi for n, lo, hi in zip(problem.names, problem.low, problem.high, strict=True)
    )
    evaluated, seconds, stopped = 0, 0.0, "budget"
    while True:
        for _ in study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
            study.ask(space)  # (searches before atomic asks) the source was enqueued, then the run killed
        done = finished_trials(study)
        running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
        if progress is not None:
            progress(len(done), search.trials, _best(done))
        broken = [t for t in running if set(t.params) != set(problem.names)]
        for t in broken:  # (searches before atomic asks) killed inside ask(): ask that position again
            study._storage.set_trial_user_attr(t._trial_id, "broken", True)
            study.tell(t.number, state=TrialState.FAIL)
        running = [t for t in running if t not in broken]
        if running:  # an interrupted batch: its own start, size and positions
            first, size, taken = _interrupted_batch(study, running, len(done), search)
        else:
            if len(done) >= search.trials:
                break
            if _stalled(done, search.patience):
                stopped = "patience"
                break
            first, size, taken = len(done), min(search.batch_size, search.trials - len(done)), set()
        batch = [(t.number, dict(t.params)) for t in running]
        missing = [p for p in range(size) if p not in taken]
        if missing:
            source = start if inside and not study.get_trials(deepcopy=False) else None
            batch += _propose(study, space, search, x0, first, size, missing, source)
        batch.sort()
        t0 = time.perf_counter()
        values = evaluate([{n: params[n] for n in problem.names} for _, params in batch])
        seconds += time.perf_counter() - t0
        for (number, _), value in zip(batch, values, strict=True):
            if math.isfinite(value):
                study.tell(number, float(value))
            else:
                study.tell(number, state=TrialState.FAIL)
        evaluated += len(batch)
    return SearchOutcome(study, evaluated, seconds, stopped)


def _interrupted_batch(
    study: optuna.Study, running: Sequence[optuna.trial.FrozenTrial], finished: int, search: SearchSection
) -> tuple[int, int, set[int]]:
    """The start, size and taken positions of the batch a kill interrupted (``running``: its asked, untold
    trials). A trial that lacks its marks (asked one attribute at a time, by searches before atomic asks)
    gets the next free position of the batch that starts at the ``finished`` trials."""
    keys = ("batch_start", "batch_size", "position")
    marked = [t for t in running if all(k in t.user_attrs for k in keys)]
    first = marked[0].user_attrs["batch_start"] if marked else finished
    size = marked[0].user_attrs["batch_size"] if marked else min(search.batch_size, search.trials - first)
    members = [
        t for t in study.get_trials(deepcopy=False)
        if t.user_attrs.get("batch_start") == first and "position" in t.user_attrs
    ]
    taken = {t.user_attrs["position"] for t in members}
    for t in running:
        if t not in marked:
            position = max(taken, default=-1) + 1
            for key, value in (("batch_start", first), ("batch_size", size), ("position", position)):
                study._storage.set_trial_user_attr(t._trial_id, key, value)
            taken.add(position)
    return first, size, taken


def _propose(
    study: optuna.Study,
    space: Mapping[str, FloatDistribution],
    search: SearchSection,
    x0: Mapping[str, float] | None,
    first: int,
    size: int,
    positions: Sequence[int],
    source: Mapping[str, float] | None,
) -> list[tuple[int, dict[str, float]]]:
    """Ask the batch's ``positions`` and store each as one RUNNING trial, marks and sampler state included,
    in one transaction; with ``source`` (the first batch of a search), position 0 is the source's values.

    The sampler asks on an in-memory copy of the study, so a kill can only leave whole trials behind:
    CMA-ES seeds each draw with the trial's number, and a trial half-written by a kill (then failed and
    asked again) would shift every later number and with them the draws (a resumed search would have
    parted from the uninterrupted one)."""
    scratch = optuna.create_study(direction="minimize", storage=optuna.storages.InMemoryStorage())
    scratch.add_trials(study.get_trials(deepcopy=False))
    proposed = []
    for position in positions:
        marks = {"batch_start": first, "batch_size": size, "position": position}
        is_source = position == 0 and source is not None
        if is_source:  # the uncalibrated source, trial 0
            params, system = dict(source), {"fixed_params": dict(source)}
            marks = {"role": "source", **marks}
        else:
            scratch.sampler = _sampler(search, _batch_seed(search.seed, first, position), x0)
            asked = scratch.ask(dict(space))
            frozen = scratch._storage.get_trial(asked._trial_id)
            params, system = dict(frozen.params), dict(frozen.system_attrs)
        trial = optuna.trial.create_trial(
            state=TrialState.RUNNING, params=params, distributions=dict(space), user_attrs=marks,
            system_attrs=system,
        )
        if is_source:
            scratch.add_trial(trial)
        else:  # the asked trial in the copy gets its marks, as the stored one has them
            for key, value in marks.items():
                scratch._storage.set_trial_user_attr(asked._trial_id, key, value)
        study.add_trial(trial)
        number = len(study.get_trials(deepcopy=False)) - 1
        if number != len(scratch.get_trials(deepcopy=False)) - 1:  # pragma: no cover - another writer
            raise RuntimeError(f"calibration storage changed while a batch was proposed (trial {number})")
        proposed.append((number, params))
    return proposed


def _best(trials: Sequence[optuna.trial.FrozenTrial]) -> float:
    values = [t.value for t in trials if t.state == TrialState.COMPLETE and t.value is not None]
    return min(values) if values else math.inf
