"""PILCO policy search (Deisenroth & Rasmussen 2011) for the swimmer's periodic leg commands.

Public surface:

- :class:`SaturatingLoss`: the task loss and its exact expectation under a Gaussian state;
- :class:`RBFPolicy`, :class:`RBFLinearPolicy`, :class:`LinearPolicy`: squashed policies with analytic
  moments;
- :func:`squash`, :func:`squash_moments`: pilco ``gSat`` into command bounds;
- :func:`rollout`, :class:`Rollout`: the analytic T-step prediction and ``J = sum_t E[L(x_t)]``;
- :func:`optimise_policy`, :class:`OptimiseResult`: L-BFGS with restarts and budgets;
- :class:`PILCOLearner`, :class:`LearnerConfig`, :class:`IterationRecord`: the episodic learner.
"""

from transfer.pilco._learner import (
    BootstrapCommands,
    IterationRecord,
    LearnerConfig,
    PILCOLearner,
    check_disturbance_std,
)
from transfer.pilco._loss import SaturatingLoss
from transfer.pilco._optimise import OptimiseResult, optimise_policy
from transfer.pilco._policy import BasePolicy, LinearPolicy, RBFLinearPolicy, RBFPolicy
from transfer.pilco._propagate import Rollout, rollout
from transfer.pilco._squash import squash, squash_moments

__all__ = [
    "BasePolicy",
    "BootstrapCommands",
    "IterationRecord",
    "LearnerConfig",
    "LinearPolicy",
    "OptimiseResult",
    "PILCOLearner",
    "RBFLinearPolicy",
    "RBFPolicy",
    "Rollout",
    "SaturatingLoss",
    "check_disturbance_std",
    "optimise_policy",
    "rollout",
    "squash",
    "squash_moments",
]
