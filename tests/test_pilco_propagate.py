"""The analytic rollout: gradients (gradcheck), PSD covariances, batching, one-step accuracy vs MC."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from dynamics_models import GPMomentMatcher
from sim.interface import CommandSpace, StateSpace
from transfer.pilco import LinearPolicy, RBFLinearPolicy, RBFPolicy, SaturatingLoss, rollout
from transfer.pilco._propagate import step_moments

D64 = torch.float64
STATE = StateSpace(("angular_velocity", "angle"), ("rad/s", "rad"), angle_indices=(1,))
CMD = CommandSpace(("torque",), low=np.array([-2.0]), high=np.array([2.0]))


class RawGP:
    """A GP dynamics model on raw ``(x, u)`` inputs (no trig features): enough to test the rollout algebra.

    Args:
        n: training points drawn from a smooth pendulum-like map.
        seed: data seed.
        model_uncertainty: full GP moments, or mean-only (a deterministic smooth map).
    """

    def __init__(self, n: int = 30, seed: int = 0, model_uncertainty: bool = True) -> None:
        rng = np.random.default_rng(seed)
        z = rng.uniform([-3, -np.pi, -2], [3, np.pi, 2], size=(n, 3))
        dw = 0.1 * (z[:, 2] - 0.05 * z[:, 0] - 4.9 * np.sin(z[:, 1])) * 3
        dth = 0.1 * z[:, 0] + 0.5 * 0.1 * dw
        y = np.stack([dw, dth], axis=1) + 0.01 * rng.standard_normal((n, 2))
        self.matcher = GPMomentMatcher(
            torch.as_tensor(z),
            torch.as_tensor(y),
            torch.tensor([[2.0, 1.5, 2.0], [2.5, 2.0, 3.0]], dtype=D64),
            torch.tensor([0.5, 0.1], dtype=D64),
            torch.tensor([1e-4, 1e-4], dtype=D64),
            model_uncertainty=model_uncertainty,
        )

    def predict_moments(self, mean: torch.Tensor, cov: torch.Tensor):
        return self.matcher(mean, cov)

    def mean_function(self, z: torch.Tensor) -> torch.Tensor:
        return self.matcher.predict(z)[0]


def _loss() -> SaturatingLoss:
    return SaturatingLoss(STATE, target=[0.0, np.pi], weights=[0.1, 1.0], width=0.5)


def _functional(policy, flat: torch.Tensor):
    """A copy of ``policy`` whose parameters are slices of ``flat`` (so autograd reaches ``flat``)."""
    pol = copy.deepcopy(policy)
    i = 0
    for name, p in list(policy.named_parameters()):
        n = p.numel()
        delattr(pol, name)
        setattr(pol, name, flat[i : i + n].view_as(p))
        i += n
    return pol


@pytest.mark.parametrize("kind", ["rbf", "rbf_linear"])
def test_objective_gradient_gradcheck(kind: str) -> None:
    if kind == "rbf":
        policy = RBFPolicy.random(STATE, CMD, 3, seed=0, init_state_std=[0.5, 0.5])
    else:  # with a non-zero linear part, so its gradients and cross terms are exercised
        policy = RBFLinearPolicy.random(STATE, CMD, 3, seed=0, init_state_std=[0.5, 0.5])
        with torch.no_grad():
            policy.weight.copy_(torch.tensor([[0.4, -0.3, 0.2]], dtype=D64)[:, : policy.feature_dim])
            policy.bias.fill_(0.1)
    model, loss = RawGP(n=15), _loss()
    m0 = torch.tensor([0.1, 0.2], dtype=D64)
    s0 = torch.diag(torch.tensor([0.05, 0.05], dtype=D64))
    flat0 = torch.as_tensor(policy.get_params()).requires_grad_(True)

    def J(flat: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        return rollout(_functional(policy, flat), model, loss, mean, s0, horizon=3).objective

    inputs = (flat0, m0.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(J, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
    # and the module path (what the optimiser uses) gives the same gradient
    value = rollout(policy, model, loss, m0, s0, horizon=3).objective
    value.backward()
    g_module = torch.cat([p.grad.reshape(-1) for p in policy.parameters()])
    (g_flat,) = torch.autograd.grad(J(flat0, m0), flat0)
    assert torch.allclose(g_module, g_flat, atol=1e-12)


def test_covariances_symmetric_psd_along_rollout() -> None:
    policy = RBFPolicy.random(STATE, CMD, 10, seed=1, init_state_std=[1.0, 1.0], target_scale=1.5)
    model, loss = RawGP(n=40, seed=1), _loss()
    m0 = torch.tensor([0.0, 0.0], dtype=D64)
    s0 = torch.diag(torch.tensor([0.01, 0.01], dtype=D64))
    with torch.no_grad():
        r = rollout(policy, model, loss, m0, s0, horizon=25)
    assert r.means.shape == (26, 2) and r.covs.shape == (26, 2, 2) and r.losses.shape == (25,)
    assert torch.allclose(r.covs, r.covs.transpose(-1, -2), atol=0)
    eig = torch.linalg.eigvalsh(r.covs)
    assert float(eig.min()) > -1e-10 * float(eig.max())
    assert torch.all((r.losses >= 0) & (r.losses <= 1))
    assert float(r.objective) == float(r.losses.sum())


@pytest.mark.parametrize("kind", ["rbf", "linear"])
def test_rollout_batched_equals_loop(kind: str) -> None:
    if kind == "rbf":
        policy = RBFPolicy.random(STATE, CMD, 4, seed=3, init_state_std=[1.0, 1.0])
    else:
        policy = LinearPolicy.random(STATE, CMD, seed=3, scale=0.5)
    model, loss = RawGP(n=20, seed=2), _loss()
    m0 = torch.tensor([[0.0, 0.0], [0.5, -0.3], [-1.0, 1.0]], dtype=D64)
    s0 = torch.stack([torch.eye(2, dtype=D64) * v for v in (0.01, 0.05, 0.1)])
    with torch.no_grad():
        rb = rollout(policy, model, loss, m0, s0, horizon=5)
        for k in range(3):
            r = rollout(policy, model, loss, m0[k], s0[k], horizon=5)
            assert torch.allclose(rb.objective[k], r.objective, atol=1e-12)
            assert torch.allclose(rb.covs[:, k], r.covs, atol=1e-12)


def test_one_step_matches_mc_of_closed_loop() -> None:
    """With a deterministic (mean-only) model, one step equals MC of x + f(x, pi(x)) at small spread."""
    policy = RBFPolicy.random(STATE, CMD, 5, seed=4, init_state_std=[0.5, 0.5])
    model = RawGP(n=30, seed=4, model_uncertainty=False)
    m = torch.tensor([0.3, 0.4], dtype=D64)
    s = torch.tensor([[0.02, 0.005], [0.005, 0.01]], dtype=D64)
    with torch.no_grad():
        m1, s1 = step_moments(policy, model, m, s)
        g = torch.Generator().manual_seed(5)
        x = m + torch.randn(100_000, 2, generator=g, dtype=D64) @ torch.linalg.cholesky(s).T
        z = torch.cat([x, policy.command(x)], dim=-1)
        x1 = x + model.mean_function(z)
    assert torch.allclose(m1, x1.mean(0), atol=1e-3)  # the step moves the mean by about 0.04
    assert torch.allclose(s1, torch.cov(x1.T), atol=5e-4, rtol=0)  # ... and the covariance by about 0.01


def test_one_step_with_a_noisy_policy_input_matches_mc() -> None:
    """pilco's noisy measurement: the policy acts on ``x + e``, the model on ``x``."""
    policy = RBFPolicy.random(STATE, CMD, 5, seed=4, init_state_std=[0.5, 0.5])
    model = RawGP(n=30, seed=4, model_uncertainty=False)
    m = torch.tensor([0.3, 0.4], dtype=D64)
    s = torch.tensor([[0.02, 0.005], [0.005, 0.01]], dtype=D64)
    noise = torch.tensor([0.03, 0.02], dtype=D64)
    with torch.no_grad():
        m1, s1 = step_moments(policy, model, m, s, policy_noise=noise)
        m0, s0 = step_moments(policy, model, m, s)
        g = torch.Generator().manual_seed(6)
        x = m + torch.randn(200_000, 2, generator=g, dtype=D64) @ torch.linalg.cholesky(s).T
        y = x + torch.randn(200_000, 2, generator=g, dtype=D64) * noise.sqrt()
        x1 = x + model.mean_function(torch.cat([x, policy.command(y)], dim=-1))
    assert torch.allclose(m1, x1.mean(0), atol=5e-4)
    assert torch.allclose(s1, torch.cov(x1.T), atol=5e-4, rtol=0)
    # the noise matters at this size (the noise-free step misses the MC mean): the test can fail
    assert float((m0 - x1.mean(0)).abs().max()) > 2e-3


def test_objective_gradient_gradcheck_with_policy_noise() -> None:
    policy = RBFPolicy.random(STATE, CMD, 3, seed=0, init_state_std=[0.5, 0.5])
    model, loss = RawGP(n=15), _loss()
    s0 = torch.diag(torch.tensor([0.05, 0.05], dtype=D64))
    flat0 = torch.as_tensor(policy.get_params()).requires_grad_(True)
    noise = torch.tensor([0.01, 0.02], dtype=D64)

    def J(flat: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        pol = _functional(policy, flat)
        return rollout(pol, model, loss, mean, s0, horizon=3, policy_noise=noise).objective

    inputs = (flat0, torch.tensor([0.1, 0.2], dtype=D64, requires_grad=True))
    assert torch.autograd.gradcheck(J, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_process_noise_adds_to_every_step_and_leaves_the_mean() -> None:
    policy = RBFPolicy.random(STATE, CMD, 4, seed=2, init_state_std=[0.5, 0.5])
    model, loss = RawGP(n=20, seed=3), _loss()
    m0 = torch.tensor([0.2, -0.1], dtype=D64)
    s0 = torch.diag(torch.tensor([0.02, 0.03], dtype=D64))
    noise = torch.tensor([0.004, 0.001], dtype=D64)
    with torch.no_grad():
        m1, s1 = step_moments(policy, model, m0, s0, process_noise=noise)
        m_, s_ = step_moments(policy, model, m0, s0)
        r, r_ = (rollout(policy, model, loss, m0, s0, 4, process_noise=p) for p in (noise, None))
    torch.testing.assert_close(m1, m_, rtol=0, atol=0)
    torch.testing.assert_close(s1 - s_, torch.diag(noise), rtol=0, atol=1e-15)
    assert bool((torch.linalg.eigvalsh(r.covs[-1] - r_.covs[-1]) > 0).all())  # the spread accumulates


def test_exploration_adds_b_times_the_loss_sd_and_keeps_exact_gradients() -> None:
    policy = RBFPolicy.random(STATE, CMD, 3, seed=1, init_state_std=[0.5, 0.5])
    model, loss = RawGP(n=15, seed=2), _loss()
    m0 = torch.tensor([0.1, np.pi - 0.4], dtype=D64)  # near the target: the loss is not saturated
    s0 = torch.diag(torch.tensor([0.05, 0.1], dtype=D64))
    with torch.no_grad():
        plain = rollout(policy, model, loss, m0, s0, horizon=4)
        explored = rollout(policy, model, loss, m0, s0, horizon=4, exploration=-0.5)
        e, var = loss.moments(plain.means[1:], plain.covs[1:], variance=True)
    torch.testing.assert_close(explored.losses, plain.losses, rtol=0, atol=0)  # losses stay E[L]
    assert float(var.min()) > 1e-12 and float(var.max()) > 1e-4  # no clamping; the term is really there
    torch.testing.assert_close(explored.objective, e.sum() - 0.5 * var.sqrt().sum(), rtol=1e-12, atol=1e-12)
    assert float(explored.objective) < float(plain.objective)
    flat0 = torch.as_tensor(policy.get_params()).requires_grad_(True)

    def J(flat: torch.Tensor) -> torch.Tensor:
        return rollout(_functional(policy, flat), model, loss, m0, s0, horizon=3, exploration=-0.5).objective

    assert torch.autograd.gradcheck(J, (flat0,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_marginal_scale_recalibrates_the_marginals_the_loss_sees_and_not_the_propagation() -> None:
    policy = RBFPolicy.random(STATE, CMD, 3, seed=1, init_state_std=[0.5, 0.5])
    model, loss = RawGP(n=15, seed=2), _loss()
    m0 = torch.tensor([0.1, np.pi - 0.4], dtype=D64)  # near the target: the loss is not saturated
    s0 = torch.diag(torch.tensor([0.05, 0.1], dtype=D64))
    scale = torch.tensor([4.0, 2.25], dtype=D64)
    with torch.no_grad():
        plain = rollout(policy, model, loss, m0, s0, horizon=4)
        wide = rollout(policy, model, loss, m0, s0, horizon=4, marginal_scale=scale)
    torch.testing.assert_close(wide.means, plain.means, rtol=0, atol=0)  # the propagation is the model's
    torch.testing.assert_close(wide.covs[0], plain.covs[0], rtol=0, atol=0)  # the start is known as it is
    d = torch.diag(scale.sqrt())
    torch.testing.assert_close(wide.covs[1:], d @ plain.covs[1:] @ d, rtol=1e-14, atol=0)
    torch.testing.assert_close(wide.losses, loss.expected(plain.means[1:], d @ plain.covs[1:] @ d))
    assert float(wide.objective) > float(plain.objective)  # near the target a wider marginal costs more
    flat0 = torch.as_tensor(policy.get_params()).requires_grad_(True)

    def J(flat: torch.Tensor) -> torch.Tensor:
        pol = _functional(policy, flat)
        return rollout(pol, model, loss, m0, s0, horizon=3, marginal_scale=scale).objective

    assert torch.autograd.gradcheck(J, (flat0,), eps=1e-6, atol=1e-6, rtol=1e-4)
