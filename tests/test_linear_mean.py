"""Tests of ``GPDynamicsModel(linear_mean=...)``: a linear prior mean for modelled state entries (the GP
learns the residual), with exact moments under a Gaussian input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynamics_models import GPDynamicsModel
from sim.errors import ConfigError
from tests.test_linear_outputs import (
    ADVANCE,
    PHASED,
    assert_moment_gradients,
    assert_moments_match_monte_carlo,
    assert_round_trip,
    episodes,
    gaussian,
)

DT = torch.float64
INTEGRATES = [1, [0.1, 0.0, 0.0, 0.0, 0.0]]  # the angle changes by about 0.1 x the rate (test_linear_outputs)


@pytest.fixture(scope="module")
def model() -> GPDynamicsModel:
    model = GPDynamicsModel(PHASED, 2, seed=0, linear_outputs=[ADVANCE], linear_mean=[INTEGRATES])
    return model.fit(episodes())


def test_the_gp_learns_the_residual_and_reverts_to_the_map_far_from_the_data(model):
    eps = episodes()
    x = np.concatenate([e.states[:-1] for e in eps])
    delta = np.concatenate([np.diff(e.states, axis=0) for e in eps])
    torch.testing.assert_close(model.train_targets[:, 1], torch.as_tensor(delta[:, 1] - 0.1 * x[:, 0]))
    torch.testing.assert_close(model.train_targets[:, 0], torch.as_tensor(delta[:, 0]))  # no mean: as is
    plain = GPDynamicsModel(PHASED, 2, seed=0, linear_outputs=[ADVANCE]).fit(eps)
    far = np.array([[6.0, 2.5, 0.0], [-6.0, -2.5, 1.0]])  # rates 12 training sds away
    u = np.array([[0.5, 1.0], [-0.5, 0.3]])
    mu, _ = model.predict(far, u)
    torch.testing.assert_close(mu[:, 1], torch.tensor([0.6, -0.6], dtype=DT), atol=0.02, rtol=0)
    assert float(plain.predict(far, u)[0][:, 1].abs().max()) < 0.1  # the zero mean: the rotation stops


def test_moments_match_monte_carlo_and_the_cross_covariance(model):
    mean, cov = gaussian()
    assert_moments_match_monte_carlo(model, mean, cov)
    M, S, C = model.predict_moments(mean, cov)
    # the map's own part is exact: its covariance with (x, u) is cov a
    a = torch.tensor(INTEGRATES[1], dtype=DT)
    saved = model.to_dict()
    residual_only = GPDynamicsModel.from_dict(
        {**saved, "options": {k: v for k, v in saved["options"].items() if k != "linear_mean"}})
    Mr, Sr, Cr = residual_only.predict_moments(mean, cov)
    torch.testing.assert_close(M[1], Mr[1] + a @ mean)
    torch.testing.assert_close(C[:, 1], Cr[:, 1] + cov @ a)
    torch.testing.assert_close(S[1, 1], Sr[1, 1] + a @ cov @ a + 2 * a @ Cr[:, 1])


def test_gradients_match_finite_differences(model):
    assert_moment_gradients(model)


def test_round_trip(model):
    assert assert_round_trip(model).options["linear_mean"] == [INTEGRATES]


def test_a_gp_prior_mean_carries_the_same_linear_mean_once(model):
    with pytest.raises(ConfigError, match="another linear_mean"):
        GPDynamicsModel(PHASED, 2, prior_mean=model, linear_outputs=[ADVANCE])
    residual = GPDynamicsModel(PHASED, 2, prior_mean=model, linear_outputs=[ADVANCE],
                               linear_mean=[INTEGRATES]).fit(episodes(4, seed=9))
    far, u = np.array([[6.0, 2.5, 0.0]]), np.array([[0.5, 1.0]])
    assert abs(float(residual.predict(far, u)[0][0, 1]) - 0.6) < 0.03  # once, not 1.2
    mean, cov = gaussian()
    M, _, _ = residual.predict_moments(mean, 1e-10 * cov)  # a point: the moments' mean is the prediction
    torch.testing.assert_close(M, residual.predict(mean[None, :3], mean[None, 3:])[0][0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("kwargs, message", [
    ({"linear_outputs": [ADVANCE], "linear_mean": [[2, [0.0] * 5]]}, "both name"),
    ({"linear_mean": [[1, [0.0] * 4]]}, "linear_mean entry .* 5 coefficients"),
    ({"linear_mean": [INTEGRATES], "prior_mean": lambda x, u: x * 0}, "callable prior_mean"),
])
def test_invalid_linear_means_are_config_errors(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        GPDynamicsModel(PHASED, 2, **kwargs)
