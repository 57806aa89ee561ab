"""Tests of the product prior mean: ``TrigProductMean`` (exact moments of sums of ``c z_a trig(z_b)``),
``GPDynamicsModel(product_mean=...)`` (the GP learns the residual) and the swimmer's kinematic prior mean
(``sim.sensors.kinematic_means``, the study option ``learning.kinematic_mean``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynamics_models import GPDynamicsModel
from dynamics_models.trig_product import TrigProductMean
from sim.errors import ConfigError
from sim.interface import Episode, StateSpace
from tests.test_linear_outputs import assert_moment_gradients, assert_round_trip

DT = torch.float64
TERMS = [(0, 1, 3, "cos", 0.7), (0, 2, 3, "sin", -1.3), (1, 1, 3, "sin", 1.0), (1, 2, 3, "cos", 1.0),
         (2, 3, 3, "sin", 0.5), (2, 0, 4, "cos", 2.0)]  # a factor that is its own angle; two angles


def _gaussian(D: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mean = torch.tensor([0.3, -0.5, 0.8, 2.6, -1.0], dtype=DT)[:D]
    A = 0.5 * torch.randn(D, D, generator=g, dtype=DT)
    return mean, A @ A.T + 0.05 * torch.eye(D, dtype=DT)


def test_moments_match_monte_carlo_within_five_standard_errors():
    tp = TrigProductMean(TERMS, 5, 3)
    mean, cov = _gaussian()
    M, S, G = tp.moments(mean, cov)
    n = 400_000
    g = torch.Generator().manual_seed(1)
    z = mean + torch.randn(n, 5, generator=g, dtype=DT) @ torch.linalg.cholesky(cov).T
    h = tp(z)
    d = h - h.mean(0)
    se = n**-0.5
    assert bool(((M - h.mean(0)).abs() <= 5 * d.std(0) * se).all()), M - h.mean(0)
    prod = d[:, :, None] * d[:, None, :]
    assert bool(((S - prod.mean(0)).abs() <= 5 * prod.std(0) * se).all()), S - prod.mean(0)
    cross = (z - z.mean(0))[:, :, None] * d[:, None, :]  # Cov[z, h] = cov E[grad h] (Stein's lemma)
    assert bool(((cov @ G - cross.mean(0)).abs() <= 5 * cross.std(0) * se).all()), cov @ G - cross.mean(0)
    torch.testing.assert_close(S, S.T, rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(S)[0]) > -1e-12


def test_moments_are_batched_and_differentiable():
    tp = TrigProductMean(TERMS, 5, 3)
    mean, cov = _gaussian()
    Mb, Sb, Gb = tp.moments(torch.stack([mean, mean + 0.2]), torch.stack([cov, 0.5 * cov]))
    for k, (m, c) in enumerate([(mean, cov), (mean + 0.2, 0.5 * cov)]):
        M, S, G = tp.moments(m, c)
        torch.testing.assert_close(Mb[k], M)
        torch.testing.assert_close(Sb[k], S)
        torch.testing.assert_close(Gb[k], G)

    def f(m: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        M, S, G = tp.moments(m, 0.5 * (c + c.T))
        return M.sum() + (S * torch.arange(9, dtype=DT).reshape(3, 3)).sum() + G.sum()

    assert torch.autograd.gradcheck(f, (mean.clone().requires_grad_(True), cov.clone().requires_grad_(True)))


def test_a_point_gives_the_values():
    tp = TrigProductMean(TERMS, 5, 3)
    mean, cov = _gaussian()
    M, S, _ = tp.moments(mean, 1e-14 * cov)
    torch.testing.assert_close(M, tp(mean[None])[0], atol=1e-10, rtol=0)
    assert float(S.abs().max()) < 1e-10


@pytest.mark.parametrize("term, message", [
    ((0, 1, 3, "tan", 1.0), "'sin' or 'cos'"),
    ((3, 1, 3, "cos", 1.0), "output must be in 0..2"),
    ((0, 5, 3, "cos", 1.0), "indices in 0..4"),
    ((0, 1, 3, "cos"), "each is"),
    ((0, 1, 3, "cos", math.inf), "finite"),
])
def test_invalid_terms_are_config_errors(term, message):
    with pytest.raises(ConfigError, match=message):
        TrigProductMean([term], 5, 3)


# -- a GP around the product mean ----------------------------------------------------------------------------
# (rate, angle, heading) with one command: the rate follows the command, the angle integrates nothing,
# and the heading turns at rate * cos(angle): upside down (angle pi) the same rate turns it the other way.
SPACE = StateSpace(("rate", "angle", "heading"), ("rad/s", "rad", "rad"), angle_indices=(1, 2))
TURN = [(2, 0, 1, "cos", 1.0)]  # Delta heading ~ rate cos(angle): indices into (x, u), width 4


def _episodes(angle: float, n_eps: int = 5, T: int = 12, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_eps):
        x = np.array([rng.normal(0, 0.3), angle + rng.normal(0, 0.1), 0.0])
        xs, us = [x], []
        for _ in range(T):
            u = np.array([rng.uniform(-1, 1)])
            nxt = x.copy()
            nxt[0] = 0.6 * x[0] + 0.5 * u[0]
            nxt[2] = x[2] + x[0] * math.cos(x[1]) + 0.05 * x[0] ** 2
            x = nxt + np.r_[rng.normal(0, 0.01, 2), rng.normal(0, 0.01)]
            xs.append(x)
            us.append(u)
        out.append(Episode(np.array(xs), np.array(us)))
    return out


@pytest.fixture(scope="module")
def model() -> GPDynamicsModel:
    return GPDynamicsModel(SPACE, 1, seed=0, product_mean=TURN).fit(_episodes(0.0))


def test_the_gp_learns_the_residual_and_knows_the_turn_upside_down(model):
    eps = _episodes(0.0)
    x = np.concatenate([e.states[:-1] for e in eps])
    delta = np.concatenate([np.diff(e.states, axis=0) for e in eps])
    residual = delta[:, 2] - x[:, 0] * np.cos(x[:, 1])
    torch.testing.assert_close(model.train_targets[:, 2], torch.as_tensor(residual))
    plain = GPDynamicsModel(SPACE, 1, seed=0).fit(eps)
    # data upright only; upside down the heading turns the other way, at -rate
    flip = np.array([[0.4, math.pi, 0.0], [-0.4, math.pi, 0.0]])
    u = np.array([[0.0], [0.0]])
    truth = np.array([-0.4 + 0.05 * 0.16, 0.4 + 0.05 * 0.16])
    mu, _ = model.predict(flip, u)
    assert float(np.abs(mu[:, 2].numpy() - truth).max()) < 0.05
    mu_plain, _ = plain.predict(flip, u)
    assert float(np.abs(mu_plain[:, 2].numpy() - truth).max()) > 0.3  # without it: the sign is not known


def test_model_moments_add_the_product_mean_exactly_and_match_monte_carlo(model):
    mean = torch.tensor([0.2, 0.3, 0.1, 0.4], dtype=DT)
    A = torch.tensor([[0.2, 0, 0, 0], [0.05, 0.3, 0, 0], [0, 0.02, 0.1, 0], [0.03, 0, 0, 0.3]], dtype=DT)
    cov = A @ A.T
    M, S, C, V = model.predict_moments(mean, cov, return_v=True)
    torch.testing.assert_close(C, cov @ V)
    saved = model.to_dict()
    residual_only = GPDynamicsModel.from_dict(
        {**saved, "options": {k: v for k, v in saved["options"].items() if k != "product_mean"}})
    Mr, Sr, Cr = residual_only.predict_moments(mean, cov)
    Mh, Sh, G = TrigProductMean([(0, 0, 1, "cos", 1.0)], 4, 1).moments(mean, cov)
    torch.testing.assert_close(M[2], Mr[2] + Mh[0])
    torch.testing.assert_close(C[:, 2], Cr[:, 2] + (cov @ G)[:, 0])
    torch.testing.assert_close(S[2, 2], Sr[2, 2] + Sh[0, 0] + 2 * G[:, 0] @ Cr[:, 2])
    torch.testing.assert_close(M[:2], Mr[:2])
    # against Monte Carlo of the model's point predictions: the product mean's part is exact, the GP's is
    # moment matching on the Gaussian approximation of its sin/cos inputs; the covariance's cross term
    # Cov[h, GP] goes through h's expected gradient, as the sin/cos inputs are chained
    n = 200_000
    g = torch.Generator().manual_seed(0)
    xu = mean + torch.randn(n, 4, generator=g, dtype=DT) @ torch.linalg.cholesky(cov).T
    mu, var = model.predict(xu[:, :3], xu[:, 3:])
    d = mu - mu.mean(0)
    assert abs(float(M[2] - mu[:, 2].mean())) <= 5 * float(d[:, 2].std()) * n**-0.5, M - mu.mean(0)
    assert float((M - mu.mean(0)).abs().max()) < 0.02
    target = (d[:, :, None] * d[:, None, :]).mean(0) + torch.diag(var.mean(0))
    assert float((S - target).abs().max()) < 0.05 * float(target.diagonal().max())
    cx = ((xu - xu.mean(0))[:, :, None] * d[:, None, :]).mean(0)
    assert float((C - cx).abs().max()) < 0.005


def test_gradients_match_finite_differences_and_round_trip():
    # assert_moment_gradients / assert_round_trip use the 3-state, 2-command layout of test_linear_outputs
    from tests.test_linear_outputs import PHASED, episodes

    phased = GPDynamicsModel(PHASED, 2, seed=0, product_mean=[(1, 0, 1, "sin", 0.1), (0, 3, 2, "cos", 0.2)])
    phased.fit(episodes())
    assert_moment_gradients(phased)
    assert assert_round_trip(phased).options["product_mean"] == [[1, 0, 1, "sin", 0.1], [0, 3, 2, "cos", 0.2]]


def test_a_gp_prior_mean_carries_the_same_product_mean_once(model):
    with pytest.raises(ConfigError, match="another product_mean"):
        GPDynamicsModel(SPACE, 1, prior_mean=model)
    residual = GPDynamicsModel(SPACE, 1, prior_mean=model, product_mean=TURN).fit(_episodes(0.0, seed=5))
    flip, u = np.array([[0.4, math.pi, 0.0]]), np.array([[0.0]])
    assert abs(float(residual.predict(flip, u)[0][0, 2]) + 0.4) < 0.06  # once, not -0.8
    mean = torch.tensor([0.2, 0.3, 0.1, 0.4], dtype=DT)
    M, _, _ = residual.predict_moments(mean, 1e-12 * torch.eye(4, dtype=DT))
    torch.testing.assert_close(M, residual.predict(mean[None, :3], mean[None, 3:])[0][0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("kwargs, message", [
    ({"product_mean": [(2, 0, 1, "cos", 1.0)], "linear_outputs": [[2, [0.0] * 4]]}, "not a linear_outputs"),
    ({"product_mean": [(3, 0, 1, "cos", 1.0)]}, "state index must be one of 0..2"),
    ({"product_mean": [(2, 0, 4, "cos", 1.0)]}, "indices must be in 0..3"),
    ({"product_mean": [(2, 0, 1, "tan", 1.0)]}, "'sin' or 'cos'"),
    ({"product_mean": [(2, 0, 1)]}, "each is"),
    ({"product_mean": TURN, "prior_mean": lambda x, u: x * 0}, "callable prior_mean"),
])
def test_invalid_product_means_are_config_errors(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        GPDynamicsModel(SPACE, 1, **kwargs)


# -- the swimmer's kinematics ------------------------------------------------------------------------------
def test_kinematic_means_are_the_euler_angle_rates_at_zero_pitch():
    """The prior mean's angle changes against the ZYX Euler angles of a body turned by its body rates
    (``sim.sensors.quat_to_euler``): ``q_{t+dt} = q_t (x) exp(omega dt / 2)``, over a short step."""
    from sim.sensors import BODY_STATE, euler_to_quat, kinematic_means, quat_to_euler

    space = StateSpace(BODY_STATE.names, BODY_STATE.units, BODY_STATE.angle_indices)
    dt = 1e-5
    linear, products = kinematic_means(space, 0, dt)
    terms = TrigProductMean([(j, a, b, k, c) for j, a, b, k, c in products], space.dim, space.dim)
    rng = np.random.default_rng(0)
    for roll in (0.0, 0.7, math.pi, -2.5):
        omega = rng.normal(0, 0.5, 3)
        q0 = euler_to_quat(roll, 0.0, 0.4)
        half = 0.5 * dt * omega
        dq = np.r_[math.cos(np.linalg.norm(half)), np.sin(np.linalg.norm(half)) * half / np.linalg.norm(half)]
        w0, v0 = q0[0], q0[1:]
        w1, v1 = dq[0], dq[1:]
        q1 = np.r_[w0 * w1 - v0 @ v1, w0 * v1 + w1 * v0 + np.cross(v0, v1)]  # body-frame rotation
        change = quat_to_euler(q1) - quat_to_euler(q0)
        change = (change + math.pi) % (2 * math.pi) - math.pi
        x = torch.tensor([*omega, roll, 0.0, 0.4, 2.0], dtype=DT)
        prior = terms(x[None])[0].numpy()
        prior[linear[0][0]] += float(np.dot(linear[0][1], x.numpy()))
        np.testing.assert_allclose(prior[3:6], change, rtol=1e-4, atol=1e-10)
    # upside down the same body yaw rate turns the heading the other way
    x = torch.tensor([0.0, 0.0, 0.3, math.pi, 0.0, 0.0, 2.0], dtype=DT)
    assert float(terms(x[None])[0, 5]) == pytest.approx(-0.3 * dt)


def test_the_study_option_sets_the_gp_means_and_keeps_existing_hashes():
    from transfer.study import study_from_yaml
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert study_from_yaml("learning: {kinematic_mean: false}\n").hash() == plain.hash()
    assert "product_mean" not in learner_config(plain).gp_options
    on = study_from_yaml("robot: {command_period: 0.5}\nlearning: {kinematic_mean: true}\n")
    assert on.hash() != plain.hash() and study_from_yaml(on.to_yaml()) == on
    opts = learner_config(on).gp_options
    # state: roll_rate, pitch_rate, yaw_rate, roll, pitch, yaw, ...
    assert [j for j, _ in opts["linear_mean"]] == [3] and opts["linear_mean"][0][1][0] == 0.5
    assert sorted(opts["product_mean"]) == [(4, 1, 3, "cos", 0.5), (4, 2, 3, "sin", -0.5),
                                            (5, 1, 3, "sin", 0.5), (5, 2, 3, "cos", 0.5)]
    with pytest.raises(ValueError, match="set one of the two"):
        study_from_yaml("learning: {kinematic_mean: true, angle_rate_mean: [yaw]}\n")
    with pytest.raises(ValueError, match="learning.kinematic_mean"):
        study_from_yaml("learning:\n  gp: {product_mean: [[5, 2, 3, cos, 1.0]]}\n")
