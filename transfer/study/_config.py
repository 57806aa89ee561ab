"""The study schema: what a study YAML may say, validated with pydantic.

Order of precedence (the one place it is stated): **built-in defaults < the study YAML < command-line
flags** (``--output``, ``--executor``, ``--workers``, ``--address`` and ``--set key.path=value``). The
Python equivalent of the flags is the ``overrides`` argument of :func:`load_study`.

Every error names the file, the line and the field, and lists the valid values::

    studies/bad.yaml:7: setups[1].experience: Input should be 'REAL-RAND', 'SIM-RAND', 'SIM-ALL',
    'MIXED-ALL', 'SIM-CAL-RAND', 'SIM-CAL-ALL' or 'MIXED-CAL-ALL' (got 'REAL')

Setups are written ``EXPERIENCE/POLICY[/PRIOR]``. The names (the paper's, Meger et al. 2015 Sec. IV-D,
then those beyond it; ``docs/beyond-table1.md``):

====================  ============================================================================
name                  what the target learning run gets
====================  ============================================================================
*seed experience*
``REAL-RAND``         J random-command episodes on the target (the paper's tabula rasa data)
``SIM-RAND``          J random-command episodes in the source simulator
``SIM-ALL``           all experience of the simulated run from SIM-RAND
``MIXED-ALL``         REAL-RAND plus the trace of the simulated run bootstrapped from REAL-RAND
``SIM-CAL-RAND``      J random-command episodes in the *calibrated* simulator
``SIM-CAL-ALL``       all experience of the calibrated simulator's run from SIM-CAL-RAND
``MIXED-CAL-ALL``     REAL-RAND plus the trace of the calibrated simulator's run from REAL-RAND
*initial policy*
``RAND``              a random policy
``SIM-FROM-SIM``      the policy of the simulated run from SIM-RAND
``SIM-FROM-REAL``     the policy of the simulated run from REAL-RAND
``SIM-CAL-FROM-SIM``  the policy of the calibrated simulator's run from SIM-CAL-RAND
``SIM-CAL-FROM-REAL`` the policy of the calibrated simulator's run from REAL-RAND
*prior mean* (optional third part; omitted: a zero prior mean, as the paper)
``GP-SIM-PRIOR``      the dynamics GP's prior mean is a GP fitted to the source simulator's experience
                      (the SIM-ALL data), so it learns the target-minus-simulator residual (Cutler &
                      How 2015); its moments propagate exactly (a sum of RBF networks)
``GP-SIM-CAL-PRIOR``  the same with the calibrated simulator's experience (the SIM-CAL-ALL data)
====================  ============================================================================

The calibrated simulator is the source simulator with the ``calibration`` section's HydroParams entries
fitted to each (task, seed)'s REAL-RAND episodes (``transfer.calibration``), in the loop. A prior mean is
combined with REAL-RAND seed experience only: with simulator data in the GP's training set the residual
would be simulator-minus-simulator there. Setups that move anything from a simulator to the target need
the simulator's state and command layout to be the target's; a study where they differ is refused here.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from dynamics_models import GPDynamicsModel
from sim.errors import ConfigError
from sim.hydro import HydroParams
from sim.interface import CommandSpace, StateSpace
from sim.robots import DEFAULT_TARGET_PROFILE, TARGET_PROFILES
from sim.sensors import BODY_STATE, encoder_name, phase_name
from sim.tasks import TASKS, get_task
from transfer.calibration._config import CalibrationConfig
from transfer.pilco import BootstrapCommands

Experience = Literal[
    "REAL-RAND", "SIM-RAND", "SIM-ALL", "MIXED-ALL", "SIM-CAL-RAND", "SIM-CAL-ALL", "MIXED-CAL-ALL"
]
"""Seed experience of a target learning run (paper Sec. IV-D, EXP-*; ``*-CAL-*``: the calibrated
simulator's)."""

InitialPolicy = Literal["RAND", "SIM-FROM-SIM", "SIM-FROM-REAL", "SIM-CAL-FROM-SIM", "SIM-CAL-FROM-REAL"]
"""Starting iterate of policy search on the target (paper Sec. IV-D, POLI-*; ``SIM-CAL-*``: learned in the
calibrated simulator)."""

PriorMean = Literal["GP-SIM-PRIOR", "GP-SIM-CAL-PRIOR"]
"""Prior mean of the target's dynamics GP: a GP fitted to a simulator's experience (None: zero)."""

Flipper = Literal["front_left", "front_right", "middle_left", "middle_right", "back_left", "back_right"]

EXPERIENCES: tuple[str, ...] = get_args(Experience)
INITIAL_POLICIES: tuple[str, ...] = get_args(InitialPolicy)
PRIOR_MEANS: tuple[str, ...] = get_args(PriorMean)

UNCALIBRATED: dict[str, str] = {
    "SIM-CAL-RAND": "SIM-RAND", "SIM-CAL-ALL": "SIM-ALL", "MIXED-CAL-ALL": "MIXED-ALL",
    "SIM-CAL-FROM-SIM": "SIM-FROM-SIM", "SIM-CAL-FROM-REAL": "SIM-FROM-REAL",
    "GP-SIM-CAL-PRIOR": "GP-SIM-PRIOR",
}
"""Each calibrated setup part's counterpart from the uncalibrated source simulator (:attr:`Setup.twin`)."""

CALIBRATED_NAMES = frozenset(UNCALIBRATED)
"""Setup parts that use the calibrated simulator (a study with any of them needs ``calibration``)."""

_NEEDS: dict[str, frozenset[str]] = {
    "REAL-RAND": frozenset({"target-rand"}),
    "SIM-RAND": frozenset({"source-rand"}),
    "SIM-ALL": frozenset({"sim-from-sim"}),
    "MIXED-ALL": frozenset({"sim-from-real"}),
    "SIM-CAL-RAND": frozenset({"cal-rand"}),
    "SIM-CAL-ALL": frozenset({"cal-from-sim"}),
    "MIXED-CAL-ALL": frozenset({"cal-from-real"}),
    "RAND": frozenset(),
    "SIM-FROM-SIM": frozenset({"sim-from-sim"}),
    "SIM-FROM-REAL": frozenset({"sim-from-real"}),
    "SIM-CAL-FROM-SIM": frozenset({"cal-from-sim"}),
    "SIM-CAL-FROM-REAL": frozenset({"cal-from-real"}),
    "GP-SIM-PRIOR": frozenset({"prior-sim"}),
    "GP-SIM-CAL-PRIOR": frozenset({"prior-cal"}),
}
"""The shared unit (``transfer.study._units``) each setup part reads."""

PAPER_SETUPS: tuple[tuple[str, str], ...] = (
    ("REAL-RAND", "RAND"),
    ("SIM-RAND", "RAND"),
    ("REAL-RAND", "SIM-FROM-SIM"),
    ("REAL-RAND", "SIM-FROM-REAL"),
    ("SIM-ALL", "SIM-FROM-SIM"),
    ("MIXED-ALL", "SIM-FROM-REAL"),
)
"""The paper's six transfer setups (Table I rows 1-6), the default ``setups``."""

TABULA_RASA = ("REAL-RAND", "RAND")

MAX_SEEDS = 10_000
"""The most seeds a study may have (each is a learning run per task and setup)."""

_FORBID = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

_LATER_LEARNING_OPTIONS: dict[str, Any] = {
    "disturbance_std": {}, "held_out_process_noise": False, "bootstrap_hold": 1,
    "bootstrap_commands": "uniform", "exploration": 0.0, "exact_phases": False, "loss_width": None,
    "hold_rate_weight": None, "refine_below": None,
    "explore_above": None, "angle_rate_mean": [], "recalibrate": False, "held_commands": {},
    "kinematic_mean": False,
}
"""``learning`` options added after results were first committed, with their defaults: a study's identity
(and hash) leaves each out while it has its default, so existing results keep their hashes."""

_LATER_OPTIMISER_OPTIONS: dict[str, Any] = {"max_evaluations": None, "screen_starts": 0,
                                             "restart_level": None, "refined_restarts": True}
"""The same for ``learning.optimiser``."""

_LATER_POLICY_OPTIONS: dict[str, Any] = {"ignored_states": [], "bias_scale": 0.0, "centres": "start"}
"""The same for ``learning.policy``."""


TASK_WIDE_LEARNING = ("bootstrap_episodes", "target_iterations", "sim_iterations")
"""``learning`` options that are the study's for every task (``Study.task_learning`` may not set them)."""


class Setup(BaseModel):
    """One transfer setup: a (seed experience, initial policy[, prior mean]) combination.

    In YAML a setup is written ``"REAL-RAND/RAND"``, ``"REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-CAL-PRIOR"``,
    ``{experience: REAL-RAND, policy: RAND, prior: GP-SIM-PRIOR}``, or the paper's row number ``1``-``6``.
    The names are tabled in this module's docstring.
    """

    model_config = _FORBID

    experience: Experience = Field(description="seed experience: " + ", ".join(EXPERIENCES))
    policy: InitialPolicy = Field(description="initial policy: " + ", ".join(INITIAL_POLICIES))
    prior: PriorMean | None = Field(
        None, description="prior mean of the target's dynamics GP: " + ", ".join(PRIOR_MEANS)
        + "; None (omitted): zero, as the paper"
    )

    @model_validator(mode="before")
    @classmethod
    def _parse_short_forms(cls, value: Any) -> Any:
        if isinstance(value, bool):
            return value
        if isinstance(value, int):
            if not 1 <= value <= len(PAPER_SETUPS):
                raise ValueError(
                    f"paper setup number must be 1..{len(PAPER_SETUPS)} (got {value}); or write "
                    "'EXPERIENCE/POLICY[/PRIOR]', e.g. 'REAL-RAND/RAND'"
                )
            exp, pol = PAPER_SETUPS[value - 1]
            return {"experience": exp, "policy": pol}
        if isinstance(value, str):
            parts = [p.strip() for p in value.split("/")]
            if len(parts) not in (2, 3):
                raise ValueError(
                    f"a setup is written 'EXPERIENCE/POLICY[/PRIOR]' (got {value!r}); experiences: "
                    f"{', '.join(EXPERIENCES)}; policies: {', '.join(INITIAL_POLICIES)}; priors: "
                    f"{', '.join(PRIOR_MEANS)}"
                )
            out = {"experience": parts[0].upper(), "policy": parts[1].upper()}
            if len(parts) == 3:
                out["prior"] = parts[2].upper()
            return out
        return value

    @model_validator(mode="after")
    def _prior_with_target_data(self) -> Setup:
        if self.prior is not None and self.experience != "REAL-RAND":
            raise ValueError(
                f"{self.name}: a prior mean goes with REAL-RAND seed experience only "
                f"(got {self.experience}): "
                f"the GP then learns the target-minus-simulator residual, and {self.experience}'s simulator "
                f"data would make it learn simulator-minus-simulator; write REAL-RAND/{self.policy}/"
                f"{self.prior}"
            )
        return self

    @property
    def name(self) -> str:
        """``"EXPERIENCE/POLICY"`` (``"EXPERIENCE/POLICY/PRIOR"`` with a prior mean), the setup's name in
        records and tables."""
        base = f"{self.experience}/{self.policy}"
        return base if self.prior is None else f"{base}/{self.prior}"

    @property
    def slug(self) -> str:
        """A file-name-safe form of :attr:`name`."""
        base = f"{self.experience}__{self.policy}"
        return base if self.prior is None else f"{base}__{self.prior}"

    @property
    def paper_row(self) -> int | None:
        """Row of the paper's Table I for this setup, or ``None``."""
        key = (self.experience, self.policy)
        return PAPER_SETUPS.index(key) + 1 if key in PAPER_SETUPS and self.prior is None else None

    @property
    def needs(self) -> frozenset[str]:
        """Shared units this setup reads directly: ``target-rand``, ``source-rand``, ``sim-from-sim``,
        ``sim-from-real``, ``cal-rand``, ``cal-from-sim``, ``cal-from-real``, ``prior-sim``, ``prior-cal``
        (``transfer.study._units``)."""
        need = _NEEDS[self.experience] | _NEEDS[self.policy]
        return need | (_NEEDS[self.prior] if self.prior is not None else frozenset())

    @property
    def calibrated(self) -> bool:
        """Whether the setup uses the calibrated simulator (needs the study's ``calibration``)."""
        return bool({self.experience, self.policy, self.prior} & CALIBRATED_NAMES)

    @property
    def twin(self) -> Setup | None:
        """The same setup with the source simulator in place of the calibrated one (each part in
        :data:`UNCALIBRATED` replaced: ``MIXED-CAL-ALL/SIM-CAL-FROM-REAL`` has ``MIXED-ALL/SIM-FROM-REAL``).
        What calibration changes is this setup against its twin. ``None`` for an uncalibrated setup."""
        if not self.calibrated:
            return None
        return Setup(experience=UNCALIBRATED.get(self.experience, self.experience),
                     policy=UNCALIBRATED.get(self.policy, self.policy),
                     prior=None if self.prior is None else UNCALIBRATED.get(self.prior, self.prior))

    @property
    def uses_simulator(self) -> bool:
        """Whether the setup moves anything (experience, a policy, a prior mean) from a simulator to the
        target (then their state and command layouts must agree)."""
        return bool(self.needs - {"target-rand"})


class RobotOptions(BaseModel):
    """Options shared by the source simulator and the target robot."""

    model_config = _FORBID

    active_flippers: tuple[Flipper, ...] = Field(
        ("back_left", "back_right"), description="flippers the policy drives; the others are held still"
    )
    episode_length: int | Literal["task"] = Field(
        20,
        description="control periods per episode T, or 'task': each task's own "
        "(sim.tasks.Task.episode_length: 20, and 30 for task 7, whose manoeuvre does not fit in 20 s)",
    )
    command_period: float = Field(1.0, gt=0, description="seconds each periodic leg command is held")

    @field_validator("episode_length")
    @classmethod
    def _length(cls, value: int | str) -> int | str:
        if value != "task" and not 0 < int(value) <= 100_000:
            raise ValueError(f"episode_length is 1..100000 control periods or 'task' (got {value!r})")
        return value

    @field_validator("active_flippers")
    @classmethod
    def _distinct(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if not value:
            raise ValueError("at least one active flipper is needed")
        if len(set(value)) != len(value):
            raise ValueError(f"active flippers repeat: {list(value)}")
        return value


class PolicyOptions(BaseModel):
    """The policy of every learning run (``LearnerConfig`` policy fields)."""

    model_config = _FORBID

    kind: Literal["rbf", "rbf_linear", "linear"] = Field(
        "rbf", description="policy family (the paper: rbf; rbf_linear: an RBF network plus a linear feedback "
        "on the same features, transfer.pilco.RBFLinearPolicy)")
    n_basis: int = Field(10, gt=0, le=10_000, description="RBF basis functions")
    target_scale: float = Field(
        1.0, gt=0, description="random RBF targets are uniform in +-this many pre-command units"
    )
    bias_scale: float = Field(
        0.0, ge=0, le=10, description="random rbf_linear / linear policies get offsets uniform in +-this "
        "many pre-command units (pi/2: a random constant command anywhere in the bounds); 0: none")
    centres: Literal["start", "experience"] = Field(
        "start", description="RBF centres of the optimiser's restarts: 'start', around the initial state "
        "(as the first policy); 'experience', at states drawn from all experience so far, so a restart can "
        "act differently where the robot has been (LearnerConfig.policy_centres)")
    ignored_states: list[str] = Field(
        default_factory=list, description="learner-state entries the policy does not see (pilcoV0.9's poli "
        "lists those it does), e.g. [roll] for a corkscrew, whose loss ignores the roll angle it sweeps")

    @field_validator("ignored_states")
    @classmethod
    def _ignored_names(cls, value: list[str]) -> list[str]:
        _check_state_names(value, "policy.ignored_states must be")
        return value


class OptimiserOptions(BaseModel):
    """Policy search of every learning iteration (``LearnerConfig`` optimiser fields)."""

    model_config = _FORBID

    max_iterations: int = Field(
        100, gt=0, le=100_000, description="L-BFGS iterations (line searches) per optimiser start"
    )
    max_evaluations: int | None = Field(
        None, gt=0, le=1_000_000,
        description="objective evaluations per optimiser start (None: 1.25 x max_iterations, torch's cap)",
    )
    restarts: int = Field(0, ge=0, le=100, description="extra optimiser starts from fresh random policies")
    restart_level: float | None = Field(
        None, gt=0, le=1, allow_inf_nan=False,
        description="the restarts run only while the search's best predicted loss per step is at or above "
        "this (0-1 of the saturating loss): a search whose start from the current policy already predicts "
        "a loss this low skips them (LearnerConfig.restart_level); null: always")
    refined_restarts: bool = Field(
        True, description="whether searches of the refined loss (learning.refine_below) run the restarts "
        "too; false: they start from the current policy only (LearnerConfig.refined_restarts)")
    screen_starts: int = Field(
        0, ge=0, le=10_000, description="fresh random policies whose predicted loss is compared with the "
        "current policy's before each search; the search starts from the best (0: none, pilcoV0.9)")
    max_seconds: float = Field(
        600.0,
        gt=0,
        description="wall-clock budget of one optimisation, seconds; keep it above what max_iterations "
        "needs, or results stop being reproducible",
    )


class LearningOptions(BaseModel):
    """PILCO options for every learning run (simulated and target)."""

    model_config = _FORBID

    bootstrap_episodes: int = Field(
        5, gt=0, le=1000, description="random-command episodes J (REAL-RAND, SIM-RAND)"
    )
    bootstrap_hold: int = Field(
        1, gt=0, le=1000, description="command periods each random bootstrap command is held for: 1 is the "
        "paper's fresh random command every period; longer holds explore manoeuvres a command must be kept "
        "up for (a full roll), which commands changing every period average out"
    )
    bootstrap_commands: BootstrapCommands = Field(
        "uniform", description="how each random bootstrap command is drawn: uniform within the bounds (the "
        "paper's); binary, every entry at its lower or upper bound (a random binary excitation: the full "
        "amplitude, frequency and offset a manoeuvre needs are at the bounds, which a uniform draw seldom "
        "reaches in several entries at once); or grouped_binary, binary with each flipper's amplitude and "
        "frequency at the same bound together (the robot's command groups: a flipper pushes only with both "
        "up); a list cycles over the bootstrap episodes, e.g. [uniform, grouped_binary]: episodes 1, 3, 5 "
        "uniform, 2, 4 grouped binary"
    )
    target_iterations: int = Field(10, gt=0, le=1000, description="learning iterations N on the target robot")
    sim_iterations: int = Field(
        10, gt=0, le=1000, description="learning iterations of each shared simulated run"
    )
    sim_policy: Literal["best", "final"] = Field(
        "best",
        description="which policy of a simulated run seeds the target: the one whose simulated episode "
        "had the lowest loss, or the last one",
    )
    policy: PolicyOptions = Field(default_factory=PolicyOptions)
    optimiser: OptimiserOptions = Field(default_factory=OptimiserOptions)
    gp: dict[str, Any] = Field(
        default_factory=dict, description="GP model options (dynamics_models.GPDynamicsModel arguments)"
    )
    init_var_floor: float = Field(
        1e-4, ge=0, description="variance added to an initial-state covariance estimated from experience"
    )
    command_phases: bool = Field(
        True,
        description="the dynamics GP also sees sin/cos of each active flipper's phase one command period "
        "after its command started (2 pi T f + phi: the phase its encoder is read at; "
        "sim.plc.plc_command_phases)",
    )
    exact_phases: bool = Field(
        False,
        description="the flippers' PLC oscillator phases are predicted exactly (each advances by 2 pi T f "
        "over a control period: sim.plc.plc_phase_advances, the GP's linear_outputs) instead of by the "
        "dynamics GP, which then models two fewer outputs; false: the GP models every state entry",
    )
    angle_rate_mean: tuple[Literal["roll", "pitch", "yaw"], ...] = Field(
        (),
        description="attitude angles whose change over a control period T has the dynamics GP's prior mean "
        "T times the angle's own body rate (roll: roll_rate; the GP's linear_mean, dynamics_models."
        "GPDynamicsModel): the GP learns the rest, and where the data have not shown a rotation at this "
        "attitude the model lets it go on instead of stopping it (a zero prior mean predicts no change "
        "far from the data); exact moments. T p is the roll angle's rate at small pitch; pitch and yaw "
        "follow their body rates only near level flight. []: a zero prior mean, as pilcoV0.9",
    )
    kinematic_mean: bool = Field(
        False,
        description="the attitude angles' change over a control period T has the dynamics GP's prior mean "
        "T times the Euler-angle rates at zero pitch, from the body rates and the roll angle: roll T p, "
        "pitch T (q cos(roll) - r sin(roll)), yaw T (q sin(roll) + r cos(roll)) (sim.sensors."
        "kinematic_means; the GP's linear_mean and product_mean, exact moments). Upside down the same body "
        "yaw rate turns the heading the other way: with this the model knows it before it has data there, "
        "and the GP learns what the kinematics leave. Replaces angle_rate_mean (not both). false: none",
    )
    process_noise: bool | Literal["encoders"] | tuple[str, ...] = Field(
        "encoders",
        description="state entries whose dynamics-GP noise the predicted rollouts add at every step as "
        "process noise: 'encoders' (the active flippers' encoder angles, sampled at a flapping phase the "
        "state does not carry), a list of state names, true (all) or false (none, as pilcoV0.9)",
    )

    held_commands: dict[str, float] = Field(
        default_factory=dict,
        description="command entries held fixed, so that the learner's policy and model command only the "
        "others (sim.interface.HeldCommands on every robot of the study's learning runs): a PLC field "
        "(amplitude, frequency, phase, offset) for every active flipper, or one entry "
        "'<flipper>.<field>', each with its value in the field's units and bounds (amplitude 0-1 rad, "
        "frequency 0-3.5 Hz, phase -pi..pi rad, offset -pi/2..pi/2 rad). {frequency: 3.5, phase: 0}: every "
        "flipper flaps at the fastest rate, in phase, and the learner commands amplitude and offset (the "
        "body torques of the hand-written controllers); {}: the learner commands every entry, as the paper",
    )
    held_out_process_noise: bool = Field(
        False,
        description="predicted rollouts add as process noise the variance by which earlier models' one-step "
        "predictions fell short on the policy episodes they had not seen (LearnerConfig."
        "held_out_process_noise: the model's measured over-confidence); false: none, as pilcoV0.9",
    )
    recalibrate: bool = Field(
        False,
        description="predicted state marginals are widened by the spread measured on the run's own held-out "
        "episodes: each variance times the mean z^2 of the earlier policy episodes' states against the "
        "predictions made for them, where above 1 (LearnerConfig.recalibrate); the search minimises the "
        "expected loss under them. false: the model's own marginals, as pilcoV0.9",
    )
    exploration: float = Field(
        0.0,
        ge=-10.0,
        le=10.0,
        description="b, pilcoV0.9's cost.expl: the policy search minimises the predicted J plus b times the "
        "sum of the loss's predicted standard deviations; negative b explores (optimism where the model is "
        "unsure), positive avoids uncertainty; 0: none, as pilcoV0.9 (LearnerConfig.exploration)",
    )
    explore_above: float | None = Field(
        None, gt=0, allow_inf_nan=False,
        description="explore (the exploration weight above) only until a run has reached its target: in its "
        "first search and while the last episode's loss, in the learner's loss, is above this fraction of "
        "the run's random episodes' mean; at or below it the search minimises the expected loss "
        "(LearnerConfig.explore_above). Needs a non-zero exploration; null: explore in every search",
    )
    loss_width: float | tuple[float, ...] | None = Field(
        None,
        description="the saturating width(s) of every task's loss, replacing the task's own "
        "(sim.tasks.Task.width, 1 for the paper's tasks): a number > 0, or a list of them for a scale "
        "mixture (the mean of one saturating loss per width, pilcoV0.9's cost.width array: the wide terms "
        "keep a gradient far from the target, the narrow ones reward precision near it); null: the task's "
        "width. Episode losses and the search's predictions are in this loss; the run criterion's loss "
        "half stays in the task's own (transfer.report.task_success)",
    )
    hold_rate_weight: float | dict[str, float] | None = Field(
        None,
        description="a loss weight, 1/(rad/s)^2, on each of the three body rates (roll_rate, pitch_rate, "
        "yaw_rate) towards 0, added to every angle task's loss (a held attitude is one that does not turn "
        "on: without it a turn that passes its target costs almost nothing until it is some 30 degrees "
        "past). 10 makes a 0.1 rad/s (6 degrees/s) drift cost about what a 18-degree miss does; a mapping "
        "weighs only the rates it names, each its own, e.g. {yaw_rate: 10, pitch_rate: 10} (a roll that "
        "must go fast on its way, held still in heading); rate tasks (sim.tasks.Task.kind 'rate') are left "
        "alone; null: the task's own weights. Like loss_width it shapes the learner's loss only: the run "
        "criterion's loss half stays in the task's own",
    )
    refine_below: float | None = Field(
        None, gt=0, allow_inf_nan=False,
        description="use the loss that loss_width and hold_rate_weight shape only once a run has reached its "
        "target: a search minimises it while the last episode's loss, in the task's own loss, is at most "
        "this fraction of the run's random episodes' mean (0.5: the run criterion's loss half), and the "
        "task's own loss otherwise (LearnerConfig.refine_below), so a loss sharper at the target does not "
        "flatten the way there; episode losses and predictions are then in the task's own loss. Needs "
        "loss_width or hold_rate_weight; null: the shaped loss (if any) in every search",
    )
    disturbance_std: dict[str, float] = Field(
        default_factory=dict,
        description="standard deviation per command period (state units: rad/s, rad, m) of a random "
        "disturbance the predicted rollouts add to these state entries, e.g. {yaw_rate: 0.02}: the policy "
        "search must then correct forces the model does not explain, and learns feedback "
        "(LearnerConfig.disturbance_std); {}: none, as pilcoV0.9",
    )

    @field_validator("hold_rate_weight", mode="before")
    @classmethod
    def _rate_weights(cls, value: Any) -> Any:
        from sim.sensors import BODY_RATES

        def weight(w: Any, where: str) -> float:
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w) or w < 0:
                raise ValueError(f"{where} must be a finite number >= 0, 1/(rad/s)^2 (got {w!r})")
            return float(w)

        if value is None:
            return None
        if isinstance(value, Mapping):
            unknown = [k for k in value if k not in BODY_RATES]
            if unknown or not value:
                raise ValueError(
                    f"hold_rate_weight names body rates, {', '.join(BODY_RATES)}, each with its weight "
                    f"(got {dict(value)!r})")
            return {k: weight(v, f"hold_rate_weight.{k}") for k, v in value.items()}
        return weight(value, "hold_rate_weight")

    @field_validator("loss_width", mode="before")
    @classmethod
    def _widths(cls, value: Any) -> Any:
        from sim.tasks import loss_widths

        if value is None:
            return None
        widths = loss_widths(value) if not isinstance(value, (bool, str)) else None
        if widths is None:
            raise ValueError(
                f"loss_width must be a finite number > 0 or a non-empty list of them (got {value!r})"
            )
        return widths[0] if np.ndim(value) == 0 else widths

    @model_validator(mode="after")
    def _refine_a_shaped_loss(self) -> LearningOptions:
        if self.refine_below is not None and self.loss_width is None and self.hold_rate_weight is None:
            raise ValueError(
                f"refine_below ({self.refine_below}) switches to the loss that loss_width and "
                "hold_rate_weight shape, and neither is set: set one of them, or remove refine_below"
            )
        if self.explore_above is not None and self.exploration == 0.0:
            raise ValueError(
                f"explore_above ({self.explore_above}) says when the exploration weight stops applying, and "
                "exploration is 0: set exploration (e.g. -1.0, optimism), or remove explore_above"
            )
        if self.kinematic_mean and self.angle_rate_mean:
            raise ValueError(
                f"kinematic_mean gives every attitude angle its prior mean, and angle_rate_mean "
                f"{list(self.angle_rate_mean)} gives some of them another: set one of the two"
            )
        return self

    def task_with_loss(self, task: Any) -> Any:
        """``task`` (a ``sim.tasks.Task``) with the loss the learner optimises: :attr:`loss_width` as its
        loss width and, for an angle task, :attr:`hold_rate_weight` on the body rates towards 0 (every
        rate, or those a mapping names; a rate the task already targets keeps its own target and weight).
        ``task`` itself when neither is set."""
        import dataclasses

        from sim.sensors import BODY_RATES

        if self.loss_width is not None:
            task = dataclasses.replace(task, width=self.loss_width)
        if self.hold_rate_weight is not None and task.kind == "angle":
            weights = (dict(self.hold_rate_weight) if isinstance(self.hold_rate_weight, Mapping)
                       else dict.fromkeys(BODY_RATES, float(self.hold_rate_weight)))
            extra = {r: w for r, w in weights.items() if r not in task.target}
            task = dataclasses.replace(
                task, target={**task.target, **dict.fromkeys(extra, 0.0)},
                weights={**task.weights, **extra})
        return task

    @field_validator("disturbance_std")
    @classmethod
    def _disturbance_entries(cls, value: dict[str, float]) -> dict[str, float]:
        from transfer.pilco import check_disturbance_std

        _check_state_names(list(value), "disturbance_std keys must be")
        return check_disturbance_std(value)

    @field_validator("gp")
    @classmethod
    def _known_gp_options(cls, value: dict[str, Any]) -> dict[str, Any]:
        valid = gp_option_names()
        unknown = [k for k in value if k not in valid]
        if unknown:
            raise ValueError(f"unknown GP option(s) {unknown}; valid: {', '.join(sorted(valid))}")
        if "ignored_states" in value:
            _check_state_names(value["ignored_states"], "ignored_states must be")
        if "linear_outputs" in value:  # indices into one state layout: the study names what it means
            raise ValueError("linear_outputs is set by learning.exact_phases: true (the flippers' PLC phases "
                             "predicted exactly), not by hand")
        if "linear_mean" in value or "product_mean" in value:
            raise ValueError("linear_mean and product_mean are set by learning.angle_rate_mean or "
                             "learning.kinematic_mean (angles whose prior mean follows the body rates), "
                             "not by hand")
        _check_gp_values(value)
        return value

    def learner_options(self) -> dict[str, Any]:
        """The ``transfer.pilco.LearnerConfig`` fields these options set (all but horizon, n_bootstrap)."""
        return {
            "policy": self.policy.kind,
            "n_basis": self.policy.n_basis,
            "policy_target_scale": self.policy.target_scale,
            "policy_ignored_states": tuple(self.policy.ignored_states),
            "policy_bias_scale": self.policy.bias_scale,
            "policy_centres": self.policy.centres,
            "max_iterations": self.optimiser.max_iterations,
            "max_evaluations": self.optimiser.max_evaluations,
            "restarts": self.optimiser.restarts,
            "restart_level": self.optimiser.restart_level,
            "refined_restarts": self.optimiser.refined_restarts,
            "screen_starts": self.optimiser.screen_starts,
            "max_seconds": self.optimiser.max_seconds,
            "gp_options": dict(self.gp),
            "init_var_floor": self.init_var_floor,
            "disturbance_std": dict(self.disturbance_std),
            "held_out_process_noise": self.held_out_process_noise,
            "recalibrate": self.recalibrate,
            "exploration": self.exploration,
            "explore_above": self.explore_above,
            "refine_below": self.refine_below,
        }

    @field_validator("process_noise", mode="before")
    @classmethod
    def _process_noise_names(cls, value: Any) -> Any:
        if not (isinstance(value, bool) or value == "encoders"):
            _check_state_names(value, "process_noise is 'encoders', true, false or")
        return value

    def held_entries(self, active_flippers: Sequence[str]) -> dict[str, float]:
        """:attr:`held_commands` as command entries of a swimmer driving ``active_flippers``
        (``"<flipper>.<field>"`` -> value), a field's value repeated for every flipper.

        Raises:
            ValueError: an unknown field, flipper or entry, a value outside its bounds, an entry given twice
                (as a field and as itself), every entry held, or the phase held while the frequency is
                commanded with ``command_phases`` on (the phase feature needs both).
        """
        from sim.errors import CommandError
        from sim.plc import PLC_FIELDS, plc_command_space

        space = plc_command_space(active_flippers)
        out: dict[str, float] = {}
        for key, value in self.held_commands.items():
            names = [f"{f}.{key}" for f in active_flippers] if key in PLC_FIELDS else [key]
            if names == [key] and key not in space.names:
                raise ValueError(
                    f"held_commands: {key!r} is neither a PLC field ({', '.join(PLC_FIELDS)}) nor a command "
                    f"entry of the active flippers ({', '.join(space.names)})"
                )
            for n in names:
                if n in out:
                    raise ValueError(f"held_commands: {n} is held twice (as a field and as an entry)")
                out[n] = float(value)
        try:
            space.without(list(out))
            space.held_values(out)
        except CommandError as exc:
            raise ValueError(f"held_commands: {exc}") from None
        if self.command_phases:
            lone = [n for n in out if n.endswith(".phase") and n.replace(".phase", ".frequency") not in out]
            if lone:
                raise ValueError(
                    f"held_commands: {lone[0]} is held while its frequency is commanded, and the command "
                    "phase feature (command_phases: true) needs both: hold the frequency too, or set "
                    "command_phases: false"
                )
        return {n: out[n] for n in space.names if n in out}

    def process_noise_entries(self, active_flippers: Sequence[str]) -> bool | tuple[str, ...]:
        """``LearnerConfig.process_noise`` for a swimmer driving ``active_flippers`` ('encoders' resolved)."""
        if self.process_noise == "encoders":
            return tuple(encoder_name(f) for f in active_flippers)
        return self.process_noise


class SourceOptions(BaseModel):
    """The source simulator (the robot of simulated learning runs)."""

    model_config = _FORBID

    hydro: dict[str, float] = Field(
        default_factory=dict,
        description="HydroParams overrides of the source simulator (name: value), or the path of a "
        "calibrated.yaml (swimgait calibrate's output; relative to the working directory) whose values are "
        "read in (the study's hash covers the values, not the path)",
    )
    kwargs: dict[str, Any] = Field(default_factory=dict, description="extra make_source_robot arguments")

    @field_validator("hydro", mode="before")
    @classmethod
    def _calibrated_file(cls, value: Any) -> Any:
        if isinstance(value, str):
            from transfer.calibration import read_calibrated

            try:
                return read_calibrated(value)
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return value

    @field_validator("hydro")
    @classmethod
    def _hydro_names(cls, value: dict[str, float]) -> dict[str, float]:
        return _check_hydro_names(value)

    @field_validator("kwargs")
    @classmethod
    def _robot_arguments(cls, value: dict[str, Any]) -> dict[str, Any]:
        return _check_robot_arguments(value, target=False)


class RemoteOptions(BaseModel):
    """A target robot behind a ``swimgait robot-server`` (``sim.remote``). Only the fact that the target is
    remote is part of the study's identity: a new address or token does not change its results."""

    model_config = _FORBID

    address: str = Field(description="HOST:PORT of the robot server")
    token_file: str = Field(
        "~/.config/swimgait/robot.token", description="file holding the server's shared token (mode 0600)"
    )
    tls_ca: str | None = Field(
        None, description="PEM file of the CA that signed the server's certificate (required off loopback)"
    )
    tls_server_name: str | None = Field(
        None, description="the name in the server's certificate, if not the host"
    )
    call_timeout: float = Field(
        30.0, gt=0, le=3600, description="seconds one step may take before it is retried"
    )
    step_retries: int = Field(3, ge=0, le=100, description="retries of a step while the link is down")
    unit_retries: int = Field(
        3, ge=0, le=100,
        description="times a unit whose episode broke (link down, server abandoned it) runs again from its "
        "last checkpoint; the broken episode is discarded",
    )
    retry_wait: float = Field(5.0, ge=0, le=3600, description="seconds before such a unit runs again")

    @field_validator("address")
    @classmethod
    def _address_form(cls, value: str) -> str:
        from sim.remote._common import split_address

        try:
            split_address(value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return value


class TargetOptions(BaseModel):
    """The target robot: a named target profile with overrides, a robot given by import path, or a robot
    behind a robot server (``remote``)."""

    model_config = _FORBID

    profile: str | None = Field(
        None, description="named target profile (omitted: sim.robots.DEFAULT_TARGET_PROFILE)"
    )
    hydro: dict[str, float] = Field(default_factory=dict, description="HydroParams overrides of the profile")
    overrides: dict[str, Any] = Field(default_factory=dict, description="extra make_target_robot arguments")
    import_: str | None = Field(
        None,
        alias="import",
        description="'module:factory' returning a Robot (a real robot's hook); excludes profile/hydro",
    )
    kwargs: dict[str, Any] = Field(default_factory=dict, description="arguments of the import factory")
    remote: RemoteOptions | None = Field(
        None, description="a robot served by `swimgait robot-server` (excludes profile, hydro, import)"
    )
    single_robot: bool | None = Field(
        None,
        description="one physical target: its episodes queue for it while learning runs in parallel "
        "(None: true for an imported robot, false for a simulated profile)",
    )
    pace: float = Field(
        0.0, ge=0, description="single-robot mode: wall seconds per robot second (1 = real time, 0 = no wait)"
    )

    @model_validator(mode="before")
    @classmethod
    def _default_profile(cls, value: Any) -> Any:
        if (
            isinstance(value, dict)
            and value.get("import") is None
            and value.get("profile") is None
            and value.get("remote") is None
        ):
            value = {**value, "profile": DEFAULT_TARGET_PROFILE}
        return value

    @field_validator("profile")
    @classmethod
    def _known_profile(cls, value: str | None) -> str | None:
        if value is not None and value not in TARGET_PROFILES:
            valid = ", ".join(TARGET_PROFILES)
            raise ValueError(f"unknown target profile {value!r}; valid profiles: {valid}")
        return value

    @field_validator("hydro")
    @classmethod
    def _hydro_names(cls, value: dict[str, float]) -> dict[str, float]:
        return _check_hydro_names(value)

    @field_validator("overrides")
    @classmethod
    def _robot_arguments(cls, value: dict[str, Any]) -> dict[str, Any]:
        return _check_robot_arguments(value, target=True)

    @field_validator("import_")
    @classmethod
    def _import_form(cls, value: str | None) -> str | None:
        if value is not None and (value.count(":") != 1 or not all(value.split(":"))):
            raise ValueError(f"import must be 'package.module:factory' (got {value!r})")
        return value

    @model_validator(mode="after")
    def _exclusive(self) -> TargetOptions:
        if self.import_ is not None and (self.profile is not None or self.hydro or self.overrides):
            raise ValueError("give either import (a robot factory) or profile/hydro/overrides, not both")
        if self.import_ is None and self.kwargs:
            raise ValueError("kwargs are arguments of an import factory; use overrides with a profile")
        if self.remote is not None and (
            self.import_ is not None or self.profile is not None or self.hydro or self.overrides
        ):
            raise ValueError("give either remote (a robot server) or profile / hydro / overrides / import")
        if self.remote is not None and self.single_robot:
            raise ValueError("a remote robot's server queues its episodes itself; leave single_robot unset")
        return self

    @property
    def is_single_robot(self) -> bool:
        """Whether target episodes go through the engine's one-robot queue (a remote robot's server has its
        own queue, shared by every learner of the server)."""
        if self.remote is not None:
            return False
        return self.single_robot if self.single_robot is not None else self.import_ is not None


class ExecutorOptions(BaseModel):
    """Where work units run. Not part of the study's identity: changing it never changes results."""

    model_config = _FORBID

    kind: Literal["process", "ray", "serial"] = Field(
        "process", description="local process pool, Ray (local or --address), or in-process serial"
    )
    workers: int = Field(2, gt=0, le=4096, description="work units run at once")
    address: str | None = Field(None, description="Ray cluster address (None: start a local Ray)")
    threads_per_worker: int = Field(1, gt=0, le=1024, description="torch threads inside each worker")


class Study(BaseModel):
    """A resolved transfer study (the parsed, validated study YAML).

    Args:
        name: the study's name.
        description: free text.
        tasks: task numbers (names in YAML are resolved to numbers).
        setups: transfer setups; default the paper's six.
        seeds: seeds (``3`` in YAML means ``[0, 1, 2]``).
        robot: options shared by source and target robots.
        learning: PILCO options.
        task_learning: per task number, learning options written over ``learning``'s for that task's units
            (:meth:`learning_for`).
        source: the source simulator.
        target: the target robot.
        executor: how the work runs (not part of the study hash).
        output: results directory (not part of the study hash).
    """

    model_config = _FORBID

    name: str = Field("study", description="name of the study")
    description: str = Field("", description="free text")
    tasks: tuple[int, ...] = Field((1, 3, 4, 6), description="task numbers or names (paper Sec. IV-A)")
    setups: tuple[Setup, ...] = Field(
        tuple(Setup(experience=e, policy=p) for e, p in PAPER_SETUPS),
        description="transfer setups; 'paper' or omitted: the paper's six",
    )
    seeds: tuple[int, ...] = Field((0, 1, 2), description="seeds, or a count n meaning 0..n-1")
    robot: RobotOptions = Field(default_factory=RobotOptions)
    learning: LearningOptions = Field(default_factory=LearningOptions)
    source: SourceOptions = Field(default_factory=SourceOptions)
    target: TargetOptions = Field(default_factory=TargetOptions)
    executor: ExecutorOptions = Field(default_factory=ExecutorOptions)
    output: Path = Field(Path("results/study"), description="results directory")
    calibration: CalibrationConfig | None = Field(
        None,
        description="how the calibrated simulator of the SIM-CAL-* / GP-SIM-CAL-PRIOR setups is fitted to "
        "each (task, seed)'s REAL-RAND episodes: a calibration config (transfer.calibration), inline or "
        "`config: FILE` (a calibration YAML, relative to the working directory, read in: the hash covers "
        "its values, not the path) with inline entries overriding the file's. Its source is the study's "
        "source and its robot the study's robot; search.seed is combined with the study seed and task",
    )

    task_learning: dict[int, Any] = Field(
        default_factory=dict,
        description="learning options of one task's units, written over `learning`'s for that task (mappings "
        "merged key by key), e.g. `{4: {bootstrap_commands: grouped_binary}}`; keys are task numbers or "
        "names. The episode and iteration counts (" + ", ".join(TASK_WIDE_LEARNING) + ") stay the "
        "study's: every task's runs have the same iterations. An entry for a task the study does not list "
        "changes nothing (nor the hash); {}: every task learns with `learning`",
    )

    @field_validator("tasks", mode="before")
    @classmethod
    def _resolve_tasks(cls, value: Any) -> Any:
        if isinstance(value, (int, str)):
            value = [value]
        if not isinstance(value, Sequence) or not value:
            raise ValueError("tasks must be a non-empty list of task numbers or names")
        out = [_task_number(item) for item in value]
        if len(set(out)) != len(out):
            raise ValueError(f"tasks repeat: {out}")
        return out

    @field_validator("task_learning", mode="before")
    @classmethod
    def _resolve_task_keys(cls, value: Any) -> Any:
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise ValueError("task_learning maps a task (number or name) to learning options, e.g. "
                             f"{{4: {{bootstrap_commands: grouped_binary}}}} (got {value!r})")
        out: dict[int, Any] = {}
        for key, options in value.items():
            number = _task_number(int(key) if isinstance(key, str) and key.isdigit() else key)
            if number in out:
                raise ValueError(f"task {number} is given twice")
            out[number] = options
        return out

    @field_validator("setups", mode="before")
    @classmethod
    def _paper_setups(cls, value: Any) -> Any:
        if value is None or value == "paper":
            return [{"experience": e, "policy": p} for e, p in PAPER_SETUPS]
        if isinstance(value, (str, int)):
            return [value]
        return value

    @field_validator("setups")
    @classmethod
    def _distinct_setups(cls, value: tuple[Setup, ...]) -> tuple[Setup, ...]:
        if not value:
            raise ValueError("setups must list at least one setup")
        names = [s.name for s in value]
        if len(set(names)) != len(names):
            raise ValueError(f"setups repeat: {names}")
        return value

    @field_validator("seeds", mode="before")
    @classmethod
    def _seed_count(cls, value: Any) -> Any:
        if isinstance(value, bool):
            raise ValueError("seeds is a count or a list of non-negative integers")
        if isinstance(value, int):
            if value <= 0:
                raise ValueError(f"seed count must be positive (got {value})")
            if value > MAX_SEEDS:
                raise ValueError(f"seed count must be at most {MAX_SEEDS} (got {value})")
            return list(range(value))
        if isinstance(value, Sequence) and not isinstance(value, str) and len(value) > MAX_SEEDS:
            raise ValueError(f"at most {MAX_SEEDS} seeds (got {len(value)})")
        return value

    @field_validator("output", mode="before")
    @classmethod
    def _output_named(cls, value: Any) -> Any:
        if isinstance(value, str) and not value.strip():
            raise ValueError("output must name a results directory (got an empty path)")
        return value

    @field_validator("calibration", mode="before")
    @classmethod
    def _calibration_file(cls, value: Any) -> Any:
        if isinstance(value, str):
            value = {"config": value}
        if not isinstance(value, dict) or "config" not in value:
            return value
        from transfer.calibration import load_calibration_config

        rest = {k: v for k, v in value.items() if k != "config"}
        path = value["config"]
        if not isinstance(path, str) or not path.strip():
            raise ValueError(f"config: the path of a calibration YAML (got {path!r})")
        try:
            base = load_calibration_config(path).model_dump(mode="json")
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return _deep_merge(base, rest)

    @field_validator("seeds")
    @classmethod
    def _valid_seeds(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if not value:
            raise ValueError("seeds must list at least one seed")
        if any(s < 0 for s in value):
            raise ValueError(f"seeds must be non-negative (got {list(value)})")
        if len(set(value)) != len(value):
            raise ValueError(f"seeds repeat: {list(value)}")
        return value

    @model_validator(mode="after")
    def _cross_checks(self) -> Study:
        for problem in transfer_problems(self):
            raise ValueError(problem)
        for task in self.task_learning:
            self.learning_for(task)  # raises on options that are not learning's
        for task in self.tasks:
            try:
                self.learning_for(task).held_entries(self.robot.active_flippers)
            except ValueError as exc:
                where = f"task_learning.{task}" if task in self.task_learning else "learning"
                raise ValueError(f"{where}.{exc}") from None
        return self

    def learning_for(self, task: int) -> LearningOptions:
        """The learning options of ``task``'s units: ``learning`` with ``task_learning[task]`` written over
        it (mappings merged key by key); ``learning`` itself for a task without an entry.

        Raises:
            ValueError: the entry is not a mapping of learning options, sets a study-wide count, or gives a
                value ``learning`` refuses; the message starts with the field (``task_learning.4.x: ...``).
        """
        options = self.task_learning.get(int(task))
        if options is None:
            return self.learning
        where = f"task_learning.{int(task)}"
        if not isinstance(options, Mapping):
            raise ValueError(f"{where}: learning options, a mapping of learning's fields, e.g. "
                             f"{{bootstrap_commands: grouped_binary}} (got {options!r})")
        fixed = [k for k in options if k in TASK_WIDE_LEARNING]
        if fixed:
            raise ValueError(
                f"{where}.{fixed[0]}: the episode and iteration counts ({', '.join(TASK_WIDE_LEARNING)}) "
                "are the study's, the same for every task (the pass rates and the table compare tasks at the "
                "same iteration); set it in learning"
            )
        merged = _deep_merge(self.learning.model_dump(mode="json", by_alias=True), options)
        try:
            return LearningOptions.model_validate(merged)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = _strip_loc(tuple(err["loc"]))
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                model = _model_at(loc, LearningOptions)
                valid = ", ".join(_field_names(model)) if model else "?"
                msg = f"unknown field {loc[-1]!r}; valid fields here: {valid}"
            elif "input" in err and not isinstance(err["input"], (dict, list)) and "(got " not in msg:
                msg = f"{msg} (got {err['input']!r})"
            dotted = where + ("." + _format_loc(loc) if loc else "")
            raise ValueError(f"{dotted}: {msg}") from None

    # ------------------------------------------------------------------ identity

    def identity(self) -> dict[str, Any]:
        """Everything that determines the study's numbers: all but name, description, executor, output
        and the single-robot scheduling (``target.single_robot``, ``target.pace``)."""
        data = self.model_dump(mode="json", by_alias=True)
        for key in ("name", "description", "executor", "output"):
            data.pop(key)
        # how target episodes are scheduled does not change them
        data["target"].pop("single_robot")
        data["target"].pop("pace")
        # where a remote robot is reached, and how patiently, does not change its episodes
        remote = data["target"].pop("remote", None)
        if remote is not None:
            data["target"]["remote"] = True
        # options added later count only when set, so studies that leave them alone keep their hashes
        data["learning"] = learning_identity(self.learning)
        # a task's own options count for the tasks the study runs, where they change something
        task_learning = {str(t): learning_identity(self.learning_for(t)) for t in self.tasks
                         if t in self.task_learning}
        data.pop("task_learning")
        task_learning = {t: v for t, v in task_learning.items() if v != data["learning"]}
        if task_learning:
            data["task_learning"] = task_learning
        for setup in data["setups"]:  # the prior mean came later: a setup without one keeps its hash
            if setup.get("prior") is None:
                setup.pop("prior", None)
        # the calibration counts only when some setup uses the calibrated simulator, and then only what
        # decides its result (CalibrationConfig.identity: not its description, not where trials run)
        calibration = data.pop("calibration", None)
        if calibration is not None and self.calibration is not None and self.uses_calibration:
            data["calibration"] = self.calibration.identity()
        return data

    def hash(self) -> str:
        """SHA-256 (hex, 16 characters) of :meth:`identity`: equal hashes mean the same results."""
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_yaml(self) -> str:
        """The resolved study as YAML (every default written out); loads back to an equal study."""
        data = self.model_dump(mode="json", by_alias=True)
        data["setups"] = [s.name for s in self.setups]
        if data.get("calibration") is None:
            data.pop("calibration", None)
        return yaml.safe_dump(data, sort_keys=False)

    def with_overrides(self, overrides: Mapping[str, Any]) -> Study:
        """A copy with dotted-path overrides applied (``{"executor.workers": 4}``), validated again."""
        data = self.model_dump(mode="json", by_alias=True)
        _apply_overrides(data, overrides)
        return _validate(data, source="<overrides>", marks={}, override_keys=set(overrides))

    def episode_length(self, task: int | None = None) -> int | None:
        """Control periods per episode of ``task``: the study's ``robot.episode_length``, or with ``'task'``
        the task's own (``None`` for ``task=None`` then)."""
        length = self.robot.episode_length
        if length != "task":
            return int(length)
        return None if task is None else get_task(task).episode_length

    @property
    def sim_runs_needed(self) -> frozenset[str]:
        """Shared inputs any setup needs (see :attr:`Setup.needs`)."""
        out: set[str] = set()
        for s in self.setups:
            out |= s.needs
        return frozenset(out)

    @property
    def uses_calibration(self) -> bool:
        """Whether some setup uses the calibrated simulator (see :data:`CALIBRATED_NAMES`)."""
        return any(s.calibrated for s in self.setups)

    def calibration_config(self, task: int, seed: int) -> CalibrationConfig:
        """The calibration config of the (task, seed)'s calibration unit: the study's ``calibration`` with
        the study's source and robot, and a search seed drawn from (its ``search.seed``, study seed, task).

        Raises:
            ConfigError: the study has no ``calibration``.
        """
        if self.calibration is None:
            raise ConfigError("the study has no calibration section")
        cal = self.calibration
        search_seed = int(
            np.random.SeedSequence([cal.search.seed, int(seed), int(task), 0xCA1]).generate_state(1)[0]
        )
        return cal.model_copy(
            update={
                "source": cal.source.model_copy(update={"hydro": dict(self.source.hydro)}),
                "robot": cal.robot.model_copy(
                    update={
                        "active_flippers": tuple(self.robot.active_flippers),
                        "control_period": float(self.robot.command_period),
                    }
                ),
                "search": cal.search.model_copy(update={"seed": search_seed}),
            }
        )


def learning_identity(learning: LearningOptions) -> dict[str, Any]:
    """What of ``learning`` decides results: its fields as JSON, without each option added after results
    were first committed while it has its default (so studies that leave those alone keep their hashes)."""
    data = learning.model_dump(mode="json", by_alias=True)
    for section, later in (
        (data, _LATER_LEARNING_OPTIONS),
        (data["optimiser"], _LATER_OPTIMISER_OPTIONS),
        (data["policy"], _LATER_POLICY_OPTIONS),
    ):
        for key, default in later.items():
            if key in section and section[key] == default:
                section.pop(key)
    return data


def _task_number(item: Any) -> int:
    """A task's number from its number or name (``ValueError`` listing the valid tasks)."""
    if isinstance(item, bool) or not isinstance(item, (int, str)):
        raise ValueError(f"a task is a number or a name (got {item!r})")
    try:
        task = get_task(item)
    except (KeyError, ValueError, LookupError) as exc:
        valid = ", ".join(f"{t.number} ({t.name})" for t in TASKS)
        raise ValueError(f"unknown task {item!r}; valid tasks: {valid}") from exc
    return int(task.number)


def _deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``top``'s entries written over it, mappings merged key by key."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def source_spaces(study: Study) -> tuple[StateSpace, CommandSpace]:
    """The state and command spaces of the study's source simulator (calibrated or not), from its options
    alone (no model is built)."""
    from sim.robots import robot_spaces

    return robot_spaces(_layout_options(study, dict(study.source.kwargs)))


def target_spaces(study: Study) -> tuple[StateSpace, CommandSpace] | None:
    """The state and command spaces of the study's target when it is a named profile (``None`` for an
    imported or remote robot: known only once it runs)."""
    from sim.robots import robot_spaces

    if study.target.import_ is not None or study.target.remote is not None:
        return None
    return robot_spaces(_layout_options(study, dict(study.target.overrides)))


def _layout_options(study: Study, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "active_flippers": tuple(study.robot.active_flippers),
        "control_period": study.robot.command_period,
        **extra,
    }


def layout_difference(
    source: tuple[StateSpace, CommandSpace], target: tuple[StateSpace, CommandSpace]
) -> str | None:
    """How two robots' state and command layouts differ (``None``: they agree): names, angle entries and
    command names."""
    (ss, sc), (ts, tc) = source, target
    out = []
    if ss.names != ts.names or tuple(ss.angle_indices) != tuple(ts.angle_indices):
        out.append(f"states {list(ss.names)} (angles {list(ss.angle_indices)}) against the target's "
                   f"{list(ts.names)} (angles {list(ts.angle_indices)})")
    if sc.names != tc.names:
        out.append(f"commands {list(sc.names)} against the target's {list(tc.names)}")
    return "; ".join(out) or None


def transfer_problems(study: Study) -> list[str]:
    """What makes a study's transfer setups impossible, each message starting with the field it is about:
    calibrated setups without ``calibration``, a calibration whose source or robot is not the study's or
    that holds out every REAL-RAND episode, and a simulator whose state or command layout differs from the
    target's where a setup moves experience, a policy or a prior mean across."""
    out = []
    calibrated = [s.name for s in study.setups if s.calibrated]
    cal = study.calibration
    if calibrated and cal is None:
        out.append(
            f"calibration: setups {calibrated} use the calibrated simulator, which is fitted in the loop to "
            "each (task, seed)'s REAL-RAND episodes; say how: `calibration: {config: calibrations/six.yaml}` "
            "(or the calibration config inline)"
        )
    if cal is not None and calibrated:
        if cal.source.hydro and dict(cal.source.hydro) != dict(study.source.hydro):
            out.append(
                f"calibration.source.hydro: {dict(cal.source.hydro)} is not the study's source.hydro "
                f"{dict(study.source.hydro)}; the calibration in the loop starts from the study's source "
                "simulator: leave calibration.source out"
            )
        flippers = cal.robot.active_flippers
        if flippers is not None and tuple(flippers) != tuple(study.robot.active_flippers):
            out.append(
                f"calibration.robot.active_flippers: {list(flippers)} are not the study's robot."
                f"active_flippers {list(study.robot.active_flippers)}; leave calibration.robot out"
            )
        period = cal.robot.control_period
        if period is not None and float(period) != float(study.robot.command_period):
            out.append(
                f"calibration.robot.control_period: {period} s is not the study's robot.command_period "
                f"{study.robot.command_period} s; leave calibration.robot out"
            )
        if cal.held_out >= study.learning.bootstrap_episodes:
            out.append(
                f"calibration.held_out: {cal.held_out} of the {study.learning.bootstrap_episodes} REAL-RAND "
                "episodes (learning.bootstrap_episodes) leaves none to fit; give held_out < "
                f"{study.learning.bootstrap_episodes}"
            )
    crossing = [(i, s) for i, s in enumerate(study.setups) if s.uses_simulator]
    target = target_spaces(study) if crossing else None
    if target is not None:
        diff = layout_difference(source_spaces(study), target)
        if diff is not None:
            i, first = crossing[0]
            names = [s.name for _, s in crossing]
            out.append(
                f"setups[{i}]: {first.name} (and every setup in {names}) moves simulator experience, a "
                f"policy or a prior mean to the target, but the source simulator has {diff}. Give "
                "source.kwargs and target.overrides the same encoders_in_state / phases_in_state / "
                "velocity_in_state, or use REAL-RAND/RAND only"
            )
    return out


# ---------------------------------------------------------------------- helpers for validators


def _check_state_names(value: Any, what: str) -> None:
    """Raise unless ``value`` is a list of names a swimmer's learner state can have (the body state, then
    any flipper's encoder and PLC oscillator phase); ``what`` starts the message."""
    flippers = get_args(Flipper)
    states = (BODY_STATE.names + tuple(encoder_name(f) for f in flippers)
              + tuple(phase_name(f) for f in flippers))
    if not isinstance(value, list) or not all(isinstance(n, str) and n in states for n in value):
        raise ValueError(f"{what} a list of swimmer state names (got {value!r}); valid: {', '.join(states)}")


def _check_hydro_names(value: dict[str, float]) -> dict[str, float]:
    names = hydro_param_names()
    unknown = [k for k in value if k not in names]
    if unknown:
        raise ValueError(f"unknown HydroParams field(s) {unknown}; valid: {', '.join(names)}")
    try:
        HydroParams().replace(**value)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    return value


_STUDY_SET_ROBOT_ARGUMENTS = (
    "active_flippers", "control_period", "hydro_overrides", "source_overrides", "config"
)
"""make_*_robot arguments a study sets itself (``robot`` section, ``source.hydro``, ``target.hydro``)."""


def _check_robot_arguments(value: dict[str, Any], *, target: bool) -> dict[str, Any]:
    from sim.robots import check_robot_options

    try:
        check_robot_options(value, target=target, fixed=_STUDY_SET_ROBOT_ARGUMENTS)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    return value


def hydro_param_names() -> list[str]:
    """Field names of ``sim.hydro.HydroParams``."""
    return [f.name for f in dataclass_fields(HydroParams)]


def _check_gp_values(options: dict[str, Any]) -> None:
    """Raise unless ``GPDynamicsModel`` accepts ``options``' values (tried on the swimmer's full state with
    all six flippers, so that any ``ignored_states`` a study may name exists)."""
    from sim.sensors import swimmer_state_space

    space = swimmer_state_space(get_args(Flipper))
    try:
        GPDynamicsModel(space, 4 * len(get_args(Flipper)), **options)
    except (ConfigError, TypeError, ValueError) as exc:
        raise ValueError(f"GP options {options}: {exc}") from None


def gp_option_names() -> set[str]:
    """Keyword arguments of ``dynamics_models.GPDynamicsModel`` that a study may set."""
    params = inspect.signature(GPDynamicsModel.__init__).parameters.values()
    names = {p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    return names - {"self", "state_space", "command_dim", "prior_mean", "seed", "name"}


# ---------------------------------------------------------------------- YAML loading with line numbers


def _line_marks(node: yaml.Node, path: tuple[Any, ...] = (), out: dict | None = None) -> dict:
    """Map each field path (tuple of keys / indices) to the 1-based line where it is written."""
    out = {} if out is None else out
    out.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value
            out[(*path, key)] = key_node.start_mark.line + 1
            _line_marks(value_node, (*path, key), out)
            out[(*path, key)] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _line_marks(item, (*path, i), out)
    return out


_NAMED_FIELD = re.compile(r"^([a-z_]+(?:\[\d+\]|\.[a-z0-9_]+)*): ")


def _parse_loc(dotted: str) -> tuple[Any, ...]:
    """``"setups[2].policy"`` -> ``("setups", 2, "policy")`` (the inverse of :func:`_format_loc`)."""
    out: list[Any] = []
    for name, index in re.findall(r"([a-z0-9_]+)|\[(\d+)\]", dotted):
        out.append(int(index) if index else name)
    return tuple(out)


def _format_loc(loc: Sequence[Any]) -> str:
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + str(part)
    return text or "(top level)"


def _model_at(loc: Sequence[Any], root: type[BaseModel] | None = None) -> type[BaseModel] | None:
    """The pydantic model that owns the field at ``loc`` below ``root`` (default :class:`Study`), for
    listing valid field names."""
    model: type[BaseModel] = Study if root is None else root
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        fld = model.model_fields.get(part)
        if fld is None:
            fld = next((f for f in model.model_fields.values() if f.alias == part), None)
        if fld is None:
            return None
        ann = fld.annotation
        inner = [a for a in (get_args(ann) or (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)]
        if not inner:
            # tuple[Setup, ...] and similar
            for arg in get_args(ann):
                if isinstance(arg, type) and issubclass(arg, BaseModel):
                    inner = [arg]
        if not inner:
            return None
        model = inner[0]
    return model


def _field_names(model: type[BaseModel]) -> list[str]:
    return [f.alias or name for name, f in model.model_fields.items()]


def _strip_loc(loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """Drop pydantic's internal loc parts (validator names like ``function-before[...]``)."""
    return tuple(p for p in loc if not (isinstance(p, str) and ("[" in p and "]" in p)))


def _validation_message(
    exc: ValidationError, source: str, marks: Mapping[tuple, int], override_keys: set[str]
) -> str:
    lines = []
    for err in exc.errors():
        loc = _strip_loc(tuple(err["loc"]))
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        named = _NAMED_FIELD.match(msg) if not loc else None
        if named:  # a study-wide check names the field it is about: point there
            loc = _parse_loc(named.group(1))
            msg = msg[named.end() :]
        dotted = _format_loc(loc)
        if err["type"] == "extra_forbidden":
            model = _model_at(loc)
            valid = ", ".join(_field_names(model)) if model else "?"
            msg = f"unknown field {loc[-1]!r}; valid fields here: {valid}"
        elif "input" in err and err["type"] not in ("missing",):
            shown = err["input"]
            if not isinstance(shown, (dict, list)) and "(got " not in msg:
                msg = f"{msg} (got {shown!r})"
        where = source
        cut = loc
        while cut and cut not in marks:
            cut = cut[:-1]
        if cut in marks:
            where = f"{source}:{marks[cut]}"
        if any(
            dotted == k or dotted.startswith((k + ".", k + "[")) or k.startswith(dotted + ".")
            for k in override_keys
        ):
            where = "command line --set"
        lines.append(f"{where}: {dotted}: {msg}")
    return "invalid study:\n  " + "\n  ".join(lines)


def _validate(
    data: Any, *, source: str, marks: Mapping[tuple, int], override_keys: set[str] | None = None
) -> Study:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a study is a YAML mapping of fields (got {type(data).__name__})")
    try:
        return Study.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_validation_message(exc, source, marks, override_keys or set())) from None


def _apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any]) -> None:
    for dotted, value in overrides.items():
        keys = dotted.split(".")
        node = data
        for key in keys[:-1]:
            child = node.get(key)
            if child is None:
                child = node[key] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"command line (--set {dotted}): {key!r} is not a section")
            node = child
        node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse one ``key.path=value`` flag; the value is read as YAML (``3``, ``[1, 4]``, ``ray``)."""
    if "=" not in text:
        raise ConfigError(
            f"--set expects key.path=value (got {text!r}), e.g. --set learning.target_iterations=3"
        )
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set expects key.path=value (got {text!r})")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"command line (--set {key}): value {raw!r} is not valid YAML: {exc}") from None
    return key, value


MAX_YAML_NODES = 100_000
"""The most YAML nodes a study file may expand to, counting every use of an alias (a study is a few
hundred; a "billion laughs" file of nested aliases is refused instead of expanded)."""


def load_study(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Study:
    """Load and validate a study YAML.

    Args:
        path: the study file.
        overrides: dotted-path values that win over the file (``{"learning.target_iterations": 3}``),
            what the command line's flags produce.

    Returns:
        The validated :class:`Study`.

    Raises:
        ConfigError: unreadable or broken YAML, or an invalid field; the message names the file, the
            line, the field and the valid values.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read study file ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(
            f"{path}:{line}: the study file is not UTF-8 text (byte {raw[exc.start]:#04x} at offset "
            f"{exc.start}); save it as UTF-8"
        ) from None
    try:
        empty = yaml.compose(text) is None
    except yaml.YAMLError:
        empty = False  # study_from_yaml reports where it breaks
    except RecursionError:
        raise ConfigError(f"{path}: the YAML nests too deeply to be a study") from None
    if empty:
        raise ConfigError(
            f"{path}: the study file is empty; write the fields you mean (at least tasks, seeds and output). "
            "`swimgait validate` on a one-line study prints every default, and studies/ has examples"
        )
    return study_from_yaml(text, source=str(path), overrides=overrides)


def _check_nodes(root: yaml.Node, source: str) -> None:
    """Refuse duplicate keys and files that expand past :data:`MAX_YAML_NODES` (aliases counted at every
    use); linear in the file's size (each node is visited once)."""
    sizes: dict[int, int] = {}
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        if id(node) in sizes:
            continue
        children: list[yaml.Node] = []
        if isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        elif isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        if not done:
            stack.append((node, True))
            stack.extend((c, False) for c in children if id(c) not in sizes)
            continue
        total = 1 + sum(sizes[id(c)] for c in children)
        if total > MAX_YAML_NODES:
            raise ConfigError(
                f"{source}:{node.start_mark.line + 1}: the study expands to more than {MAX_YAML_NODES} YAML "
                "values (nested aliases?); a study file is a few hundred"
            )
        sizes[id(node)] = total
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
                if key is None:
                    continue
                if key in seen:
                    raise ConfigError(
                        f"{source}:{key_node.start_mark.line + 1}: duplicate key {key!r} (first on line "
                        f"{seen[key]}); each field may be given once"
                    )
                seen[key] = key_node.start_mark.line + 1


def _check_output_from_file(data: Mapping[str, Any], source: str, marks: Mapping[tuple, int]) -> None:
    """A study file may only put results in a relative directory below the working directory: it is
    data someone may have sent. (``--output`` and ``run_study(output=...)`` may name any directory.)"""
    if "output" not in data:
        return
    value = data["output"]
    where = f"{source}:{marks[('output',)]}" if ("output",) in marks else source
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{where}: output: a results directory is a non-empty path (got {value!r})")
    path = Path(value)
    if path.is_absolute() or ".." in path.parts or value.startswith("~"):
        raise ConfigError(
            f"{where}: output: a study file may only name a relative directory below the working directory "
            f"(got {value!r}, which leads outside it); give another place with --output on the command line"
        )


def study_from_yaml(
    text: str,
    *,
    source: str = "<string>",
    overrides: Mapping[str, Any] | None = None,
    check_output: bool = True,
) -> Study:
    """Validate a study given as YAML text (see :func:`load_study`).

    ``check_output=False`` accepts any ``output`` (a results directory's own resolved study, whose output
    the person running chose on the command line); otherwise it must be a relative path below the working
    directory.
    """
    try:
        node = yaml.compose(text)
        if node is not None:
            _check_nodes(node, source)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        where = f"{source}:{mark.line + 1}" if mark is not None else source
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{where}: broken YAML: {problem}") from None
    except RecursionError:
        raise ConfigError(f"{source}: the YAML nests too deeply to be a study") from None
    try:
        marks = _line_marks(node) if node is not None else {}
    except RecursionError:
        raise ConfigError(f"{source}: the YAML nests too deeply to be a study") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{source}: a study is a YAML mapping of fields (got {type(data).__name__})")
    if check_output:
        _check_output_from_file(data or {}, source, marks)
    data = dict(data or {})
    if overrides:
        _apply_overrides(data, overrides)
    return _validate(data, source=source, marks=marks, override_keys=set(overrides or {}))


def study_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> Study:
    """Validate a study given as a Python mapping (see :func:`load_study`)."""
    return _validate(dict(data), source=source, marks={})
