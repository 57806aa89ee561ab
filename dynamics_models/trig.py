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
    m = mean[..., it]  # ... x A
    s = cov[..., it[:, None], it[None, :]]  # ... x A x A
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

    # V = inv(cov) Cov[x, features]: row i_k holds (E[e cos], -E[e sin]) of angle k, zero elsewhere
    Vblock = torch.stack([ec, -es], dim=-1).flatten(-2)  # ... x 2A
    V = sel * Vblock[..., None, :]  # ... x D x 2A
    C = cov @ V
    if return_v:
        return M, S, C, V
    return M, S, C
