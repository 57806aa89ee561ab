"""The episodic PILCO learner: bootstrap, then fit → optimise → run → record, with save/resume.

One iteration (``PILCOLearner.iterate``):

1. fit the GP dynamics model (``dynamics_models.GPDynamicsModel``) on all experience so far;
2. optimise the policy (starting from the current one) on the analytic ``T``-step prediction
   ``J = sum_{t=1..T} E[L(x_t)]`` from the initial-state distribution;
3. run one episode of the new policy on the robot and add it to the experience;
4. record an :class:`IterationRecord` (actual cumulative loss, predicted ``J``, timings, parameters).

Randomness has one way in: ``seed``. It seeds three independent streams (robot: episode seeds and random
bootstrap commands; policy: the random initial policy and optimiser restarts; model: GP fitting), whose
states are saved, so a run resumed from :meth:`PILCOLearner.save` reproduces an uninterrupted run with the
same seed exactly, provided the optimiser's iteration budget (not its wall-clock budget) ends each search.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator

from sim.errors import ConfigError, DataError
from sim.interface import CommandDraw, Episode, Robot, as_episodes, random_policy, run_episode
from transfer.pilco._loss import SaturatingLoss
from transfer.pilco._optimise import OptimiseResult, optimise_policy
from transfer.pilco._policy import (
    BasePolicy,
    LinearPolicy,
    RBFLinearPolicy,
    RBFPolicy,
    _space_from_dict,
    _space_to_dict,
    policy_inputs,
)
from transfer.pilco._propagate import PSD_FLOOR, Rollout, rollout

log = logging.getLogger(__name__)

_FORMAT = "swimgait.pilco_learner"
_VERSION = 1


def check_disturbance_std(value: dict[str, float]) -> dict[str, float]:
    """``value`` when every standard deviation of a ``disturbance_std`` mapping is finite and >= 0.

    Raises:
        ValueError: naming the entries that are not.
    """
    bad = {k: v for k, v in value.items() if not (math.isfinite(v) and v >= 0)}
    if bad:
        raise ValueError(f"disturbance_std values must be finite and >= 0, got {bad}")
    return value


BootstrapCommands = CommandDraw | Annotated[tuple[CommandDraw, ...], Field(min_length=1)]
"""How bootstrap episodes draw their random commands: one draw for all, or a non-empty list cycled over the
episodes (:meth:`LearnerConfig.bootstrap_draw`)."""


class LearnerConfig(BaseModel):
    """Settings of a :class:`PILCOLearner` (defaults follow pilcoV0.9 / the paper where they say).

    Unknown keys are rejected (``extra="forbid"``), so a misspelt setting fails instead of being ignored.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    horizon: int = Field(20, gt=0, description="T: control periods per episode and prediction horizon")
    n_bootstrap: int = Field(5, ge=0, description="J: random-command episodes run by bootstrap()")
    bootstrap_hold: int = Field(
        1, ge=1, description="control periods each random bootstrap command is held for "
        "(sim.interface.random_policy): 1 is pilcoV0.9's fresh command every period; longer holds reach the "
        "states that need a command kept up (temporally correlated exploration)")
    bootstrap_commands: BootstrapCommands = Field(
        "uniform", description="how each random bootstrap command is drawn (sim.interface.CommandSpace."
        "sample): uniform within the bounds (pilcoV0.9, the paper), binary, every entry at one of its "
        "bounds (a random binary excitation), or grouped_binary, binary with the entries of each of the "
        "robot's CommandSpace.binary_groups at the same side together; a list cycles over a bootstrap's "
        "episodes (episode i of a bootstrap() call draws as entry i mod its length), so one bootstrap "
        "holds episodes of each kind")

    policy: Literal["rbf", "rbf_linear", "linear"] = Field(
        "rbf", description="policy family for the random initial policy (rbf_linear: an RBF network plus a "
        "linear feedback, which starts at zero)")
    n_basis: int = Field(10, gt=0, description="RBF basis functions (pilcoV0.9 cart-pole: 10)")
    policy_centre_std: float | None = Field(
        1.0, gt=0, description="random RBF centres are the features of states drawn from N(initial mean, "
        "this² I) (state units; pilco's pendulum uses unit spread); None: the initial state's own spread")
    policy_target_scale: float = Field(
        1.0, gt=0, description="random RBF targets are uniform in ±this many pre-command units")
    policy_bias_scale: float = Field(
        0.0, ge=0, description="random rbf_linear / linear policies get offsets uniform in ±this many "
        "pre-command units (pi/2 spans each command's whole range: a random constant command); 0: zero "
        "offsets (rbf_linear) or N(0, 0.1²) (linear)")
    policy_centres: Literal["start", "experience"] = Field(
        "start", description="where the RBF centres of random policies after the first (optimiser restarts, "
        "screened starts) lie: 'start': features of states drawn around the initial state (pilcoV0.9's "
        "initial policy); 'experience': features of states drawn at random from all experience so far, so "
        "a restart can act differently in the far states the robot has reached")
    policy_ignored_states: tuple[str, ...] = Field(
        (), description="state entries the random policies do not see (pilcoV0.9's poli lists those they "
        "do), e.g. an angle a task does not ask about and sweeps through; () : the policy sees every entry")
    max_iterations: int = Field(
        100, gt=0, description="L-BFGS iterations per optimiser start (line searches: pilco's opt.length > 0)"
    )
    max_evaluations: int | None = Field(
        None, gt=0,
        description="objective evaluations per optimiser start (pilco's opt.length < 0); None: torch's "
        "1.25 x max_iterations",
    )
    restarts: int = Field(0, ge=0, description="extra optimiser starts from fresh random policies")
    restart_level: float | None = Field(
        None, gt=0, le=1, allow_inf_nan=False,
        description="the restarts run only while the search's best predicted J is at or above this mean "
        "loss per step times the horizon: a search whose start from the current policy already predicts a "
        "low loss skips them (they seldom beat it there, and they are most of a search's time); None: "
        "always (pilcoV0.9 has no restarts)")
    refined_restarts: bool = Field(
        True, description="whether searches of the refined loss (refine_below) run the restarts and "
        "plateau restarts too; False: a refined search starts from the current policy only (a run there has "
        "already halved its loss, and the refined objective's extra terms keep it above restart_level, "
        "so the restarts run although they seldom win)")
    screen_starts: int = Field(
        0, ge=0, description="before each search, the predicted J (one rollout, no gradient) of this many "
        "fresh random policies of the current family is compared with the current policy's, and the search "
        "starts from the best of them (a cheap multi-start against local optima); 0: none (pilcoV0.9)")
    plateau_restarts: int = Field(
        2, ge=0, description="further starts from fresh random policies, one at a time, while the search's "
        "best predicted J is at or above plateau_level * horizon (the loss's saturated plateau, where the "
        "gradient vanishes and L-BFGS stops at once); 0: none (pilcoV0.9)")
    plateau_level: float = Field(
        0.9, gt=0, le=1, description="mean predicted loss per step (the saturating loss is at most 1) that "
        "counts as the plateau")
    max_seconds: float = Field(600.0, gt=0, description="wall-clock budget of one policy optimisation, s")
    exploration: float = Field(
        0.0, description="b, pilcoV0.9's cost.expl: the search minimises J + b * (sum over steps of the "
        "predicted sd of the loss); negative b is optimism (it tries what the model is unsure of), positive "
        "avoids uncertainty; 0: the expected loss only (pilcoV0.9's default). Records keep the expected J")
    explore_above: float | None = Field(
        None, gt=0, allow_inf_nan=False,
        description="the exploration weight applies only while a run has not reached its target: in the "
        "first search, and whenever the last episode's loss is above this fraction of the mean loss of the "
        "episodes the learner started from (reference_loss, as refine_below); at or below it the search "
        "minimises the expected J (b = 0), so an optimism that finds the manoeuvre does not also push the "
        "run past it. None: the exploration weight in every search (pilcoV0.9)")
    refine_below: float | None = Field(
        None, gt=0, allow_inf_nan=False,
        description="with a refined_loss given to the learner: a search minimises the refined loss (e.g. the "
        "loss plus a term for holding the target) whenever the last episode's loss is at most this fraction "
        "of the mean loss of the episodes the learner started from (its random bootstrap and any initial "
        "experience), and the loss otherwise: a loss that sharpens near the target only once a run has "
        "reached it, so it does not flatten the way there; records stay in the loss. None: always the loss "
        "(pilcoV0.9)")
    gp_options: dict[str, Any] = Field(
        default_factory=dict,
        description="keyword arguments for dynamics_models.GPDynamicsModel (e.g. max_exact_points, "
        "n_inducing, noise_floor); seed and prior_mean come from the learner")

    @field_validator("disturbance_std")
    @classmethod
    def _finite_std(cls, value: dict[str, float]) -> dict[str, float]:
        return check_disturbance_std(value)

    @field_validator("gp_options")
    @classmethod
    def _no_seed_or_prior(cls, value: dict[str, Any]) -> dict[str, Any]:
        reserved = sorted({"seed", "prior_mean"} & set(value))
        if reserved:
            raise ValueError(f"gp_options may not set {reserved}: pass seed / prior_mean to PILCOLearner")
        return value
    noisy_policy_input: bool = Field(
        True, description="in the predicted rollouts the policy sees the state through measurement noise of "
        "half the dynamics GP's noise variances (pilcoV0.9 propagate.m); False: the noise-free state")
    process_noise: bool | tuple[str, ...] = Field(
        False, description="predicted rollouts add the dynamics GP's noise variances to every step's state "
        "difference (unexplained variation treated as process noise; pilcoV0.9 adds none): True for every "
        "state entry, or the names of the entries (e.g. a swimmer's flipper encoders, whose reading at the "
        "sampling instants a GP without command phases cannot follow)")
    held_out_process_noise: bool = Field(
        False, description="predicted rollouts also add, to every state entry's difference at every step, "
        "the variance the model failed to predict on held-out data: each policy episode is compared, step by "
        "step, with the one-step prediction of the model that chose its policy (which had not seen it), and "
        "the mean of (residual^2 - predicted variance incl. noise) over all such steps, where positive, is "
        "process noise from then on (the model's over-confidence measured on new data); False: none "
        "(pilcoV0.9)")
    recalibrate: bool = Field(
        False, description="recalibrate the predicted state marginals by the spread measured on held-out "
        "data: each policy episode's states are scored against the search's prediction for it (made before "
        "the model saw it) as z-scores per state entry, and from then on every predicted marginal's variance "
        "is multiplied by the mean z^2 over all such steps, where it is above 1 (rollout's marginal_scale; "
        "the propagation is unchanged). The search minimises, and the records hold, the expected loss under "
        "marginals as wide as the model's measured errors, which grow over a horizon faster than "
        "independent per-step noise (held_out_process_noise) can make them. False: the model's own "
        "marginals (pilcoV0.9)")
    disturbance_std: dict[str, float] = Field(
        default_factory=dict, description="standard deviation per control period (state units) of a random "
        "disturbance the predicted rollouts add to these state entries, e.g. {'yaw_rate': 0.02}: forces the "
        "model does not explain, which the policy must then correct, so it learns feedback where the "
        "model's own uncertainty is too small to ask for any; {}: none (pilcoV0.9)")
    init_var_floor: float = Field(
        1e-4, ge=0, description="variance added to an initial-state covariance estimated from experience")
    search_start_std: float = Field(
        0.0, ge=0, description="standard deviation (state units) added to every entry of the start-state "
        "distribution the policy search propagates, so the search sees more spread than the robot's reset "
        "(pilcoV0.9's cart-pole starts its predictions from S0 = 0.1^2 I); 0: none")

    def bootstrap_draw(self, episode: int) -> str:
        """How episode ``episode`` (0-based, within a bootstrap) draws its random commands."""
        draws = self.bootstrap_commands
        return draws if isinstance(draws, str) else draws[episode % len(draws)]


@dataclass
class IterationRecord:
    """What one learning iteration produced.

    Args:
        iteration: 0 for the initial policy as given, then 1, 2, ...
        episode_loss: actual cumulative loss of the episode run, ``sum_{t=1..T} L(x_t)``.
        predicted_loss: the optimised ``J`` under the fitted model (None for iteration 0).
        n_data: transitions the model was fitted on (0 for iteration 0).
        fit_seconds: wall-clock time of the GP fit, s.
        optimise_seconds: wall-clock time of the policy optimisation, s.
        policy_params: the flat parameters of the policy that ran.
        episode: the episode run.
        optimiser: diagnostics of the search (evaluations, best start, whether the clock stopped it).
    """

    iteration: int
    episode_loss: float
    predicted_loss: float | None
    n_data: int
    fit_seconds: float
    optimise_seconds: float
    policy_params: list[float]
    episode: Episode
    optimiser: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The record without the episode and parameters (for tables and logs)."""
        return {
            "iteration": self.iteration,
            "episode_loss": self.episode_loss,
            "predicted_loss": self.predicted_loss,
            "n_data": self.n_data,
            "fit_seconds": self.fit_seconds,
            "optimise_seconds": self.optimise_seconds,
        }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (set, tuple)):
        return list(value)
    return str(value)


def _episode_to_dict(ep: Episode) -> dict[str, Any]:
    return {"states": ep.states.tolist(), "commands": ep.commands.tolist(), "metadata": ep.metadata,
            "sensors": ep.sensors}


def _episode_from_dict(data: dict[str, Any]) -> Episode:
    return Episode(
        np.asarray(data["states"], dtype=np.float64),
        np.asarray(data["commands"], dtype=np.float64),
        dict(data["metadata"]),
        data["sensors"],
    )


def _finite_or_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


class PILCOLearner:
    """Episodic PILCO on a :class:`~sim.interface.Robot`.

    Args:
        robot: the system to learn on (simulator, perturbed target or real robot).
        loss: the task loss (e.g. ``SaturatingLoss.from_task(task, robot.state_space)``).
        config: learner settings; None means ``LearnerConfig()`` defaults.
        seed: the one source of randomness (episode seeds, random commands, initial policy, restarts, GP).
        initial_experience: episodes to learn from before any of this learner's own (e.g. simulator
            experience for transfer); None means none. Validated: NaN/inf or mismatched dimensions raise
            :class:`~sim.errors.DataError` naming the episode and step.
        initial_policy: the policy to start from (e.g. one learned in simulation); None means a random RBF
            (the paper's POLI-RAND) or linear policy drawn from ``seed`` around the initial-state
            distribution, created when first needed.
        prior_mean: passed to ``GPDynamicsModel`` as its prior mean (e.g. a simulator model); None means a
            zero-mean GP. It is not saved: pass it again to :meth:`load`.
        refined_loss: the loss the searches minimise once the runs have reached the target
            (``config.refine_below``, which it needs); episode losses and predictions are recorded in
            ``loss`` either way. None: every search minimises ``loss``.

    Raises:
        ConfigError: if the loss, policy or experience do not fit the robot's state and command spaces.
    """

    def __init__(
        self,
        robot: Robot,
        loss: SaturatingLoss,
        *,
        config: LearnerConfig | None = None,
        seed: int = 0,
        initial_experience: list[Episode] | None = None,
        initial_policy: BasePolicy | None = None,
        prior_mean: Any = None,
        refined_loss: SaturatingLoss | None = None,
    ) -> None:
        self.robot = robot
        self.loss = loss
        self.refined_loss = refined_loss
        self.config = config or LearnerConfig()
        self.seed = int(seed)
        self.prior_mean = prior_mean
        S, F = robot.state_space.dim, robot.command_space.dim
        if loss.state_space.dim != S:
            raise ConfigError(
                f"loss is for a {loss.state_space.dim}-entry state {loss.state_space.names}; the robot's "
                f"state has {S} entries {robot.state_space.names}"
            )
        if refined_loss is not None and refined_loss.state_space.dim != S:
            raise ConfigError(
                f"refined_loss is for a {refined_loss.state_space.dim}-entry state; the robot's state has "
                f"{S} entries {robot.state_space.names}"
            )
        if (refined_loss is None) != (self.config.refine_below is None):
            raise ConfigError(
                "a refined_loss and config.refine_below go together (refine_below says when the searches "
                f"switch to the refined loss); got refined_loss={'set' if refined_loss else None} and "
                f"refine_below={self.config.refine_below}"
            )
        if initial_policy is not None:
            self._check_policy(initial_policy)
        pn = self.config.process_noise
        if not isinstance(pn, bool):
            unknown = [n for n in pn if n not in robot.state_space.names]
            if unknown or len(set(pn)) != len(pn):
                raise ConfigError(
                    f"process_noise names {list(pn)}: each must be a distinct state entry of "
                    f"{', '.join(robot.state_space.names)}; unknown: {unknown}"
                )
        unknown = [n for n in self.config.disturbance_std if n not in robot.state_space.names]
        if unknown:
            raise ConfigError(
                f"disturbance_std names {unknown} are not state entries; valid: "
                f"{', '.join(robot.state_space.names)}"
            )
        ignored = self.config.policy_ignored_states
        if ignored:
            policy_inputs(robot.state_space, [n for n in robot.state_space.names if n not in ignored] or ())
            unknown = [n for n in ignored if n not in robot.state_space.names]
            if unknown:
                raise ConfigError(
                    f"policy_ignored_states names {unknown} are not state entries; valid: "
                    f"{', '.join(robot.state_space.names)}"
                )
        streams = np.random.SeedSequence(self.seed).spawn(3)
        self._rng = {name: np.random.default_rng(s) for name, s in zip(("robot", "policy", "model"), streams,
                                                                        strict=True)}
        self.experience: list[Episode] = []
        if initial_experience:
            eps = as_episodes(initial_experience)
            for i, ep in enumerate(eps):
                if ep.states.shape[1] != S or ep.commands.shape[1] != F:
                    raise DataError(
                        f"initial_experience episode {i} has states {ep.states.shape} and commands "
                        f"{ep.commands.shape}; the robot needs (T+1, {S}) and (T, {F})"
                    )
            self.experience = list(eps)
        self.records: list[IterationRecord] = []
        self._policy = initial_policy
        self.model: Any = None
        # the last fit's hyperparameters (raw units): the next fit's warm start; saved, so resuming reproduces
        self._model_hyperparameters: dict[str, torch.Tensor] | None = None
        self.last_optimisation: OptimiseResult | None = None
        # per policy episode: `S` sums of (one-step residual^2 - predicted variance) under the model that
        # chose its policy, and the number of steps (config.held_out_process_noise); saved
        self._held_out: list[tuple[list[float], int]] = []
        # per policy episode: the sums over its steps of z^2 of its states against the (unrecalibrated)
        # prediction of the search that chose its policy, per state entry, and the steps counted per entry
        # (config.recalibrate); saved
        self._recal: list[tuple[list[float], list[int]]] = []
        # iteration -> the analytic rollout of the policy the search chose, under the model it searched on:
        # what the search predicted the episode would do (the iterations run in this process)
        self.search_predictions: dict[int, Rollout] = {}

    # ---------------------------------------------------------------------------------------------------
    def _check_policy(self, policy: BasePolicy) -> None:
        rs, rc = self.robot.state_space, self.robot.command_space
        if policy.state_space.dim != rs.dim or policy.command_space.dim != rc.dim:
            raise ConfigError(
                f"initial_policy maps {policy.state_space.dim} states to {policy.command_space.dim} "
                f"commands; the robot has {rs.dim} states {rs.names} and {rc.dim} commands {rc.names}"
            )
        if tuple(policy.state_space.angle_indices) != tuple(rs.angle_indices):
            raise ConfigError(
                f"initial_policy treats state entries {policy.state_space.angle_indices} as angles; the "
                f"robot's angles are {rs.angle_indices}"
            )

    @property
    def policy(self) -> BasePolicy:
        """The current policy (the random initial one is drawn on first access)."""
        if self._policy is None:
            self._policy = self._random_policy()
        return self._policy

    def _random_policy(self, like: BasePolicy | None = None) -> BasePolicy:
        """A random policy of the configured family, or of the family and size of ``like`` (restarts)."""
        rng = self._rng["policy"]
        ss, cs = self.robot.state_space, self.robot.command_space
        kind = self.config.policy if like is None else like.kind
        if like is not None:
            inputs = like.inputs
        else:
            ignored = set(self.config.policy_ignored_states)
            inputs = tuple(n for n in ss.names if n not in ignored)
        if kind == "linear":
            policy = LinearPolicy.random(ss, cs, seed=rng, inputs=inputs)
            return self._random_bias(policy, rng)
        n_basis = like.n_basis if isinstance(like, RBFPolicy) else self.config.n_basis
        mean, cov = self.initial_state_distribution()
        spread = self.config.policy_centre_std
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None)) if spread is None else np.full(len(mean), spread)
        family = RBFLinearPolicy if kind == "rbf_linear" else RBFPolicy
        centres = None
        if self.config.policy_centres == "experience" and like is not None and self.experience:
            visited = np.concatenate([ep.states for ep in self.experience])
            centres = visited[rng.choice(len(visited), size=n_basis, replace=len(visited) < n_basis)]
        policy = family.random(
            ss, cs, n_basis, seed=rng, init_state_mean=mean, init_state_std=std,
            target_scale=self.config.policy_target_scale, inputs=inputs, centre_states=centres,
        )
        return self._random_bias(policy, rng) if kind == "rbf_linear" else policy

    def _random_bias(self, policy: BasePolicy, rng: np.random.Generator) -> BasePolicy:
        """``policy`` with its linear offset drawn uniform in ``±policy_bias_scale`` (unchanged at 0)."""
        scale = self.config.policy_bias_scale
        if scale > 0:
            with torch.no_grad():
                policy.bias.copy_(torch.as_tensor(rng.uniform(-scale, scale, policy.command_dim)))
        return policy

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean `S` and covariance `S x S` of the episode start state.

        The robot's ``initial_state_distribution()`` when it has one (and it is not None); otherwise the
        sample mean and covariance of the first state of every experience episode plus
        ``config.init_var_floor`` on the diagonal.

        Raises:
            ConfigError: if the robot gives none and there is no experience yet.
        """
        S = self.robot.state_space.dim
        getter = getattr(self.robot, "initial_state_distribution", None)
        dist = getter() if callable(getter) else None
        if dist is not None:
            mean = np.asarray(dist[0], dtype=np.float64).reshape(-1)
            cov = np.asarray(dist[1], dtype=np.float64)
            if mean.shape != (S,) or cov.shape != (S, S):
                raise ConfigError(
                    f"robot.initial_state_distribution() gave mean {mean.shape} and cov {cov.shape}; "
                    f"expected ({S},) and ({S}, {S})"
                )
            return mean, 0.5 * (cov + cov.T)
        if not self.experience:
            raise ConfigError(
                f"robot {self.robot.name!r} has no initial_state_distribution(); run bootstrap() or pass "
                "initial_experience so it can be estimated from the episodes' first states"
            )
        x0 = np.stack([ep.states[0] for ep in self.experience])
        mean = x0.mean(0)
        cov = np.cov(x0.T, bias=True).reshape(S, S) if len(x0) > 1 else np.zeros((S, S))
        return mean, cov + self.config.init_var_floor * np.eye(S)

    def _search_start(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean `S` and covariance `S x S` the predictions start from: the initial state distribution plus
        ``config.search_start_std ** 2`` on the diagonal."""
        mean, cov = self.initial_state_distribution()
        cov = cov + self.config.search_start_std**2 * np.eye(len(mean))
        return torch.as_tensor(mean), torch.as_tensor(cov)

    # ---------------------------------------------------------------------------------------------------
    def _episode_seed(self) -> int:
        return int(self._rng["robot"].integers(2**31 - 1))

    def bootstrap(self, n_episodes: int | None = None) -> list[Episode]:
        """Run random-command episodes (``sim.interface.random_policy``, each command held for
        ``config.bootstrap_hold`` periods, episode ``i`` drawn as ``config.bootstrap_draw(i)``) and add them
        to the experience.

        Args:
            n_episodes: how many; None means ``config.n_bootstrap``.

        Returns:
            The new episodes (their metadata holds ``kind="bootstrap"`` and the actual ``loss``).
        """
        n = self.config.n_bootstrap if n_episodes is None else int(n_episodes)
        out = []
        for i in range(n):
            seed = self._episode_seed()
            pol = random_policy(self.robot.command_space, self._rng["robot"], hold=self.config.bootstrap_hold,
                                distribution=self.config.bootstrap_draw(i))
            ep = run_episode(self.robot, pol, self.config.horizon, seed=seed,
                             metadata={"kind": "bootstrap", "index": i})
            ep.check_finite(len(self.experience))
            ep.metadata["loss"] = self.loss.episode_cost(ep.states)
            self.experience.append(ep)
            out.append(ep)
        return out

    def _run(self, iteration: int) -> tuple[Episode, float]:
        ep = run_episode(self.robot, self.policy, self.config.horizon, seed=self._episode_seed(),
                         metadata={"kind": "policy", "iteration": iteration, "policy": self.policy.kind})
        ep.check_finite(len(self.experience))
        cost = self.loss.episode_cost(ep.states)
        ep.metadata["loss"] = cost
        self.experience.append(ep)
        return ep, cost

    def run_initial_policy(self) -> IterationRecord:
        """Run the current (initial) policy as it is and record it as iteration 0.

        Raises:
            ConfigError: if iterations have already been recorded.
        """
        if self.records:
            raise ConfigError("run_initial_policy() records iteration 0 and must come before iterate()")
        params = self.policy.get_params().tolist()
        ep, cost = self._run(0)
        rec = IterationRecord(0, cost, None, 0, 0.0, 0.0, params, ep)
        self.records.append(rec)
        return rec

    def fit_model(self) -> Any:
        """Fit a fresh GP dynamics model on all experience; returns it (also kept as ``self.model``).

        The hyperparameter search (and the FITC pseudo-input fit) starts from the previous fit's when there
        is one (``GPDynamicsModel.fit(init=...)``; ``gp_options={"warm_start": False}`` turns it off).
        """
        from dynamics_models import GPDynamicsModel

        if not self.experience:
            raise ConfigError("no experience to fit a model on: run bootstrap() or pass initial_experience")
        options = dict(self.config.gp_options)
        model = GPDynamicsModel(
            self.robot.state_space, self.robot.command_space.dim, **options,
            seed=int(self._rng["model"].integers(2**31 - 1)), prior_mean=self.prior_mean,
        )
        model.fit(self.experience, init=self._model_hyperparameters)
        self.model = model
        self._model_hyperparameters = {k: v.detach().clone() for k, v in model.warm_start_state().items()}
        return model

    def _noises(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """`S` variances of the policy's measurement noise and of the process noise in a rollout (None:
        none, as the config says)."""
        sn2 = self.model.noise_variances().detach()
        pn = self.config.process_noise
        if isinstance(pn, bool):
            process = sn2 if pn else None
        else:
            keep = torch.zeros_like(sn2)
            keep[[self.robot.state_space.names.index(n) for n in pn]] = 1.0
            process = sn2 * keep if pn else None
        excess = self.held_out_excess()
        if excess is not None:
            process = excess if process is None else process + excess
        if self.config.disturbance_std:
            names = self.robot.state_space.names
            extra = torch.zeros_like(sn2)
            for name, std in self.config.disturbance_std.items():
                extra[names.index(name)] = std**2
            process = extra if process is None else process + extra
        return (0.5 * sn2 if self.config.noisy_policy_input else None, process)

    def held_out_excess(self) -> torch.Tensor | None:
        """`S` variances (state units squared) by which the one-step predictions of earlier models fell
        short on the policy episodes they had not seen (clipped at 0), or None when
        ``config.held_out_process_noise`` is off or no policy episode has been compared yet."""
        if not self.config.held_out_process_noise or not self._held_out:
            return None
        total = np.sum([np.asarray(s, dtype=np.float64) for s, _ in self._held_out], axis=0)
        steps = sum(n for _, n in self._held_out)
        return torch.as_tensor(np.maximum(total / steps, 0.0))

    def marginal_scale(self) -> torch.Tensor | None:
        """`S` variance factors (>= 1) of the recalibrated predictions (``config.recalibrate``): per state
        entry the mean z^2 of the earlier policy episodes' states against the unrecalibrated predictions
        made for them, or None when the option is off or no policy episode has been compared yet."""
        if not self.config.recalibrate or not self._recal:
            return None
        sums = np.sum([np.asarray(z, dtype=np.float64) for z, _ in self._recal], axis=0)
        counts = np.sum([np.asarray(c, dtype=np.float64) for _, c in self._recal], axis=0)
        mean = np.divide(sums, counts, out=np.ones_like(sums), where=counts > 0)
        return torch.as_tensor(np.maximum(mean, 1.0))

    def _compare_prediction(self, prediction: Rollout, scale: torch.Tensor | None, ep: Episode) -> None:
        """Add episode ``ep``'s z^2 against ``prediction`` (recalibrated by ``scale``, undone here) to the
        record; entries predicted with no spread (an exactly known phase) are not counted."""
        mean = prediction.means.detach().numpy()
        var = torch.diagonal(prediction.covs.detach(), dim1=-2, dim2=-1).numpy()
        if scale is not None:
            var = var / scale.numpy()
        n = min(len(mean), len(ep.states))
        x = np.asarray(ep.states[1:n], dtype=np.float64)
        m, v = mean[1:n], var[1:n]
        counted = v > 10.0 * PSD_FLOOR
        z2 = np.where(counted, (x - m) ** 2 / np.where(counted, v, 1.0), 0.0)
        self._recal.append(([float(a) for a in z2.sum(0)], [int(c) for c in counted.sum(0)]))

    def _compare_held_out(self, model: Any, ep: Episode) -> None:
        """Add episode ``ep``'s one-step residuals under ``model`` (which did not see it) to the record."""
        x = torch.as_tensor(np.array(ep.states[:-1], dtype=np.float64))
        u = torch.as_tensor(np.array(ep.commands, dtype=np.float64))
        with torch.no_grad():
            mean, var = model.predict(x, u, include_noise=True)
        residual = torch.as_tensor(np.array(ep.states[1:], dtype=np.float64)) - x - mean
        excess = (residual**2 - var).sum(0)
        self._held_out.append(([float(v) for v in excess], int(x.shape[0])))

    def _screen_starts(self, policy: BasePolicy, objective: Callable[[], torch.Tensor]) -> None:
        """Set ``policy`` to the lowest predicted ``objective()`` among its current parameters and
        ``config.screen_starts`` fresh random ones (drawn from the policy RNG stream)."""
        with torch.no_grad():
            best_params, best = policy.get_params(), float(objective())
            current, chosen = best, 0
            for k in range(1, self.config.screen_starts + 1):
                policy.set_params(self._random_policy(like=policy).get_params())
                value = float(objective())
                if math.isfinite(value) and value < best:
                    best_params, best, chosen = policy.get_params(), value, k
            policy.set_params(best_params)
        if chosen:
            log.info("search starts from screened random policy %d of %d: predicted J %.4g (current %.4g)",
                        chosen, self.config.screen_starts, best, current)

    def reference_loss(self) -> float:
        """Mean ``loss`` of the episodes the learner started from (the experience that is not one of its
        iterations' episodes: the random bootstrap and any initial experience).

        Raises:
            ConfigError: when there are none.
        """
        own = {id(r.episode) for r in self.records}
        start = [ep for ep in self.experience if id(ep) not in own]
        if not start:
            raise ConfigError("no bootstrap or initial experience: the refined loss has no reference")
        return float(np.mean([self.loss.episode_cost(ep.states) for ep in start]))

    def search_exploration(self) -> float:
        """The exploration weight ``b`` of the next search: ``config.exploration``, or 0 when
        ``config.explore_above`` is set and the last recorded episode's loss is at most that fraction of
        :meth:`reference_loss` (the first search always explores)."""
        b = self.config.exploration
        if b == 0.0 or self.config.explore_above is None or not self.records:
            return b
        last = self.records[-1].episode_loss
        return b if last > self.config.explore_above * self.reference_loss() else 0.0

    def search_loss(self) -> SaturatingLoss:
        """The loss the next search minimises: ``refined_loss`` when there is one and the last recorded
        episode's loss is at most ``config.refine_below`` times :meth:`reference_loss`, else ``loss``."""
        if self.refined_loss is None or not self.records:
            return self.loss
        last = self.records[-1].episode_loss
        return self.refined_loss if last <= self.config.refine_below * self.reference_loss() else self.loss

    def predict(self, policy: BasePolicy | None = None, horizon: int | None = None) -> Rollout:
        """The analytic rollout of ``policy`` (default the current one) under the last fitted model."""
        if self.model is None:
            raise ConfigError("no fitted model: call fit_model() or iterate() first")
        m0, s0 = self._search_start()
        with torch.no_grad():
            T = horizon or self.config.horizon
            return rollout(policy or self.policy, self.model, self.loss, m0, s0, T, *self._noises(),
                           marginal_scale=self.marginal_scale())

    def iterate(self) -> IterationRecord:
        """One learning iteration: fit → optimise (from the current policy) → run one episode → record.

        Returns:
            The new :class:`IterationRecord` (also appended to ``records``).

        Raises:
            ConfigError: when there is no experience yet.
        """
        iteration = self.records[-1].iteration + 1 if self.records else 1
        policy = self.policy
        n_data = sum(ep.length for ep in self.experience)
        t0 = time.perf_counter()
        model = self.fit_model()
        fit_s = time.perf_counter() - t0

        m0, s0 = self._search_start()
        T = self.config.horizon

        noises = self._noises()
        scale = self.marginal_scale()
        if scale is not None:
            names = self.robot.state_space.names
            top = sorted(range(len(names)), key=lambda i: -float(scale[i]))[:3]
            log.info("predictions recalibrated: variance x %s", ", ".join(
                f"{float(scale[i]):.3g} ({names[i]})" for i in top))
        b = self.search_exploration()
        loss = self.search_loss()

        def objective() -> torch.Tensor:
            return rollout(policy, model, loss, m0, s0, T, *noises, exploration=b,
                           marginal_scale=scale).objective

        def restart(k: int) -> np.ndarray:
            return self._random_policy(like=policy).get_params()

        if self.config.screen_starts:
            self._screen_starts(policy, objective)
        single = loss is not self.loss and not self.config.refined_restarts
        result = optimise_policy(
            policy, objective, max_iterations=self.config.max_iterations,
            restarts=0 if single else self.config.restarts, max_evaluations=self.config.max_evaluations,
            max_seconds=self.config.max_seconds, restart_params=restart,
            plateau=self.config.plateau_level * T,
            plateau_restarts=0 if single else self.config.plateau_restarts,
            restart_above=-math.inf if self.config.restart_level is None else self.config.restart_level * T,
        )
        self.last_optimisation = result
        with torch.no_grad():
            self.search_predictions[iteration] = rollout(policy, model, self.loss, m0, s0, T, *noises,
                                                         marginal_scale=scale)
        params = policy.get_params().tolist()
        ep, cost = self._run(iteration)
        if self.config.held_out_process_noise:
            self._compare_held_out(model, ep)
        if self.config.recalibrate:
            self._compare_prediction(self.search_predictions[iteration], scale, ep)
        predicted = result.objective
        if b != 0.0 or loss is not self.loss:  # the record holds the expected J in the loss
            predicted = float(self.search_predictions[iteration].losses.sum())
        rec = IterationRecord(
            iteration, cost, _finite_or_none(predicted), n_data, fit_s, result.seconds, params, ep,
            optimiser={"n_evaluations": result.n_evaluations, "best_start": result.best_start,
                       "initial_objective": _finite_or_none(result.initial_objective),
                       "start_objectives": [_finite_or_none(v) for v in result.start_objectives],
                       "stopped_by_clock": result.stopped_by_clock, "n_bad_trials": result.n_bad_trials,
                       **({"refined": loss is not self.loss} if self.refined_loss is not None else {}),
                       **({"explored": b != 0.0} if self.config.explore_above is not None else {})},
        )
        self.records.append(rec)
        log.info("iteration %d: loss %.4g (predicted %.4g), %d points, fit %.1f s, optimise %.1f s%s",
                 iteration, cost, predicted, n_data, fit_s, result.seconds,
                 ", searched the refined loss" if loss is not self.loss else "")
        return rec

    def learn(self, n_iterations: int) -> list[IterationRecord]:
        """Run ``n_iterations`` of :meth:`iterate` (bootstrapping first if there is no experience)."""
        if not self.experience:
            self.bootstrap()
        return [self.iterate() for _ in range(n_iterations)]

    # ---------------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: config, seed, loss, spaces, policy, experience, records, RNGs."""
        index = {id(ep): i for i, ep in enumerate(self.experience)}
        records = []
        for r in self.records:
            d = {**r.summary(), "policy_params": r.policy_params, "optimiser": r.optimiser,
                 "experience_index": index[id(r.episode)]}
            records.append(d)
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "config": self.config.model_dump(),
            "seed": self.seed,
            "loss": self.loss.to_dict(),
            "refined_loss": None if self.refined_loss is None else self.refined_loss.to_dict(),
            **_space_to_dict(self.robot.state_space, self.robot.command_space),
            "policy": None if self._policy is None else self._policy.to_dict(),
            "experience": [_episode_to_dict(ep) for ep in self.experience],
            "records": records,
            "rng": {k: g.bit_generator.state for k, g in self._rng.items()},
            "model_hyperparameters": None if self._model_hyperparameters is None else {
                k: v.tolist() for k, v in self._model_hyperparameters.items()},
            "held_out": [[s, n] for s, n in self._held_out],
            "recalibration": [[z, c] for z, c in self._recal],
        }

    def save(self, path: str | Path) -> Path:
        """Write :meth:`state_dict` as JSON (floats round-trip exactly); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.state_dict(), default=_json_default))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path, robot: Robot, *, prior_mean: Any = None) -> PILCOLearner:
        """Resume a learner saved by :meth:`save` on ``robot`` (which must have the same spaces).

        Args:
            path: the JSON file.
            robot: the robot to continue on.
            prior_mean: the GP prior mean, if the saved run used one (it is not saved).

        Raises:
            ConfigError: if the file is not a learner save or the robot's spaces differ from the saved ones.
        """
        data = json.loads(Path(path).read_text())
        if data.get("format") != _FORMAT:
            raise ConfigError(f"{path} is not a PILCO learner save (format {data.get('format')!r})")
        if data.get("version") != _VERSION:
            raise ConfigError(
                f"{path} has learner save version {data.get('version')}; this code reads {_VERSION}"
            )
        state_space, command_space = _space_from_dict(data)
        if (state_space.names != robot.state_space.names
                or tuple(state_space.angle_indices) != tuple(robot.state_space.angle_indices)
                or command_space.names != robot.command_space.names):
            raise ConfigError(
                f"{path} was saved for states {state_space.names} and commands {command_space.names}; the "
                f"robot has {robot.state_space.names} and {robot.command_space.names}"
            )
        loss = SaturatingLoss.from_dict(data["loss"], robot.state_space)
        refined = data.get("refined_loss")  # absent in older saves
        refined = None if refined is None else SaturatingLoss.from_dict(refined, robot.state_space)
        policy = None if data["policy"] is None else BasePolicy.from_dict(data["policy"])
        self = cls(robot, loss, config=LearnerConfig(**data["config"]), seed=data["seed"],
                   initial_policy=policy, prior_mean=prior_mean, refined_loss=refined)
        self.experience = [_episode_from_dict(e) for e in data["experience"]]
        for r in data["records"]:
            self.records.append(IterationRecord(
                iteration=r["iteration"], episode_loss=r["episode_loss"], predicted_loss=r["predicted_loss"],
                n_data=r["n_data"], fit_seconds=r["fit_seconds"], optimise_seconds=r["optimise_seconds"],
                policy_params=r["policy_params"], episode=self.experience[r["experience_index"]],
                optimiser=r["optimiser"],
            ))
        for k, state in data["rng"].items():
            self._rng[k].bit_generator.state = state
        self._held_out = [(list(s), int(n)) for s, n in data.get("held_out", [])]  # absent in older saves
        self._recal = [(list(z), [int(k) for k in c]) for z, c in data.get("recalibration", [])]  # likewise
        hyp = data.get("model_hyperparameters")  # absent in older saves: the next fit starts cold
        if hyp is not None:
            self._model_hyperparameters = {k: torch.tensor(v, dtype=torch.float64) for k, v in hyp.items()}
        return self
