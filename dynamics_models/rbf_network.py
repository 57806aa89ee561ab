"""Moments of an RBF network whose outputs share one set of basis functions, at a Gaussian input.

The network ``f(x) = sum_i w_i exp(-|(x - c_i) / ell|² / 2)`` (`F` outputs, weights ``w_i`` `F`, one
lengthscale vector ``ell`` for every output) is the paper's RBF policy (eq. 2-3). It is a special case of
:meth:`dynamics_models.GPMomentMatcher.from_beta` (all outputs with the same lengthscales), where every
output pair has the same ``m x m`` matrix ``Q``; this module forms it once instead of once per pair
(``F (F + 1) / 2`` times), with the same centred, cancellation-free formulas:

    q_i   = |B|^-1/2 exp(-1/2 zeta_i' (cov + Lambda)^-1 zeta_i),    B = Lambda^-1/2 cov Lambda^-1/2 + I
    M     = W' 1,                                                    W = q ∘ w   (m x F)
    S     = W' expm1(Delta) W + jitter I,                            Q_ij = q_i q_j exp(Delta_ij)
    C     = cov V,   V = (cov + Lambda)^-1 zeta' W   (inv(cov) Cov[x, f], computed without inverting cov)

with ``Delta_ij = e_i + e_j + u_i' T u_j`` symmetric (``u = zeta / ell²``, ``T = R^-1 cov`` in the
symmetric form ``P^-1/2 (A + I)^-1 A P^-1/2``, ``P = 2 Lambda^-1``, ``A = P^1/2 cov P^1/2``). Everything is
float64 torch, differentiable by autograd, batched over leading dimensions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dynamics_models.moment_match import _EXPONENT_MAX, MEAN_ONLY_JITTER, solve_i_plus

__all__ = ["shared_rbf_moments"]


def shared_rbf_moments(
    centres: Tensor,
    weights: Tensor,
    lengthscales: Tensor,
    mean: Tensor,
    cov: Tensor,
    *,
    diag_jitter: float = MEAN_ONLY_JITTER,
) -> tuple[Tensor, Tensor, Tensor]:
    """Mean, covariance and input-output gain of the shared-width RBF network at ``x ~ N(mean, cov)``.

    Equal (to round-off) to ``GPMomentMatcher.from_beta(centres, weights, lengthscales.expand(F, D),
    ones(F), diag_jitter=diag_jitter)(mean, cov, return_v=True)`` with its ``C`` dropped.

    Args:
        centres: `... x m x D` basis-function centres (units of ``x``).
        weights: `... x m x F` output weights (units of ``f``).
        lengthscales: `... x D` widths shared by all outputs, > 0 (units of ``x``).
        mean: `... x D` input mean; cov: `... x D x D` symmetric PSD input covariance (may be singular).
        diag_jitter: added to every diagonal entry of ``S`` (pilco ``gp2``: ``1e-6``; 0 for the exact
            moments).

    Returns:
        ``M`` `... x F`, ``S`` `... x F x F` (symmetric), ``V`` `... x D x F` with ``Cov[x, f(x)] = cov V``.
    """
    iell = 1.0 / lengthscales  # ... x D
    zeta = centres - mean[..., None, :]  # ... x m x D
    inn = zeta * iell[..., None, :]  # zeta / ell
    Amat = iell[..., :, None] * cov * iell[..., None, :]  # Lambda^-1/2 cov Lambda^-1/2
    tT, logdet_b = solve_i_plus(Amat, inn.transpose(-1, -2))
    t = tT.transpose(-1, -2)  # inn B^-1, ... x m x D
    q = torch.exp(-0.5 * logdet_b[..., None] - 0.5 * (inn * t).sum(-1))  # ... x m
    W = q[..., :, None] * weights  # ... x m x F
    M = W.sum(-2)
    V = (t * iell[..., None, :]).transpose(-1, -2) @ W  # (cov + Lambda)^-1 zeta' W, ... x D x F
    g = 0.5 * (t * (inn @ Amat)).sum(-1)  # zeta' (Lambda^-1 - (cov + Lambda)^-1) zeta / 2, ... x m
    # the one pair (every output has the same lengthscales): Delta_ij = e_i + e_j + u_i' T u_j
    sq = (2.0**0.5) * iell  # P^1/2
    A2 = sq[..., :, None] * cov * sq[..., None, :]
    Tm, logdet_r = solve_i_plus(A2, A2)  # (A + I)^-1 A
    T = (Tm + Tm.transpose(-1, -2)) / (2.0 * sq[..., :, None] * sq[..., None, :])  # R^-1 cov, symmetric
    half_const = 0.5 * logdet_b - 0.25 * logdet_r
    u = inn * iell[..., None, :]  # zeta / ell²
    uT = u @ T
    e = 0.5 * (uT * u).sum(-1) - g + half_const[..., None]  # ... x m
    delta = e[..., :, None] + e[..., None, :] + uT @ u.transpose(-1, -2)  # ... x m x m
    # exponents past the cap (far centres, whose q underflows) are clamped with a zero slope, as in
    # moment_match: expm1 would overflow to inf and inf * 0 make S NaN
    S = W.transpose(-1, -2) @ torch.expm1(delta.clamp(max=_EXPONENT_MAX)) @ W
    S = 0.5 * (S + S.transpose(-1, -2))
    if diag_jitter:
        S = S + diag_jitter * torch.eye(S.shape[-1], dtype=S.dtype, device=S.device)
    return M, S, V
