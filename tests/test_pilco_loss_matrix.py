"""SaturatingLoss with a full weight matrix on its features (pilcoV0.9 ``cost.W``): equal to the diagonal
loss when diagonal, exact against Monte Carlo without angles, the cart-pole tip distance, gradients against
finite differences, clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sim.errors import ConfigError
from sim.interface import StateSpace
from transfer.pilco import SaturatingLoss

D64 = torch.float64


def _gaussian(S: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(S, S, generator=g, dtype=D64)
    return 0.3 * torch.randn(S, generator=g, dtype=D64), 0.05 * A @ A.T / S + 0.01 * torch.eye(S, dtype=D64)


def test_a_diagonal_feature_matrix_is_the_diagonal_loss() -> None:
    space = StateSpace(("v", "a", "b"), ("m/s", "rad", "rad"), angle_indices=(1, 2))
    weights = np.array([2.0, 1.0, 0.5])
    plain = SaturatingLoss(space, [0.1, 0.3, -1.0], weights, (1.0, 0.5))
    assert plain.feature_names == ("v", "sin(a)", "cos(a)", "sin(b)", "cos(b)")
    full = SaturatingLoss(
        space, [0.1, 0.3, -1.0], weights, (1.0, 0.5), feature_weights=np.diag([2.0, 1.0, 1.0, 0.5, 0.5])
    )
    mean, cov = _gaussian(3, 0)
    x = torch.randn(50, 3, dtype=D64)
    torch.testing.assert_close(full.point(x), plain.point(x), rtol=1e-14, atol=1e-15)
    for a, b in zip(
        full.moments(mean, cov, variance=True), plain.moments(mean, cov, variance=True), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-15)


def test_a_full_matrix_matches_monte_carlo() -> None:
    space = StateSpace(("x", "y", "z"), ("m",) * 3)
    W = np.array([[2.0, -0.8, 0.3], [-0.8, 1.0, 0.2], [0.3, 0.2, 0.5]])
    loss = SaturatingLoss(space, [0.2, -0.1, 0.0], np.ones(3), 1.0, feature_weights=W)
    mean, cov = _gaussian(3, 1)
    expected, var = loss.moments(mean, cov, variance=True)
    g = torch.Generator().manual_seed(2)
    L = torch.linalg.cholesky(cov)
    samples = mean + torch.randn(400_000, 3, generator=g, dtype=D64) @ L.T
    values = loss.point(samples)
    se = float(values.std()) / math.sqrt(len(values))
    assert abs(float(expected) - float(values.mean())) < 4 * se
    assert abs(float(var) - float(values.var())) < 0.02 * float(values.var())


def test_the_cart_pole_tip_loss() -> None:
    """pilcoV0.9's cart-pole loss: the distance of the pole's tip from the target, in features
    (x, sin theta, cos theta): tip = (x - l sin theta, l cos theta), target (0, l)."""
    length = 0.6
    space = StateSpace(("x", "theta"), ("m", "rad"), angle_indices=(1,))
    W = np.array([[1.0, -length, 0.0], [-length, length**2, 0.0], [0.0, 0.0, length**2]])
    loss = SaturatingLoss(space, [0.0, 0.0], [1.0, 1.0], 0.25, feature_weights=W)
    x = torch.tensor([[0.3, 0.4], [-0.1, 2.5], [0.0, 0.0]], dtype=D64)
    tip2 = (x[:, 0] - length * torch.sin(x[:, 1])) ** 2 + (length * torch.cos(x[:, 1]) - length) ** 2
    torch.testing.assert_close(loss.point(x), 1 - torch.exp(-0.5 * tip2 / 0.25**2), rtol=1e-14, atol=1e-15)


def test_gradients_of_the_expected_loss_match_finite_differences() -> None:
    space = StateSpace(("v", "a"), ("m/s", "rad"), angle_indices=(1,))
    W = np.array([[1.0, 0.4, 0.0], [0.4, 2.0, -0.3], [0.0, -0.3, 0.7]])
    loss = SaturatingLoss(space, [0.2, 1.0], [1.0, 1.0], 0.8, feature_weights=W)
    mean, cov = _gaussian(2, 3)
    A = torch.linalg.cholesky(cov).requires_grad_(True)
    m = mean.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m, A: loss.expected(m, A @ A.T), (m, A), eps=1e-6, atol=1e-8)


def test_the_matrix_round_trips_and_bad_matrices_are_refused() -> None:
    space = StateSpace(("x", "y"), ("m", "m"))
    W = np.array([[1.0, 0.5], [0.5, 1.0]])
    loss = SaturatingLoss(space, [0.0, 0.0], [1.0, 1.0], 1.0, feature_weights=W)
    again = SaturatingLoss.from_dict(loss.to_dict(), space)
    x = torch.randn(5, 2, dtype=D64)
    torch.testing.assert_close(again.point(x), loss.point(x))
    for bad, match in (
        (np.eye(3), r"need \(2, 2\)"),
        (np.array([[1.0, 0.2], [0.0, 1.0]]), "symmetric"),
        (np.array([[1.0, 2.0], [2.0, 1.0]]), "positive semi-definite"),
    ):
        with pytest.raises(ConfigError, match=match):
            SaturatingLoss(space, [0.0, 0.0], [1.0, 1.0], 1.0, feature_weights=bad)
