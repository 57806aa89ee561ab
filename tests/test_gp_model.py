"""Tests of the GP dynamics model (``dynamics_models.gp``) and the trig moments (``dynamics_models.trig``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynamics_models import GPDynamicsModel, moment_match, trig_moments
from sim.errors import ConfigError, DataError
from sim.interface import Episode, StateSpace

DT = torch.float64
PEND = StateSpace(("rate", "angle"), ("rad/s", "rad"), angle_indices=(1,))
FLAT = StateSpace(("a", "b"), ("m", "m"))


def pend_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A known pendulum-like difference map ``Delta(x, u)``."""
    w, th = x[..., 0], x[..., 1]
    dw = 0.5 * u[..., 0] - 0.8 * np.sin(th) - 0.1 * w
    return np.stack([dw, 0.1 * w + 0.05 * dw], axis=-1)


def flat_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.stack(
        [0.3 * np.sin(2 * x[..., 1]) + 0.2 * u[..., 0], -0.2 * x[..., 0] + 0.1 * np.cos(x[..., 1])], -1
    )


def rollouts(n_eps: int, T: int, seed: int, init, command, advance) -> list[Episode]:
    """``n_eps`` episodes of ``T`` steps from one generator: ``x0 = init(rng)``, then per step ``u =
    command(rng)`` and ``x = advance(x, u, rng)``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_eps):
        x = init(rng)
        xs, us = [x], []
        for _ in range(T):
            u = command(rng)
            x = advance(x, u, rng)
            xs.append(x)
            us.append(u)
        out.append(Episode(np.array(xs), np.array(us), {"seed": seed}))
    return out


def episodes(step, n_eps: int, T: int = 15, seed: int = 0, noise: float = 0.01) -> list[Episode]:
    return rollouts(n_eps, T, seed, lambda rng: rng.normal(0.0, 0.7, 2), lambda rng: rng.uniform(-2, 2, 1),
                    lambda x, u, rng: x + step(x, u) + rng.normal(0.0, noise, 2))


@pytest.fixture(scope="module")
def pend_model() -> GPDynamicsModel:
    return GPDynamicsModel(PEND, 1, seed=0).fit(episodes(pend_step, 6))


@pytest.fixture(scope="module")
def flat_model() -> GPDynamicsModel:
    return GPDynamicsModel(FLAT, 1, seed=0).fit(episodes(flat_step, 6, noise=0.005))


def mc_delta(model: GPDynamicsModel, mean: torch.Tensor, cov: torch.Tensor, n: int = 100_000, seed: int = 0):
    """MC moments of ``Delta`` under the model: E over x of the GP posterior (mean, latent var)."""
    g = torch.Generator().manual_seed(seed)
    xu = mean + torch.randn(n, mean.shape[0], generator=g, dtype=DT) @ torch.linalg.cholesky(cov).T
    S = model.state_dim
    mu, var = model.predict(xu[:, :S], xu[:, S:])
    d = mu - mu.mean(0)
    prod = d[:, :, None] * d[:, None, :]
    Sm = prod.mean(0) + torch.diag(var.mean(0))
    dx = xu - xu.mean(0)
    cx = dx[:, :, None] * d[:, None, :]
    return (
        mu.mean(0),
        d.std(0) / n**0.5,
        Sm,
        prod.std(0) / n**0.5 + torch.diag(var.std(0)) / n**0.5,
        cx.mean(0),
        (cx.std(0) / n**0.5),
    )


def within(a, b, se, k=5.0, what=""):
    err = (a - b).abs()
    assert bool((err <= k * se + 1e-9).all()), f"{what}: max err/se = {float((err / (se + 1e-15)).max()):.2f}"


# ---------------------------------------------------------------------------------------------------------
# trig moments
# ---------------------------------------------------------------------------------------------------------
def test_trig_moments_match_monte_carlo():
    mean = torch.tensor([0.4, 1.2, -0.7], dtype=DT)
    A = torch.tensor([[0.5, 0.1, 0.0], [0.2, 0.6, 0.1], [0.0, -0.3, 0.4]], dtype=DT)
    cov = A @ A.T
    scale = torch.tensor([1.0, 2.0], dtype=DT)
    M, S, C, V = trig_moments(mean, cov, [2, 0], scale=scale, return_v=True)
    g = torch.Generator().manual_seed(1)
    n = 100_000
    x = mean + torch.randn(n, 3, generator=g, dtype=DT) @ torch.linalg.cholesky(cov).T
    feats = torch.stack(
        [torch.sin(x[:, 2]), torch.cos(x[:, 2]), 2 * torch.sin(x[:, 0]), 2 * torch.cos(x[:, 0])], dim=-1
    )
    d = feats - feats.mean(0)
    prod = d[:, :, None] * d[:, None, :]
    dx = x - x.mean(0)
    cx = dx[:, :, None] * d[:, None, :]
    within(M, feats.mean(0), feats.std(0) / n**0.5, what="trig M")
    within(S, prod.mean(0), prod.std(0) / n**0.5, what="trig S")
    within(C, cx.mean(0), cx.std(0) / n**0.5, what="trig C")
    torch.testing.assert_close(C, cov @ V)
    torch.testing.assert_close(S, S.T, rtol=0, atol=0)
    # deterministic limit: plain sin / cos, zero covariances
    M0, S0, C0 = trig_moments(mean, torch.zeros(3, 3, dtype=DT), [1])
    torch.testing.assert_close(M0, torch.stack([torch.sin(mean[1]), torch.cos(mean[1])]))
    assert float(S0.abs().max()) < 1e-15 and float(C0.abs().max()) == 0.0


def test_trig_moments_batched_and_differentiable():
    mean = torch.randn(4, 2, dtype=DT, requires_grad=True)
    cov = (0.2 * torch.eye(2, dtype=DT) + 0.05).expand(4, 2, 2).clone().requires_grad_(True)
    M, S, C = trig_moments(mean, cov, [0, 1])
    for i in range(4):
        Mi, Si, Ci = trig_moments(mean[i], cov[i], [0, 1])
        torch.testing.assert_close(M[i], Mi)
        torch.testing.assert_close(S[i], Si)
        torch.testing.assert_close(C[i], Ci)
    assert torch.autograd.gradcheck(
        lambda m, c: trig_moments(m, 0.5 * (c + c.mT), [1, 0]), (mean[:2], cov[:2]), eps=1e-6, atol=1e-7
    )
    with pytest.raises(DataError, match="angle_indices"):
        trig_moments(mean, cov, [2])


# ---------------------------------------------------------------------------------------------------------
# fitting and prediction
# ---------------------------------------------------------------------------------------------------------
def test_fits_known_function_and_predicts_it(pend_model):
    assert not pend_model.sparse and pend_model.num_data == 90
    rng = np.random.default_rng(5)
    x = rng.normal(0, 0.5, (300, 2))
    u = rng.uniform(-1.5, 1.5, (300, 1))
    mu, var = pend_model.predict(x, u)
    truth = pend_step(x, u)
    rmse = np.sqrt(((mu.numpy() - truth) ** 2).mean(0))
    assert (rmse < 0.1 * truth.std(0)).all(), rmse
    assert (rmse < 0.03).all(), rmse
    # calibrated-ish: the error is within a few predictive standard deviations (noise included)
    _, var_n = pend_model.predict(x, u, include_noise=True)
    z = (mu.numpy() - truth) / var_n.sqrt().numpy()
    assert np.abs(z).mean() < 3.0
    hyp = pend_model.hyperparameters()
    assert hyp["lengthscales"].shape == (2, 4) and hyp["signal_var"].shape == (2,)
    assert pend_model.gp_input_names == ["rate", "sin(angle)", "cos(angle)", "u[0]"]
    # the exported raw-unit hyperparameters reproduce the model's GP through moment_match
    z0 = pend_model.gp_inputs(torch.tensor([[0.2, 0.3]], dtype=DT), torch.tensor([[0.5]], dtype=DT))
    M, S, _ = moment_match(
        pend_model.train_inputs, pend_model.train_targets, **hyp, mean=z0[0], cov=torch.zeros(4, 4, dtype=DT)
    )
    mu0, var0 = pend_model.predict(torch.tensor([[0.2, 0.3]], dtype=DT), torch.tensor([[0.5]], dtype=DT))
    torch.testing.assert_close(M, mu0[0], rtol=1e-8, atol=1e-10)
    # latent variances are sf2 - k' inv(K) k: round-off ~ cond(K) eps sf2 (units differ between the two paths)
    torch.testing.assert_close(S.diagonal(), var0[0], rtol=1e-6, atol=1e-7 * float(hyp["signal_var"].max()))


def test_hyperparameters_respect_noise_floor_and_curb():
    eps = episodes(flat_step, 4, noise=0.0)  # noise-free: the likelihood would drive the noise to zero
    m = GPDynamicsModel(FLAT, 1, seed=0).fit(eps)
    hyp = m.hyperparameters()
    y_var = m.target_scale**2
    assert bool((hyp["noise_var"] >= 1e-4 * y_var * (1 - 1e-9)).all())
    assert bool(((hyp["signal_var"] / hyp["noise_var"]).sqrt() <= 1.5e3).all())


def test_predict_moments_without_angles_match_monte_carlo(flat_model):
    mean = torch.tensor([0.2, -0.3, 0.5], dtype=DT)
    cov = torch.tensor([[0.09, 0.02, 0.0], [0.02, 0.16, 0.01], [0.0, 0.01, 0.25]], dtype=DT)
    M, S, C = flat_model.predict_moments(mean, cov)
    Mm, Mse, Sm, Sse, Cm, Cse = mc_delta(flat_model, mean, cov)
    within(M, Mm, Mse, what="M")
    within(S, Sm, Sse, what="S")
    within(C, Cm, Cse, what="C")
    _, S_noise, _ = flat_model.predict_moments(mean, cov, include_noise=True)
    torch.testing.assert_close(S_noise - S, torch.diag(flat_model.hyperparameters()["noise_var"]))


def test_predict_moments_with_angles(pend_model):
    # deterministic input: the point prediction
    x, u = torch.tensor([[0.3, 2.5]], dtype=DT), torch.tensor([[-0.4]], dtype=DT)
    M, S, C = pend_model.predict_moments(torch.cat([x[0], u[0]]), torch.zeros(3, 3, dtype=DT))
    mu, var = pend_model.predict(x, u)
    torch.testing.assert_close(M, mu[0], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(S, torch.diag(var[0]), rtol=1e-6, atol=1e-10)
    assert float(C.abs().max()) == 0.0
    # uncertain input: moment matching through sin/cos is an approximation (z is not Gaussian); with a
    # moderate angle variance it stays close to Monte Carlo
    mean = torch.tensor([0.3, 2.5, -0.4], dtype=DT)
    cov = torch.diag(torch.tensor([0.04, 0.05, 0.09], dtype=DT))
    M, S, C = pend_model.predict_moments(mean, cov)
    Mm, _, Sm, _, Cm, _ = mc_delta(pend_model, mean, cov)
    scale = Sm.diagonal().sqrt()
    assert bool(((M - Mm).abs() < 0.05 * scale).all()), (M, Mm)
    assert bool(((S - Sm).abs() < 0.05 * scale[:, None] * scale[None, :]).all()), (S, Sm)
    assert bool(((C - Cm).abs() < 0.05 * cov.diagonal().sqrt()[:, None] * scale[None, :]).all()), (C, Cm)
    # batched input equals the loop; gradients flow to the input moments
    means = torch.stack([mean, mean + 0.1]).requires_grad_(True)
    covs = torch.stack([cov, 2 * cov])
    Mb, Sb, Cb = pend_model.predict_moments(means, covs)
    M1, S1, C1 = pend_model.predict_moments(means[1], covs[1])
    torch.testing.assert_close(Mb[1], M1)
    torch.testing.assert_close(Sb[1], S1)
    torch.testing.assert_close(Cb[1], C1)
    (Mb.sum() + Sb.sum()).backward()
    assert means.grad is not None and bool(torch.isfinite(means.grad).all())


# ---------------------------------------------------------------------------------------------------------
# sparse switch, reproducibility, persistence
# ---------------------------------------------------------------------------------------------------------
def test_sparse_switch_at_threshold_and_seeded_reproducibility():
    eps = episodes(pend_step, 4, T=15)  # 60 transitions
    kw = {"n_inducing": 12, "inducing_iter": 25, "max_iter": 200}
    exact = GPDynamicsModel(PEND, 1, max_exact_points=60, **kw).fit(eps)
    assert not exact.sparse and exact.inducing is None
    a = GPDynamicsModel(PEND, 1, max_exact_points=59, seed=3, **kw).fit(eps)
    assert a.sparse and a.inducing.shape == (12, 4)
    b = GPDynamicsModel(PEND, 1, max_exact_points=59, seed=3, **kw).fit(eps)
    for k, v in a.hyperparameters().items():
        torch.testing.assert_close(v, b.hyperparameters()[k], rtol=1e-9, atol=0, msg=k)
    torch.testing.assert_close(a.inducing, b.inducing, rtol=1e-9, atol=1e-12)
    c = GPDynamicsModel(PEND, 1, max_exact_points=59, seed=4, **kw).fit(eps)
    assert not torch.allclose(a.inducing, c.inducing)
    # the sparse model still predicts the function
    rng = np.random.default_rng(2)
    x, u = rng.normal(0, 0.5, (200, 2)), rng.uniform(-1.5, 1.5, (200, 1))
    mu, _ = a.predict(x, u)
    truth = pend_step(x, u)
    assert (np.sqrt(((mu.numpy() - truth) ** 2).mean(0)) < 0.2 * truth.std(0)).all()
    # and its moments at a point are the FITC posterior at that point
    M, S, _ = a.predict_moments(torch.tensor([0.1, 0.2, 0.3], dtype=DT), torch.zeros(3, 3, dtype=DT))
    mu0, var0 = a.predict(torch.tensor([[0.1, 0.2]], dtype=DT), torch.tensor([[0.3]], dtype=DT))
    torch.testing.assert_close(M, mu0[0])
    torch.testing.assert_close(S.diagonal(), var0[0])


def test_to_dict_round_trip(pend_model):
    data = pend_model.to_dict()
    assert all(isinstance(v, torch.Tensor) or v is None for v in data["state"].values())
    restored = GPDynamicsModel.from_dict(data)
    mean = torch.tensor([0.1, 1.0, 0.2], dtype=DT)
    cov = 0.05 * torch.eye(3, dtype=DT)
    for a, b in zip(pend_model.predict_moments(mean, cov), restored.predict_moments(mean, cov), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(DataError, match="not a saved"):
        GPDynamicsModel.from_dict({"format": "other"})


# ---------------------------------------------------------------------------------------------------------
# ignored states (pilco's dyni): a heading the dynamics do not depend on
# ---------------------------------------------------------------------------------------------------------
HEAD = StateSpace(("rate", "angle", "heading"), ("rad/s", "rad", "rad"), angle_indices=(1, 2))


def head_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A pendulum whose heading integrates its rate: ``Delta`` does not depend on the heading."""
    d = pend_step(x[..., :2], u)
    return np.concatenate([d, (0.05 * x[..., 0] + 0.03 * np.cos(x[..., 1]))[..., None]], axis=-1)


def head_episodes(n_eps: int, seed: int = 0) -> list[Episode]:
    """Episodes whose heading stays within about 1.5 rad of 0."""
    return rollouts(n_eps, 15, seed,
                    lambda rng: np.array([rng.normal(0, 0.7), rng.normal(0, 0.7), rng.normal(0, 0.1)]),
                    lambda rng: rng.uniform(-2, 2, 1),
                    lambda x, u, rng: x + head_step(x, u) + rng.normal(0.0, 0.01, 3))


def test_ignored_state_leaves_the_gp_inputs_and_generalises_over_it():
    eps = head_episodes(8)
    assert max(np.abs(e.states[:, 2]).max() for e in eps) < 2.0
    full = GPDynamicsModel(HEAD, 1, seed=0).fit(eps)
    inv = GPDynamicsModel(HEAD, 1, seed=0, ignored_states=("heading",)).fit(eps)
    assert inv.gp_input_names == ["rate", "sin(angle)", "cos(angle)", "u[0]"] and inv.gp_input_dim == 4
    assert full.gp_input_dim == 6 and inv.train_inputs.shape[1] == 4
    # the prediction is the same at every heading, so data near heading 0 serves heading 3 (never visited)
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.normal(0, 0.5, 200), rng.normal(0, 0.5, 200), np.full(200, 3.0)])
    u = rng.uniform(-1.5, 1.5, (200, 1))
    mu3, var3 = inv.predict(x, u)
    x0 = x.copy()
    x0[:, 2] = 0.0
    mu0, var0 = inv.predict(x0, u)
    torch.testing.assert_close(mu3, mu0, rtol=0, atol=0)
    torch.testing.assert_close(var3, var0, rtol=0, atol=0)
    truth = head_step(x, u)
    err_inv = np.sqrt(((mu3.numpy() - truth) ** 2).mean(0))
    err_full = np.sqrt(((full.predict(x, u)[0].numpy() - truth) ** 2).mean(0))
    assert (err_inv < 0.2 * truth.std(0)).all(), err_inv
    assert (err_full > 2 * err_inv).all(), (err_full, err_inv)
    # moments at a point are the point prediction; uncertain inputs stay close to Monte Carlo, including
    # the rows of Cov[(x, u), Delta] of the ignored heading (here correlated with the rate and the command)
    mean = torch.tensor([0.3, 2.5, 3.0, -0.4], dtype=DT)
    M, S, C = inv.predict_moments(mean, torch.zeros(4, 4, dtype=DT))
    mu, var = inv.predict(mean[None, :3], mean[None, 3:])
    torch.testing.assert_close(M, mu[0], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(S, torch.diag(var[0]), rtol=1e-6, atol=1e-10)
    cov = torch.tensor([[0.04, 0.0, 0.02, 0.0], [0.0, 0.05, 0.0, 0.0], [0.02, 0.0, 0.03, 0.04],
                        [0.0, 0.0, 0.04, 0.09]], dtype=DT)
    M, S, C = inv.predict_moments(mean, cov)
    Mm, _, Sm, _, Cm, _ = mc_delta(inv, mean, cov)
    scale = Sm.diagonal().sqrt()
    assert bool(((M - Mm).abs() < 0.05 * scale).all()), (M, Mm)
    assert bool(((S - Sm).abs() < 0.05 * scale[:, None] * scale[None, :]).all()), (S, Sm)
    assert bool(((C - Cm).abs() < 0.05 * cov.diagonal().sqrt()[:, None] * scale[None, :]).all()), (C, Cm)
    assert float(Cm[2].abs().max()) > 0.01  # the heading rows are not trivially zero
    # persistence keeps the layout
    restored = GPDynamicsModel.from_dict(inv.to_dict())
    assert restored.gp_input_names == inv.gp_input_names
    for a, b in zip(inv.predict_moments(mean, cov), restored.predict_moments(mean, cov), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_ignored_states_are_validated():
    with pytest.raises(ConfigError, match=r"ignored_states \['speed'\].*rate, angle, heading.*unknown"):
        GPDynamicsModel(HEAD, 1, ignored_states=("speed",))
    with pytest.raises(ConfigError, match="not all of them"):
        GPDynamicsModel(HEAD, 1, ignored_states=("rate", "angle", "heading"))
    with pytest.raises(ConfigError, match="distinct"):
        GPDynamicsModel(HEAD, 1, ignored_states=("heading", "heading"))
    prior = GPDynamicsModel(HEAD, 1, seed=0).fit(head_episodes(2))
    with pytest.raises(ConfigError, match=r"ignores states \[\] but this model ignores \['heading'\]"):
        GPDynamicsModel(HEAD, 1, ignored_states="heading", prior_mean=prior)


# ---------------------------------------------------------------------------------------------------------
# command phases: a flipper angle sampled one period after a periodic command started
# ---------------------------------------------------------------------------------------------------------
FLAP = StateSpace(("rate", "flipper"), ("rad/s", "rad"))


def flap_episodes(n_eps: int, seed: int = 0, T: int = 12) -> list[Episode]:
    """Commands (f Hz, phi rad); the flipper ends a 1 s period at sin(2 pi f + phi), the rate follows it."""

    def advance(x: np.ndarray, u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        end = np.sin(2 * np.pi * u[0] + u[1])
        return np.array([0.6 * x[0] + 0.3 * end, end]) + rng.normal(0.0, 0.005, 2)

    return rollouts(n_eps, T, seed, lambda rng: np.zeros(2),
                    lambda rng: np.array([rng.uniform(0.0, 3.5), rng.uniform(-np.pi, np.pi)]), advance)


def test_command_phases_make_a_sampled_flipper_angle_predictable():
    eps = flap_episodes(6)
    plain = GPDynamicsModel(FLAP, 2, seed=0).fit(eps)
    phased = GPDynamicsModel(FLAP, 2, seed=0, command_phases=[(0, 1, 1.0)]).fit(eps)
    assert phased.gp_input_names == ["rate", "flipper", "sin(2pi*1*u[0]+u[1])", "cos(2pi*1*u[0]+u[1])",
                                     "u[0]", "u[1]"]
    # from 72 transitions the phase feature predicts unseen commands; the raw frequency does not
    test = flap_episodes(3, seed=5)
    x = np.concatenate([e.states[:-1] for e in test])
    u = np.concatenate([e.commands for e in test])
    truth = np.concatenate([np.diff(e.states, axis=0) for e in test])
    err = np.sqrt(((phased.predict(x, u)[0].numpy() - truth) ** 2).mean(0))
    err_plain = np.sqrt(((plain.predict(x, u)[0].numpy() - truth) ** 2).mean(0))
    assert (err < 0.05 * truth.std(0)).all(), err
    assert (err_plain > 5 * err).all(), (err_plain, err)
    # moments: the point prediction at a deterministic input; Monte Carlo at an uncertain one (the phase's
    # sin/cos moments are exact, so the remaining error is moment matching's)
    mean = torch.tensor([0.1, 0.3, 1.2, 0.4], dtype=DT)
    M, S, C = phased.predict_moments(mean, torch.zeros(4, 4, dtype=DT))
    mu, var = phased.predict(mean[None, :2], mean[None, 2:])
    torch.testing.assert_close(M, mu[0], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(S, torch.diag(var[0]), rtol=1e-6, atol=1e-10)
    cov = torch.diag(torch.tensor([0.01, 0.01, 0.0004, 0.01], dtype=DT))
    cov[0, 2] = cov[2, 0] = 0.001
    M, S, C = phased.predict_moments(mean, cov)
    Mm, _, Sm, _, Cm, _ = mc_delta(phased, mean, cov)
    scale = Sm.diagonal().sqrt()
    assert bool(((M - Mm).abs() < 0.05 * scale).all()), (M, Mm)
    assert bool(((S - Sm).abs() < 0.05 * scale[:, None] * scale[None, :]).all()), (S, Sm)
    assert bool(((C - Cm).abs() < 0.05 * cov.diagonal().sqrt()[:, None] * scale[None, :]).all()), (C, Cm)
    restored = GPDynamicsModel.from_dict(phased.to_dict())
    for a, b in zip(phased.predict_moments(mean, cov), restored.predict_moments(mean, cov), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_command_phases_are_validated():
    with pytest.raises(ConfigError, match="command_phases"):
        GPDynamicsModel(FLAP, 2, command_phases=[(0, 2, 1.0)])
    with pytest.raises(ConfigError, match="command_phases"):
        GPDynamicsModel(FLAP, 2, command_phases=[(0, 0, 1.0)])
    with pytest.raises(ConfigError, match="command_phases"):
        GPDynamicsModel(FLAP, 2, command_phases=[(0, 1, 0.0)])
    prior = GPDynamicsModel(FLAP, 2, seed=0).fit(flap_episodes(2))
    with pytest.raises(ConfigError, match="other command_phases"):
        GPDynamicsModel(FLAP, 2, command_phases=[(0, 1, 1.0)], prior_mean=prior)


# ---------------------------------------------------------------------------------------------------------
# prior mean
# ---------------------------------------------------------------------------------------------------------
def test_gp_prior_mean_learns_residual_and_propagates_exactly(flat_model):
    """A 'real' system = the 'simulator' plus a small offset; the residual GP has the sim GP as prior."""

    def real_step(x, u):
        return flat_step(x, u) + np.stack([0.05 * x[..., 0], 0.03 * np.ones_like(x[..., 0])], -1)

    real_eps = episodes(real_step, 2, seed=9, noise=0.005)
    real = GPDynamicsModel(FLAT, 1, seed=1, prior_mean=flat_model).fit(real_eps)
    rng = np.random.default_rng(3)
    x, u = rng.normal(0, 0.5, (200, 2)), rng.uniform(-1.5, 1.5, (200, 1))
    mu, _ = real.predict(x, u)
    rmse = np.sqrt(((mu.numpy() - real_step(x, u)) ** 2).mean(0))
    bare = GPDynamicsModel(FLAT, 1, seed=1).fit(real_eps)
    rmse_bare = np.sqrt(((bare.predict(x, u)[0].numpy() - real_step(x, u)) ** 2).mean(0))
    assert (rmse < rmse_bare).all(), (rmse, rmse_bare)
    # exact moments of prior mean + residual GP (cross-covariances included)
    mean = torch.tensor([0.2, -0.3, 0.5], dtype=DT)
    cov = torch.tensor([[0.09, 0.02, 0.0], [0.02, 0.16, 0.01], [0.0, 0.01, 0.25]], dtype=DT)
    M, S, C = real.predict_moments(mean, cov)
    Mm, Mse, Sm, Sse, Cm, Cse = mc_delta(real, mean, cov)
    within(M, Mm, Mse, what="prior M")
    within(S, Sm, Sse, what="prior S")
    within(C, Cm, Cse, what="prior C")
    restored = GPDynamicsModel.from_dict(real.to_dict())
    torch.testing.assert_close(restored.predict_moments(mean, cov)[1], S, rtol=0, atol=0)


def test_callable_prior_mean_point_predictions_only():
    def prior(x, u):
        return torch.as_tensor(flat_step(x.numpy(), u.numpy()))

    m = GPDynamicsModel(FLAT, 1, prior_mean=prior).fit(episodes(flat_step, 2, noise=0.005))
    assert float(m.train_targets.abs().max()) < 0.05  # the GP sees only the (noise) residual
    x, u = np.array([[0.1, 0.2]]), np.array([[0.3]])
    torch.testing.assert_close(m.predict(x, u)[0], torch.as_tensor(flat_step(x, u)), rtol=0, atol=0.02)
    with pytest.raises(ConfigError, match="prior_mean"):
        m.predict_moments(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT))


# ---------------------------------------------------------------------------------------------------------
# bad data and numerical failure paths
# ---------------------------------------------------------------------------------------------------------
def test_nan_in_episode_names_episode_and_step():
    eps = episodes(flat_step, 4)
    eps[2].states[3, 1] = np.nan
    with pytest.raises(DataError, match=r"episode 2, step 3"):
        GPDynamicsModel(FLAT, 1).fit(eps)
    with pytest.raises(DataError, match="state dim 2 and command dim 1; the model expects 2"):
        GPDynamicsModel(FLAT, 2).fit(episodes(flat_step, 1))
    with pytest.raises(DataError, match="at least one episode"):
        GPDynamicsModel(FLAT, 1).fit([])
    with pytest.raises(ConfigError, match="not fitted"):
        GPDynamicsModel(FLAT, 1).predict(np.zeros((1, 2)), np.zeros((1, 1)))


def test_duplicate_noise_free_data_is_handled():
    """Repeated, noise-free transitions make K singular: the noise floor and adaptive jitter cope."""
    eps = episodes(flat_step, 2, noise=0.0)
    m = GPDynamicsModel(FLAT, 1, seed=0).fit(eps * 3)
    mu, var = m.predict(np.array([[0.1, 0.2]]), np.array([[0.3]]))
    assert bool(torch.isfinite(mu).all()) and bool((var >= 0).all())
    hyp = m.hyperparameters()
    hyp["noise_var"] = torch.zeros(2, dtype=DT)  # zero noise on duplicates: Cholesky fails, jitter rescues
    with pytest.warns(RuntimeWarning, match="jitter"):
        M, S, _ = moment_match(
            m.train_inputs, m.train_targets, **hyp, mean=m.train_inputs[0], cov=torch.zeros(3, 3, dtype=DT)
        )
    assert bool(torch.isfinite(M).all()) and bool(torch.isfinite(S).all())


def test_held_out_residuals_equal_an_explicit_leave_one_episode_out(pend_model):
    """The closed-form block leave-one-out equals conditioning the same GP on the other episodes' points."""
    eps = episodes(pend_step, 6)
    sizes = [e.length for e in eps]
    residual, var = pend_model.held_out_residuals(sizes)
    data, start = pend_model.to_dict(), 0
    for ep, k in zip(eps, sizes, strict=True):
        keep = [i for i in range(pend_model.num_data) if not start <= i < start + k]
        state = {**data["state"], "train_inputs": data["state"]["train_inputs"][keep],
                 "train_targets": data["state"]["train_targets"][keep]}
        without = GPDynamicsModel.from_dict({**data, "state": state})
        mu, v = without.predict(ep.states[:-1], ep.commands, include_noise=True)
        observed = torch.as_tensor(np.diff(ep.states, axis=0))
        torch.testing.assert_close(residual[start:start + k], observed - mu, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(var[start:start + k], v, rtol=1e-8, atol=1e-12)
        start += k
    with pytest.raises(ConfigError, match="sum to the 90"):
        pend_model.held_out_residuals([15] * 5)
    sparse = GPDynamicsModel(PEND, 1, seed=0, max_exact_points=50, n_inducing=20, inducing_iter=5).fit(eps)
    with pytest.raises(ConfigError, match="exact GP"):
        sparse.held_out_residuals(sizes)
