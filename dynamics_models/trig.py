"""Exact moments of ``[sin, cos]`` of Gaussian angles (pilcoV0.9 ``gTrig``).

For ``x ~ N(mean, cov)`` and angle entries ``i_1 .. i_A`` the features are laid out interleaved, as pilco
does: ``[e_1 sin x_{i_1}, e_1 cos x_{i_1}, e_2 sin x_{i_2}, e_2 cos x_{i_2}, ...]`` (``e`` an optional
amplitude per angle, default 1). Their mean and covariance follow from
``E[exp(i (a' x))] = exp(i a' mean - a' cov a / 2)`` and the product-to-sum identities; their covariance with
``x`` from Stein's lemma, ``Cov[x, g(x)] = cov E[grad g(x)]``. All results are exact.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from dynamics_models import _fused
from dynamics_models._shapes import broadcast_shapes
from dynamics_models.moment_match import _to_tensor, validate_gaussian

__all__ = ["trig_moments"]


@functools.lru_cache(maxsize=64)
def _layout(idx: tuple[int, ...], D: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """Angle indices as a device tensor and the `D x 2A` 0/1 selector of the angle rows of ``V``."""
    it = torch.tensor(idx, dtype=torch.long, device=device)
    sel = torch.zeros(D, 2 * len(idx), dtype=torch.float64, device=device)
    sel[it.repeat_interleave(2), torch.arange(2 * len(idx), device=device)] = 1.0
    return it, sel


def trig_moments(
    mean: Any,
    cov: Any,
    angle_indices: Sequence[int],
    *,
    scale: Any | None = None,
    return_v: bool = False,
    validate: bool = True,
) -> tuple[Tensor, Tensor, Tensor] | tuple[Tensor, Tensor, Tensor, Tensor]:
    """Moments of the sin/cos features of the angle entries of a Gaussian vector.

    Args:
        mean: `... x D` mean of ``x`` (angles in radians).
        cov: `... x D x D` covariance of ``x`` (symmetric positive semi-definite).
        angle_indices: the ``A`` entries of ``x`` that are angles (distinct, in ``0..D-1``).
        scale: optional `A` amplitudes ``e`` (e.g. a pendulum length in metres); default 1.
        return_v: also return ``V = inv(cov) @ C`` (pilco's convention), computed without inverting ``cov``
            (``V`` is ``e cos`` / ``-e sin`` means on the angle rows, zero elsewhere), for chaining
            ``Cov[y, g(x)] = Cov[y, x] V``.
        validate: check the Gaussian (shapes, finiteness, PSD).

    Returns:
        ``M`` `... x 2A` feature means; ``S`` `... x 2A x 2A` feature covariance; ``C`` `... x D x 2A`
        ``Cov[x, features]`` (plain covariance); and ``V`` `... x D x 2A` when ``return_v``.

    Raises:
        DataError: invalid Gaussian or angle indices.
    """
    from sim.errors import DataError

    if validate:
        if not isinstance(mean, Tensor) or mean.ndim < 1:
            mean = _to_tensor(mean, "mean")
        mean, cov = validate_gaussian(mean, cov, mean.shape[-1])
    else:
        mean, cov = _to_tensor(mean, "mean"), _to_tensor(cov, "cov")
    D = mean.shape[-1]
    idx = [int(i) for i in angle_indices]
    if len(set(idx)) != len(idx) or any(not 0 <= i < D for i in idx):
        raise DataError(f"angle_indices {list(angle_indices)} must be distinct entries of 0..{D - 1}")
    A = len(idx)
    e = torch.ones(A, dtype=mean.dtype, device=mean.device) if scale is None else _to_tensor(scale, "scale")
    if e.shape != (A,):
        raise DataError(f"scale has shape {tuple(e.shape)}; expected ({A},) for {A} angles")
    it, sel = _layout(tuple(idx), D, mean.device)
    kern = _fused.kernel() if mean.device.type == "cpu" and 0 < A <= _fused.MAX_ANGLES else None
    if e.requires_grad:  # amplitudes being differentiated: autograd through the formulas
        M, S, Vblock = _trig_parts(mean[..., it], cov[..., it[:, None], it[None, :]], e)[:3]
    elif kern is not None:
        M, S, Vblock = _TrigMomentsFused.apply(mean, cov, it, e.contiguous(), kern)
    else:
        M, S, Vblock = _TrigMoments.apply(mean, cov, it, e)
    V = sel * Vblock[..., None, :]  # ... x D x 2A: row i_k holds (E[e cos], -E[e sin]) of angle k
    C = cov @ V
    if return_v:
        return M, S, C, V
    return M, S, C


def _trig_parts(m: Tensor, s: Tensor, e: Tensor) -> tuple[Tensor, ...]:
    """``M`` `... x 2A`, ``S`` `... x 2A x 2A` and the angle rows of ``V`` (`... x 2A`) from the angles'
    mean ``m`` `... x A` and covariance ``s`` `... x A x A` (torch ops: differentiable by autograd),
    followed by the intermediates :class:`_TrigMoments` keeps for its backward pass."""
    A = m.shape[-1]
    v = torch.diagonal(s, dim1=-2, dim2=-1)  # ... x A
    damp = torch.exp(-0.5 * v)
    es, ec = e * damp * torch.sin(m), e * damp * torch.cos(m)  # E[e sin], E[e cos]
    M = torch.stack([es, ec], dim=-1).flatten(-2)  # interleaved

    # E[cos(x_i -+ x_j)], E[sin(x_i -+ x_j)]
    vi, vj = v[..., :, None], v[..., None, :]
    mi, mj = m[..., :, None], m[..., None, :]
    dm = torch.exp(-0.5 * (vi + vj - 2.0 * s))  # damping of x_i - x_j
    dp = torch.exp(-0.5 * (vi + vj + 2.0 * s))  # damping of x_i + x_j
    cmin, cplus = dm * torch.cos(mi - mj), dp * torch.cos(mi + mj)
    smin, splus = dm * torch.sin(mi - mj), dp * torch.sin(mi + mj)
    ee = e[:, None] * e[None, :]
    ss = 0.5 * ee * (cmin - cplus) - es[..., :, None] * es[..., None, :]  # Cov[sin_i, sin_j]
    cc = 0.5 * ee * (cmin + cplus) - ec[..., :, None] * ec[..., None, :]  # Cov[cos_i, cos_j]
    sc = 0.5 * ee * (splus + smin) - es[..., :, None] * ec[..., None, :]  # Cov[sin_i, cos_j]
    # interleave into ... x 2A x 2A: rows (i, sin|cos), cols (j, sin|cos)
    top = torch.stack([ss, sc], dim=-1)  # rows sin_i: ... x A x A x 2
    bot = torch.stack([sc.transpose(-1, -2), cc], dim=-1)  # rows cos_i
    S = torch.stack([top, bot], dim=-3)  # ... x A x 2 x A x 2
    S = S.reshape(S.shape[:-4] + (2 * A, 2 * A))
    S = 0.5 * (S + S.transpose(-1, -2))
    Vblock = torch.stack([ec, -es], dim=-1).flatten(-2)  # ... x 2A
    return M, S, Vblock, es, ec, dm, dp, cmin, cplus, smin, splus, ee


class _TrigMoments(torch.autograd.Function):
    """``(M, S, V rows)`` of :func:`_trig_parts` from the full ``mean``/``cov``, with a closed-form backward.

    With ``G_ss``, ``G_cc`` and ``G_sc`` the blocks of the symmetrised ``dL/dS``:

        G_cmin = ee (G_ss + G_cc) / 2,  G_cplus = ee (G_cc - G_ss) / 2,  G_splus = G_smin = ee G_sc / 2
        G_es = g_M,sin - g_V,sin - (G_ss + G_ss') es - G_sc ec,  G_ec = g_M,cos + g_V,cos - (G_cc + G_cc') ec
               - G_sc' es
        c-/s-terms ``d (cos, sin)(m_i -+ m_j)`` give the mean through ``-+`` and the covariance through the
        dampings ``d = exp(-(v_i + v_j -+ 2 s_ij) / 2)``; ``es``, ``ec`` through ``m`` and ``v``.

    Autograd through the formulas takes some 90 ops forward and 130 backward per call; this takes about
    30 in the backward pass and keeps no graph.

    Args (forward): mean `... x D`, cov `... x D x D`, it `A` angle indices, e `A` amplitudes (fixed).
    """

    @staticmethod
    def forward(ctx, mean, cov, it, e):  # type: ignore[override]
        m, s = mean[..., it], cov[..., it[:, None], it[None, :]]
        parts = _trig_parts(m, s, e)
        if any(ctx.needs_input_grad):
            ctx.save_for_backward(it, m, *parts[3:])
            ctx.shapes = (mean.shape, cov.shape)
        return parts[:3]

    @staticmethod
    @once_differentiable
    def backward(ctx, gM, gS, gVb):  # type: ignore[override]
        it, m, es, ec, dm, dp, cmin, cplus, smin, splus, ee = ctx.saved_tensors
        A = m.shape[-1]
        batch = broadcast_shapes(m.shape[:-1], dm.shape[:-2])
        zA = m.new_zeros(batch + (A,))  # the gradients below are built out of place: one zero serves all
        g_es, g_ec = zA, zA
        if gM is not None:
            g_es = g_es + gM[..., 0::2]
            g_ec = g_ec + gM[..., 1::2]
        if gVb is not None:  # V rows: (ec, -es)
            g_ec = g_ec + gVb[..., 0::2]
            g_es = g_es - gVb[..., 1::2]
        g_s = m.new_zeros(batch + (A, A))
        g_m = zA
        if gS is not None:
            G = 0.5 * (gS + gS.transpose(-1, -2))
            G = G.reshape(batch + (A, 2, A, 2))
            Gss, Gsc = G[..., :, 0, :, 0], G[..., :, 0, :, 1] + G[..., :, 1, :, 0].transpose(-1, -2)
            Gcc = G[..., :, 1, :, 1]
            g_es = g_es - ((Gss + Gss.transpose(-1, -2)) @ es[..., None]).squeeze(-1) - (
                Gsc @ ec[..., None]).squeeze(-1)
            g_ec = g_ec - ((Gcc + Gcc.transpose(-1, -2)) @ ec[..., None]).squeeze(-1) - (
                Gsc.transpose(-1, -2) @ es[..., None]).squeeze(-1)
            g_cmin, g_cplus, g_sin = 0.5 * ee * (Gss + Gcc), 0.5 * ee * (Gcc - Gss), 0.5 * ee * Gsc
            # cmin = dm cos(m_i - m_j), smin = dm sin(m_i - m_j); likewise + with dp
            g_dif = g_sin * cmin - g_cmin * smin  # d / d (m_i - m_j)
            g_sum = g_sin * cplus - g_cplus * splus  # d / d (m_i + m_j)
            g_m = g_m + (g_dif + g_sum).sum(-1) + (g_sum - g_dif).sum(-2)
            gdm = (g_cmin * cmin + g_sin * smin)  # g_dm * dm (cmin = dm cos, smin = dm sin)
            gdp = (g_cplus * cplus + g_sin * splus)
            g_s = g_s + gdm - gdp  # d dm / d s_ij = dm, d dp / d s_ij = -dp
            g_v = -0.5 * ((gdm + gdp).sum(-1) + (gdm + gdp).sum(-2))
        else:
            g_v = zA
        # es = e exp(-v/2) sin m, ec = e exp(-v/2) cos m
        g_m = g_m + g_es * ec - g_ec * es
        g_v = g_v - 0.5 * (g_es * es + g_ec * ec)
        g_s = g_s + torch.diag_embed(g_v)
        mean_shape, cov_shape = ctx.shapes
        g_mean = g_cov = None
        if ctx.needs_input_grad[0]:
            g_mean = m.new_zeros(batch + mean_shape[-1:])
            g_mean[..., it] = g_m
            g_mean = g_mean.sum_to_size(mean_shape)
        if ctx.needs_input_grad[1]:
            g_cov = m.new_zeros(batch + cov_shape[-2:])
            g_cov[..., it[:, None], it[None, :]] = g_s
            g_cov = g_cov.sum_to_size(cov_shape)
        return g_mean, g_cov, None, None


class _TrigMomentsFused(torch.autograd.Function):
    """:class:`_TrigMoments` computed by the C library (``tm_forward`` / ``tm_backward`` in
    ``_qcontract.c``): the same formulas, one call each way instead of some 90 torch ops forward and 60
    backward. Values agree with the torch path to round-off (libm's ``exp``, ``sin`` and ``cos``).

    Args (forward): mean `... x D`, cov `... x D x D`, it `A` angle indices, e `A` amplitudes (fixed),
    kern the loaded :class:`dynamics_models._fused.Kernel`.
    """

    @staticmethod
    def forward(ctx, mean, cov, it, e, kern):  # type: ignore[override]
        batch = broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
        D, A = mean.shape[-1], it.shape[0]
        mb = mean.detach().expand(batch + (D,)).reshape(-1, D).contiguous()
        cb = cov.detach().expand(batch + (D, D)).reshape(-1, D, D).contiguous()
        M, S, Vb = kern.trig_moments(mb, cb, it, e)
        if any(ctx.needs_input_grad):
            ctx.save_for_backward(mb, cb, it, e)
            ctx.kern, ctx.shapes = kern, (batch, mean.shape, cov.shape)
        return M.view(batch + (2 * A,)), S.view(batch + (2 * A, 2 * A)), Vb.view(batch + (2 * A,))

    @staticmethod
    @once_differentiable
    def backward(ctx, gM, gS, gVb):  # type: ignore[override]
        mb, cb, it, e = ctx.saved_tensors
        batch, mean_shape, cov_shape = ctx.shapes
        N, W = mb.shape[0], 2 * it.shape[0]

        def flat(g: Tensor | None, tail: tuple[int, ...]) -> Tensor | None:
            return None if g is None else g.expand(batch + tail).reshape((N,) + tail).contiguous()

        g_mean, g_cov = ctx.kern.trig_moments_backward(
            mb, cb, it, e, flat(gM, (W,)), flat(gS, (W, W)), flat(gVb, (W,)))
        need_mean, need_cov = ctx.needs_input_grad[:2]
        g_mean = g_mean.view(batch + mean_shape[-1:]).sum_to_size(mean_shape) if need_mean else None
        g_cov = g_cov.view(batch + cov_shape[-2:]).sum_to_size(cov_shape) if need_cov else None
        return g_mean, g_cov, None, None, None
