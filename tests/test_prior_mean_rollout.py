"""A dynamics GP whose prior mean is a GP fitted to simulator data (GP-SIM-PRIOR, Cutler & How 2015): its
moments through a whole closed-loop rollout against Monte Carlo of the same model, in float64."""

from __future__ import annotations

import numpy as np
import torch

from dynamics_models import GPDynamicsModel
from sim.interface import CommandSpace, Episode, StateSpace
from transfer.pilco import RBFPolicy, SaturatingLoss, rollout

DT = torch.float64
STATE = StateSpace(("position", "velocity"), ("m", "m/s"))
CMD = CommandSpace(("force",), low=np.array([-1.5]), high=np.array([1.5]))


def sim_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The 'simulator': a damped, forced pendulum-like map of ``Delta(x, u)``."""
    p, v = x[..., 0], x[..., 1]
    return np.stack([0.2 * v, 0.4 * u[..., 0] - 0.3 * np.sin(p) - 0.1 * v], axis=-1)


def real_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The 'target': the simulator plus a smooth residual (a bias, a stiffer spring, a weaker actuator)."""
    p = x[..., 0]
    return sim_step(x, u) + np.stack([0.02 + 0.0 * p, -0.08 * p - 0.1 * u[..., 0]], axis=-1)


def episodes(step, n: int, seed: int, T: int = 15, noise: float = 0.003) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = rng.normal(0.0, 0.6, 2)
        xs, us = [x], []
        for _ in range(T):
            u = rng.uniform(-1.5, 1.5, 1)
            x = x + step(x, u) + rng.normal(0.0, noise, 2)
            xs.append(x)
            us.append(u)
        out.append(Episode(np.array(xs), np.array(us), {"seed": seed}))
    return out


def test_gp_prior_mean_rollout_matches_monte_carlo() -> None:
    prior = GPDynamicsModel(STATE, 1, seed=0, name="simulator GP").fit(episodes(sim_step, 12, seed=1))
    model = GPDynamicsModel(STATE, 1, seed=1, prior_mean=prior).fit(episodes(real_step, 3, seed=2))
    # the target model learned the residual only: its own targets are small beside the state differences
    deltas = np.concatenate([np.diff(e.states, axis=0) for e in episodes(real_step, 3, seed=2)])
    assert float(model.train_targets.abs().max()) < 0.5 * float(np.abs(deltas).max())

    policy = RBFPolicy.random(STATE, CMD, 4, seed=3, init_state_std=[0.3, 0.3])
    loss = SaturatingLoss(STATE, target=[1.0, 0.0], weights=[1.0, 0.1], width=0.5)
    m0 = torch.tensor([0.1, -0.1], dtype=DT)
    s0 = torch.diag(torch.tensor([0.01, 0.01], dtype=DT))
    horizon = 10
    with torch.no_grad():
        r = rollout(policy, model, loss, m0, s0, horizon=horizon)
        # Monte Carlo of the same closed loop under the same model: x' = x + mean(x, pi(x)) + latent noise
        g = torch.Generator().manual_seed(4)
        n = 40_000
        x = m0 + torch.randn(n, 2, generator=g, dtype=DT) @ torch.linalg.cholesky(s0).T
        means, covs = [x.mean(0)], [torch.cov(x.T)]
        for _ in range(horizon):
            mu, var = model.predict(x, policy.command(x))
            x = x + mu + var.sqrt() * torch.randn(n, 2, generator=g, dtype=DT)
            means.append(x.mean(0))
            covs.append(torch.cov(x.T))
    mc_mean, mc_cov = torch.stack(means), torch.stack(covs)
    sd = mc_cov.diagonal(dim1=-2, dim2=-1).sqrt()
    # the rollout went somewhere: the prior's dynamics moved the mean by many standard deviations
    assert float((mc_mean[-1] - mc_mean[0]).abs().max()) > 3.0 * float(sd[-1].max())
    # every step's mean within 5 % of a standard deviation (MC standard error: 0.5 %), covariances within
    # 10 % of the scale: the moment matching's Gaussian approximation, compounded over 10 steps
    err_mean = (r.means - mc_mean).abs() / sd
    assert float(err_mean.max()) < 0.05, err_mean
    scale = sd[:, :, None] * sd[:, None, :]
    err_cov = (r.covs - mc_cov).abs() / scale
    assert float(err_cov.max()) < 0.1, err_cov
    # and with the prior's moments dropped (the residual GP alone) the rollout misses by far
    alone = GPDynamicsModel.from_dict({**model.to_dict(), "prior": None, "prior_kind": "none"})
    with torch.no_grad():
        wrong = rollout(policy, alone, loss, m0, s0, horizon=horizon)
    assert float(((wrong.means - mc_mean).abs() / sd).max()) > 1.0
