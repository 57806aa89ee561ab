"""Analytic T-step rollout of a Gaussian state distribution (pilcoV0.9 ``propagate`` / ``value``).

One step from ``x_t ~ N(m, s)``:

1. the policy's moments give the joint Gaussian of ``z = (x_t, u_t)``: mean ``[m, M_u]``, covariance
   ``[[s, C_xu], [C_xu^T, S_u]]``. With ``policy_noise`` (pilcoV0.9 ``propagate.m``: half the dynamics
   GP's noise variances, the noise of one measurement of a state whose differences the GP saw) the policy
   acts on a noisy measurement ``y = x_t + e``, ``e ~ N(0, diag(policy_noise))``: its moments are taken at
   ``N(m, s + diag(policy_noise))`` and ``C_xu = s (s + diag(policy_noise))^-1 Cov[y, u]``;
2. the dynamics model's moments at ``z`` give ``Delta`` (mean ``M``, covariance ``S``) and
   ``Cov[z, Delta]``, whose first ``S`` rows are ``C_xDelta = Cov[x_t, Delta]`` (the policy's path is in
   the joint covariance);
3. ``x_{t+1} = x_t + Delta``: mean ``m + M``, covariance ``s + S + C_xDelta + C_xDelta^T``.

``J = sum_{t=1..T} E[L(x_t)]``. Everything is torch and differentiable; leading batch dimensions of the
initial distribution carry through.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor


class DynamicsModel(Protocol):
    """What the rollout needs from a dynamics model (``dynamics_models.GPDynamicsModel`` provides it)."""

    def predict_moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Moments of ``Delta = x_{t+1} - x_t`` at a Gaussian ``(x, u)``.

        Args:
            mean: `... x (S+F)`.
            cov: `... x (S+F) x (S+F)`.

        Returns:
            mean `... x S`, covariance `... x S x S`, ``Cov[(x, u), Delta]`` `... x (S+F) x S`.
        """
        ...


class PolicyMoments(Protocol):
    """What the rollout needs from a policy (``RBFPolicy`` / ``LinearPolicy``)."""

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Command mean `... x F`, covariance `... x F x F`, ``Cov[x, u]`` `... x S x F`."""
        ...


class ExpectedLoss(Protocol):
    """What the rollout needs from a loss (``SaturatingLoss``)."""

    def expected(self, mean: Tensor, cov: Tensor) -> Tensor:
        """``E[L(x)]`` `...` for ``x ~ N(mean, cov)``."""
        ...

    def moments(self, mean: Tensor, cov: Tensor, *, variance: bool = False) -> tuple[Tensor, Tensor | None]:
        """``(E[L(x)], Var[L(x)] or None)`` `...` (the variance is needed only for an exploration term)."""
        ...


@dataclass
class Rollout:
    """A predicted trajectory.

    Args:
        objective: `...` what the search minimises: ``J = sum_{t=1..T} E[L(x_t)]``, plus
            ``b * sum_t sd[L(x_t)]`` with an exploration weight ``b`` (see :func:`rollout`).
        means: `(T + 1) x ... x S` state means (index 0 = the initial distribution).
        covs: `(T + 1) x ... x S x S` state covariances.
        losses: `T x ...` expected losses ``E[L(x_t)]``, ``t = 1..T``.
    """

    objective: Tensor
    means: Tensor
    covs: Tensor
    losses: Tensor


def step_moments(
    policy: PolicyMoments, model: DynamicsModel, mean: Tensor, cov: Tensor,
    policy_noise: Tensor | None = None, process_noise: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """One closed-loop step of the state distribution.

    Args:
        policy: gives command moments.
        model: gives state-difference moments.
        mean: `... x S` state mean.
        cov: `... x S x S` state covariance.
        policy_noise: `S` variances of the noise on the state the policy sees (state units squared), >= 0
            (0: an entry the policy sees exactly); None: the policy sees the state itself.
        process_noise: `S` variances added to each step's state difference (state units squared); None:
            the GP's own uncertainty only (pilcoV0.9).

    Returns:
        next mean `... x S` and covariance `... x S x S`.
    """
    S = mean.shape[-1]
    if policy_noise is None:
        mu, su, cxu = policy.moments(mean, cov)
    else:
        seen = cov + torch.diag_embed(policy_noise.to(cov.dtype).expand(mean.shape))
        mu, su, cyu = policy.moments(mean, seen)
        # entries measured without noise (an exactly known phase) can leave Var[y] singular, e.g. at the
        # start: then the solve uses Var[y] lifted to eigenvalues >= PSD_FLOOR (a no-op otherwise)
        var_y = ensure_psd(seen) if bool((policy_noise == 0).any()) else seen
        cxu = cov @ torch.linalg.solve(var_y, cyu)  # Cov[x, u] = Cov[x, y] Var[y]^-1 Cov[y, u]
    mz = torch.cat([mean, mu], dim=-1)
    sz = torch.cat([torch.cat([cov, cxu], dim=-1), torch.cat([cxu.transpose(-1, -2), su], dim=-1)], dim=-2)
    sz = ensure_psd(0.5 * (sz + sz.transpose(-1, -2)))
    md, sd, czd = model.predict_moments(mz, sz)
    cxd = czd[..., :S, :]
    new_mean = mean + md
    new_cov = cov + sd + cxd + cxd.transpose(-1, -2)
    if process_noise is not None:
        new_cov = new_cov + torch.diag_embed(process_noise.to(cov.dtype).expand(mean.shape))
    return new_mean, ensure_psd(0.5 * (new_cov + new_cov.transpose(-1, -2)))


PSD_FLOOR = 1e-9
"""Smallest eigenvalue a propagated state covariance may have (state units squared)."""


def ensure_psd(cov: Tensor, floor: float = PSD_FLOOR) -> Tensor:
    """Lift a symmetric covariance so its smallest eigenvalue is at least ``floor``.

    Moment matching approximates the joint of ``(x_t, Delta)`` (the sin/cos features and the policy are
    chained linearly through their cross-covariances), so ``s + S + C + C^T`` can come out slightly
    indefinite, most often with little data. The lift adds ``max(0, floor - lambda_min) I`` with the shift
    computed outside the graph: gradients pass through ``cov`` unchanged (an eigen-decomposition in the
    graph would give infinite gradients at repeated eigenvalues).

    Args:
        cov: `... x S x S` symmetric matrices.
        floor: the eigenvalue floor.

    Returns:
        `... x S x S`, PSD with eigenvalues >= ``floor``.
    """
    with torch.no_grad():
        lam = torch.linalg.eigvalsh(cov)[..., 0]
        shift = (floor - lam).clamp_min(0.0)
        shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    if not bool((shift > 0).any()):
        return cov
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    return cov + shift[..., None, None] * eye


def rollout(
    policy: PolicyMoments,
    model: DynamicsModel,
    loss: ExpectedLoss,
    init_mean: Tensor,
    init_cov: Tensor,
    horizon: int,
    policy_noise: Tensor | None = None,
    process_noise: Tensor | None = None,
    exploration: float = 0.0,
    marginal_scale: Tensor | None = None,
) -> Rollout:
    """Predict ``horizon`` steps from ``N(init_mean, init_cov)`` and sum the expected losses.

    Args:
        policy: the policy being evaluated.
        model: the learned dynamics.
        loss: the task loss.
        init_mean: `... x S` initial-state mean.
        init_cov: `... x S x S` initial-state covariance.
        horizon: ``T`` control periods (> 0).
        policy_noise: `S` measurement-noise variances of the state the policy sees (see
            :func:`step_moments`); None: none.
        process_noise: `S` variances added to every predicted state difference (see :func:`step_moments`).
        exploration: ``b``, pilcoV0.9's ``cost.expl``: the objective adds ``b`` times each step's predicted
            standard deviation of the loss, so a negative ``b`` rewards predicted uncertainty (optimism:
            the search tries what the model is unsure of) and a positive one avoids it; 0 (pilco's
            default): the expected loss only. pilco adds it per width of a scale mixture; here it is the
            sd of the mixture's loss (the same for one width).
        marginal_scale: `S` variance factors (> 0) that recalibrate the predicted state marginals
            ``x_t, t >= 1``: each returned covariance is ``D s_t D`` with ``D = diag(sqrt(marginal_scale))``
            (the correlations kept), and the losses are those of the recalibrated marginals; the
            propagation itself is unchanged (the next step is taken from the model's own ``s_t``). For a
            model whose spread is measured too narrow on held-out data (Kuleshov et al. 2018; Malik et al.
            2019, calibrated model-based RL). None: the model's marginals.

    Returns:
        :class:`Rollout` (its ``objective`` carries the graph for autograd; its ``losses`` are the expected
        losses whatever ``exploration``).
    """
    if horizon <= 0:
        raise ValueError(f"horizon must be a positive number of control periods, got {horizon}")
    m, s = init_mean, init_cov
    means, covs = [m], [s]
    for _ in range(horizon):
        m, s = step_moments(policy, model, m, s, policy_noise, process_noise)
        means.append(m)
        covs.append(s)
    means_t, covs_t = torch.stack(means), torch.stack(covs)
    if marginal_scale is not None:
        d = torch.sqrt(marginal_scale.to(covs_t.dtype))
        scaled = covs_t[1:] * (d[:, None] * d[None, :])
        covs_t = torch.cat([covs_t[:1], scaled], dim=0)
    if exploration == 0.0:
        lt = loss.expected(means_t[1:], covs_t[1:])  # all T steps in one batched call
        return Rollout(lt.sum(0), means_t, covs_t, lt)
    lt, var = loss.moments(means_t[1:], covs_t[1:], variance=True)
    sd = torch.sqrt(var.clamp_min(1e-12))  # pilco skips the term where the variance is below 1e-12
    return Rollout(lt.sum(0) + exploration * sd.sum(0), means_t, covs_t, lt)
