"""Bounded squashing of commands (pilco ``gSat``) and exact sine moments of Gaussian inputs.

The squash maps an unbounded pre-command ``x`` into ``[low, high]``::

    u = centre + half_range * (9 sin x + sin 3x) / 8,
    centre = (high + low) / 2,  half_range = (high - low) / 2

``(9 sin x + sin 3x) / 8`` is monotone on ``[-pi/2, pi/2]`` with range ``[-1, 1]`` and flat at its ends, so
``u`` never leaves the bounds. Under a Gaussian ``x`` its mean, covariance and input-output covariance are
exact (they are sums of sines of linear maps of ``x``).

Cross-covariances are returned in two forms: plain ``Cov[x, u]`` and the *gain* ``V`` with
``Cov[x, u] = cov @ V``. By Stein's lemma ``V = E[du/dx]^T`` exactly for Gaussian ``x``, which lets a
chain of maps (state -> features -> pre-command -> command) pass cross-covariances on without inverting
any covariance.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from dynamics_models import _fused
from dynamics_models._shapes import broadcast_shapes


def sin_moments(
    mean: Tensor, cov: Tensor, A: Tensor, b: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of ``y = sin(A x + b)`` for ``x ~ N(mean, cov)``.

    Args:
        mean: `... x D` input mean.
        cov: `... x D x D` input covariance.
        A: `K x D` linear map (or `... x K x D`).
        b: `K` offsets in radians (default zeros).

    Returns:
        ``(M, S, V)``: mean `... x K`, covariance `... x K x K` and gain `... x D x K` with
        ``Cov[x, y] = cov @ V``.
    """
    mu = (A @ mean.unsqueeze(-1)).squeeze(-1)
    if b is not None:
        mu = mu + b
    v = A @ cov @ A.transpose(-1, -2)  # ... x K x K
    vd = torch.diagonal(v, dim1=-2, dim2=-1)  # ... x K
    damp = torch.exp(-0.5 * vd)
    M = damp * torch.sin(mu)
    a = -0.5 * (vd.unsqueeze(-1) + vd.unsqueeze(-2))
    diff = mu.unsqueeze(-1) - mu.unsqueeze(-2)
    summ = mu.unsqueeze(-1) + mu.unsqueeze(-2)
    S = 0.5 * (_exp_expm1(a, v) * torch.cos(diff) - _exp_expm1(a, -v) * torch.cos(summ))
    S = 0.5 * (S + S.transpose(-1, -2))
    V = A.transpose(-1, -2) * (damp * torch.cos(mu)).unsqueeze(-2)
    return M, S, V


def _exp_expm1(a: Tensor, v: Tensor) -> Tensor:
    """``exp(a) * expm1(v)`` without overflow for ``a + v <= 0`` (true here: ``|v_ij| <= -a_ij``).

    Small ``v`` keeps ``expm1``'s relative accuracy; large ``v`` (huge variances, where ``exp(a)`` underflows
    and ``expm1(v)`` overflows) uses ``exp(a + v) - exp(a)``. Both branches are finite everywhere, so
    gradients stay finite too.
    """
    big = v > 1.0
    return torch.where(big, torch.exp(a + v) - torch.exp(a), torch.exp(a) * torch.expm1(v.clamp(max=1.0)))


def _bounds(low: Tensor, high: Tensor) -> tuple[Tensor, Tensor]:
    return 0.5 * (high + low), 0.5 * (high - low)


def squash(x: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """Pointwise squash of pre-commands into ``[low, high]``.

    Args:
        x: `... x F` pre-commands (unbounded, dimensionless; ``±pi/2`` reaches the bounds).
        low: `F` lower command bounds (command units).
        high: `F` upper command bounds.

    Returns:
        `... x F` commands within the bounds.
    """
    centre, half = _bounds(low, high)
    return centre + half * (9.0 * torch.sin(x) + torch.sin(3.0 * x)) / 8.0


def squash_moments_gain(
    mean: Tensor, cov: Tensor, low: Tensor, high: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of :func:`squash` under ``x ~ N(mean, cov)``, cross term as a gain.

    Args:
        mean: `... x F` pre-command mean.
        cov: `... x F x F` pre-command covariance.
        low: `F` lower bounds.
        high: `F` upper bounds.

    Returns:
        ``(M, S, V)``: command mean `... x F`, covariance `... x F x F`, gain `... x F x F` with
        ``Cov[x, u] = cov @ V``.
    """
    F = mean.shape[-1]
    centre, half = _bounds(low.to(mean), high.to(mean))
    kern = _fused.kernel() if mean.device.type == "cpu" and F <= _fused.MAX_COMMANDS else None
    if kern is not None and not (centre.requires_grad or half.requires_grad):
        return _SquashMomentsFused.apply(mean, cov, centre.contiguous(), half.contiguous(), kern)
    eye = torch.eye(F, dtype=mean.dtype, device=mean.device)
    A = torch.cat([eye, 3.0 * eye], dim=0)  # 2F x F
    W = torch.cat([torch.diag(9.0 * half / 8.0), torch.diag(half / 8.0)], dim=1)  # F x 2F
    Ms, Ss, Vs = sin_moments(mean, cov, A)
    M = centre + (W @ Ms.unsqueeze(-1)).squeeze(-1)
    S = W @ Ss @ W.T
    S = 0.5 * (S + S.transpose(-1, -2))
    V = Vs @ W.T
    return M, S, V


def squash_moments(mean: Tensor, cov: Tensor, low: Tensor, high: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of :func:`squash` under ``x ~ N(mean, cov)`` (pilco ``gSat``).

    Args:
        mean: `... x F` pre-command mean.
        cov: `... x F x F` pre-command covariance.
        low: `F` lower bounds (command units).
        high: `F` upper bounds.

    Returns:
        ``(M, S, C)``: command mean `... x F`, covariance `... x F x F` and plain input-output covariance
        ``C = Cov[x, u]``, `... x F x F`.
    """
    M, S, V = squash_moments_gain(mean, cov, low, high)
    return M, S, cov @ V


class _SquashMomentsFused(torch.autograd.Function):
    """:func:`squash_moments_gain` computed by the C library (``sq_forward`` / ``sq_backward`` in
    ``dynamics_models/_qcontract.c``): the same formulas in one call each way (the torch path makes some
    90 ops forward and 170 backward). Values agree with it to round-off.

    Args (forward): mean `... x F`, cov `... x F x F`, centre and half `F` (fixed), kern the loaded
    :class:`dynamics_models._fused.Kernel`.
    """

    @staticmethod
    def forward(ctx, mean, cov, centre, half, kern):  # type: ignore[override]
        batch = broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
        F = mean.shape[-1]
        mb = mean.detach().expand(batch + (F,)).reshape(-1, F).contiguous()
        cb = cov.detach().expand(batch + (F, F)).reshape(-1, F, F).contiguous()
        M, S, V = kern.squash_moments(mb, cb, centre, half)
        if any(ctx.needs_input_grad):
            ctx.save_for_backward(mb, cb, half)
            ctx.kern, ctx.shapes = kern, (batch, mean.shape, cov.shape)
        return M.view(batch + (F,)), S.view(batch + (F, F)), V.view(batch + (F, F))

    @staticmethod
    @once_differentiable
    def backward(ctx, gM, gS, gV):  # type: ignore[override]
        mb, cb, half = ctx.saved_tensors
        batch, mean_shape, cov_shape = ctx.shapes
        N, F = mb.shape

        def flat(g: Tensor | None, tail: tuple[int, ...]) -> Tensor | None:
            return None if g is None else g.expand(batch + tail).reshape((N,) + tail).contiguous()

        g_mean, g_cov = ctx.kern.squash_moments_backward(
            mb, cb, half, flat(gM, (F,)), flat(gS, (F, F)), flat(gV, (F, F)))
        need_mean, need_cov = ctx.needs_input_grad[:2]
        g_mean = g_mean.view(batch + mean_shape[-1:]).sum_to_size(mean_shape) if need_mean else None
        g_cov = g_cov.view(batch + cov_shape[-2:]).sum_to_size(cov_shape) if need_cov else None
        return g_mean, g_cov, None, None, None
