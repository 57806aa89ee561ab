"""GP dynamics models and analytic moment matching for PILCO (see docs/CONTRACTS.md).

- :func:`moment_match`, :func:`moment_match_from_beta`, :class:`GPMomentMatcher`: exact moments of GP / RBF
  network predictions at Gaussian inputs (pilcoV0.9 ``gp0``/``gp1``/``gp2``).
- :func:`shared_rbf_moments`: the same for an RBF network whose outputs share one set of basis functions
  (the RBF policy), with one pair matrix instead of one per output pair.
- :func:`trig_moments`: exact moments of sin/cos of Gaussian angles (pilco ``gTrig``).
- :class:`GPDynamicsModel`: multi-output GP on state differences, fitted on episodes.
"""

from dynamics_models.gp import GPDynamicsModel, fitc_nlml
from dynamics_models.moment_match import (
    GPMomentMatcher,
    moment_match,
    moment_match_from_beta,
    robust_cholesky,
    validate_gaussian,
)
from dynamics_models.rbf_network import shared_rbf_moments
from dynamics_models.trig import trig_moments

__all__ = [
    "GPDynamicsModel",
    "GPMomentMatcher",
    "fitc_nlml",
    "moment_match",
    "moment_match_from_beta",
    "robust_cholesky",
    "shared_rbf_moments",
    "trig_moments",
    "validate_gaussian",
]
