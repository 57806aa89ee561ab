"""Exact moment matching of Gaussian-process predictions at Gaussian inputs (PILCO).

For ``E`` independent GPs with ARD squared-exponential kernels

    k_a(x, x') = sf2_a * exp(-1/2 * sum_d (x_d - x'_d)**2 / ell_ad**2),

and a Gaussian input ``x ~ N(mean, cov)``, this module returns the first two moments of the prediction
``f(x)`` and the input–output cross-covariance, computed in closed form exactly as pilcoV0.9 does
(``gp0.m`` exact GP, ``gp1.m`` FITC sparse GP, ``gp2.m`` mean-only / RBF network):

- ``M (... x E)``: ``E_x[E_f[f(x)]]``;
- ``S (... x E x E)``: ``Cov_{x,f}[f(x)]``, the *full* output covariance. With model uncertainty its diagonal
  also holds ``E_x[Var_f[f_a(x)]]`` (the GP's own uncertainty, *without* the observation noise
  ``noise_var``); without it (mean-only) ``1e-6`` is added to every diagonal entry (pilco ``gp2``);
- ``C (... x D x E)``: ``Cov[x, f(x)]``, the *plain* covariance. pilcoV0.9 returns ``inv(cov) @ C`` instead;
  multiply our ``C`` by ``inv(cov)`` on the left if you need its convention.

Notation (Deisenroth's thesis, eq. 2.3x): with ``zeta_i = c_i - mean`` (``c_i`` the centres, i.e. training
inputs or FITC pseudo-inputs), ``Lambda_a = diag(ell_a**2)``, ``B_a = Lambda_a^-1/2 cov Lambda_a^-1/2 + I``:

    M_a   = sf2_a |B_a|^-1/2 sum_i beta_ia exp(-1/2 zeta_i' (cov + Lambda_a)^-1 zeta_i)
    Q_ab  = ∫ k_a(x, c_i) k_b(x, c_j) N(x | mean, cov) dx                                  (an n x n matrix)
          = exp(log sf2_a + log sf2_b - |zeta_i/ell_a|²/2 - |zeta_j/ell_b|²/2 + z_ij' R_ab^-1 cov z_ij / 2)
            / sqrt|R_ab|,
    z_ij  = Lambda_a^-1 zeta_i + Lambda_b^-1 zeta_j,   R_ab = cov (Lambda_a^-1 + Lambda_b^-1) + I
    S_ab  = beta_a' Q_ab beta_b - M_a M_b + delta_ab (sf2_a - tr(iK_a Q_aa))   (model uncertainty)

``Q_ab`` is formed with the log-sum trick from the ``n x D`` scaled inputs and one ``D x D`` quadratic form
per output pair (never an ``E x E x n x n x D`` array), as one augmented matmul per pair, and contracted
with ``beta`` and the ``iK`` trace in one custom autograd function whose backward pass recomputes the
``n x n`` matrices instead of storing them: memory is ``O(p n² + E n D)`` per input for ``p`` the pairs
of one cache-sized tile (at most a memory budget), ``O(E² n D)`` for the graph of a rollout step, and
only the upper triangle ``a <= b`` of pairs is evaluated. When the centres and lengthscales are fixed
(the dynamics GP during policy search) the gradient with respect to the input distribution needs only a
few sums over each ``n x n`` matrix, which the C kernel forms in the same pass as the value
(:class:`_PairContract`); there is then no backward pass over the ``n x n`` matrices at all, and the
graph holds ``O(E² (n + D²))`` per step. ``R_ab^-1 cov`` is
evaluated in the symmetric, well-conditioned form ``P^-1/2 (A + I)^-1 A P^-1/2`` with
``P = Lambda_a^-1 + Lambda_b^-1`` and ``A = P^1/2 cov P^1/2`` (so ``cov`` may be singular, even zero).

Everything is float64 torch and differentiable by autograd with respect to every argument (inputs, targets,
hyperparameters, pseudo-inputs, mean and covariance). Leading batch dimensions of ``mean``/``cov`` (restarts,
several start states) are evaluated in one pass; model arguments may carry leading batch dimensions too,
broadcast against them.

Numerics follow pilcoV0.9: no jitter on ``K + noise_var I`` unless its Cholesky fails (then adaptive jitter,
then :class:`~sim.errors.ModelFittingError`); FITC adds an absolute ``1e-6`` ridge to ``K_mm`` everywhere it
appears; the mean-only variant adds ``1e-6`` to every diagonal entry of ``S``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from dynamics_models import _fused
from dynamics_models._shapes import broadcast_shapes
from sim.errors import DataError, ModelFittingError

__all__ = [
    "FITC_RIDGE",
    "MEAN_ONLY_JITTER",
    "GPMomentMatcher",
    "moment_match",
    "moment_match_from_beta",
    "robust_cholesky",
]

FITC_RIDGE = 1e-6
"""Absolute ridge added to ``K_mm`` in the FITC approximation (pilcoV0.9 ``gp1.m``/``fitc.m``)."""

MEAN_ONLY_JITTER = 1e-6
"""Added to every diagonal entry of ``S`` by the mean-only variant (pilcoV0.9 ``gp2.m``)."""

_JITTER_START = 1e-9
_JITTER_STOP = 1e-3
_PAIR_BUDGET = 2**22  # float64 entries of one chunk of Q matrices (32 MiB)
_TILE_ENTRIES = 2**17  # float64 entries of Q matrices processed together (1 MiB: stays in the L2 cache)
_CAP_CHECK_ENTRIES = 2**15  # below this many Q entries in all, every tile is clamped (no bound check)


# ----------------------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------------------
def _to_tensor(value: Any, name: str, device: torch.device | None = None) -> Tensor:
    """Return ``value`` as float64 tensor (numpy/lists converted; float32 tensors upcast with a warning)."""
    if isinstance(value, Tensor):
        if value.dtype != torch.float64:
            if not value.dtype.is_floating_point and value.dtype not in (torch.int32, torch.int64):
                raise DataError(f"{name} has dtype {value.dtype}; expected a float64 tensor")
            warnings.warn(
                f"{name} has dtype {value.dtype}; converting to float64 (PILCO moment matching needs double "
                "precision)",
                stacklevel=3,
            )
            value = value.to(torch.float64)
        return value
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{name} could not be read as a float64 array: {exc}") from None
    return torch.as_tensor(arr, dtype=torch.float64, device=device)


def _first_device(*values: Any) -> torch.device | None:
    for v in values:
        if isinstance(v, Tensor):
            return v.device
    return None


def _check_finite(t: Tensor, name: str) -> None:
    if not bool(torch.isfinite(t).all()):
        bad = torch.nonzero(~torch.isfinite(t.detach()))[0].tolist()
        raise DataError(
            f"{name} has a non-finite entry at index {tuple(bad)} (value {t.detach()[tuple(bad)]})"
        )


def _broadcast(shapes: dict[str, torch.Size]) -> torch.Size:
    try:
        return broadcast_shapes(*shapes.values())
    except RuntimeError:
        desc = ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items())
        raise DataError(f"leading batch dimensions do not broadcast: {desc}") from None


def _sqdist(a: Tensor, b: Tensor) -> Tensor:
    """Squared distances between rows, ``... x n x D`` and ``... x m x D`` → ``... x n x m`` (clamped ≥ 0)."""
    d = (a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :] - 2.0 * (a @ b.transpose(-1, -2))
    return d.clamp_min(0.0)


def robust_cholesky(A: Tensor, *, what: str) -> Tensor:
    """Lower Cholesky factor of the SPD batch ``A`` (``... x n x n``), adding jitter only where it fails.

    Follows pilcoV0.9 in adding nothing when the factorisation succeeds. Where it fails, a diagonal jitter
    of ``1e-9, 1e-8, ..., 1e-3`` times the mean diagonal of that matrix is tried in turn (only on the failing
    batch members), with a warning naming the jitter used.

    Args:
        A: `... x n x n` symmetric positive (semi-)definite matrices.
        what: a description of the matrix for messages, e.g. ``"exact GP K + noise_var I (n = 40, D = 3)"``.

    Returns:
        `... x n x n` lower-triangular factor ``L`` with ``L L' = A (+ jitter I)``.

    Raises:
        ModelFittingError: when the factorisation fails even with the largest jitter.
    """
    L, info = torch.linalg.cholesky_ex(A)
    if not bool((info != 0).any()):
        return L
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    scale = A.detach().diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(torch.finfo(A.dtype).tiny)
    jitter = _JITTER_START
    failed = info != 0
    while jitter <= _JITTER_STOP * 1.0001:
        add = torch.where(failed, scale * jitter, torch.zeros_like(scale))
        L, info = torch.linalg.cholesky_ex(A + add[..., None, None] * eye)
        if not bool((info != 0).any()):
            warnings.warn(
                f"Cholesky of {what} failed; succeeded after adding jitter {jitter:.0e} x mean diagonal to "
                f"{int(failed.sum())} of {failed.numel()} matrices",
                RuntimeWarning,
                stacklevel=2,
            )
            return L
        jitter *= 10.0
    raise ModelFittingError(
        f"Cholesky of {what} failed even with jitter {_JITTER_STOP:.0e} x mean diagonal "
        f"({int((info != 0).sum())} of {info.numel()} matrices of size {A.shape[-1]} x {A.shape[-1]}). "
        "Usual causes: duplicate inputs with (near-)zero noise variance, or a huge signal-to-noise "
        "ratio; raise the noise floor or remove duplicates."
    )


def validate_gaussian(
    mean: Any, cov: Any, dim: int, *, psd_tol: float = 1e-6, device: torch.device | None = None
) -> tuple[Tensor, Tensor]:
    """Check a Gaussian input and return it as float64 tensors with ``cov`` symmetrised.

    Args:
        mean: `... x D` means.
        cov: `... x D x D` covariances (same leading dims as ``mean``).
        dim: the expected ``D``.
        psd_tol: relative tolerance: ``cov`` is accepted when ``cov + psd_tol * max(diag(cov)) I`` has a
            Cholesky factor, i.e. eigenvalues down to about ``-psd_tol * max variance`` pass (round-off in
            propagated covariances); zero variances (``cov = 0``) are allowed, as in pilco.

    Returns:
        ``(mean, cov)`` as float64 tensors, ``cov`` replaced by ``(cov + cov') / 2``.

    Raises:
        DataError: on shape mismatch, non-finite entries, asymmetric or clearly indefinite ``cov``.
    """
    device = device or _first_device(mean, cov)
    mean = _to_tensor(mean, "mean", device)
    cov = _to_tensor(cov, "cov", device)
    if mean.ndim < 1 or mean.shape[-1] != dim:
        raise DataError(
            f"mean has shape {tuple(mean.shape)}; expected (..., {dim}) for a {dim}-D model input"
        )
    if cov.shape != mean.shape + (dim,):
        raise DataError(
            f"cov has shape {tuple(cov.shape)}; expected {tuple(mean.shape) + (dim,)} to match mean "
            f"{tuple(mean.shape)}"
        )
    _check_finite(mean, "mean")
    _check_finite(cov, "cov")
    with torch.no_grad():
        c = cov.detach()
        scale = c.abs().amax(dim=(-1, -2))
        asym = (c - c.transpose(-1, -2)).abs().amax(dim=(-1, -2))
        bad = asym > 1e-8 * scale + 1e-300
        if bool(bad.any()):
            idx = tuple(torch.nonzero(bad)[0].tolist())
            raise DataError(
                f"cov{list(idx) if idx else ''} is not symmetric (max |cov - cov'| = {float(asym[idx]):.3g}, "
                f"max |cov| = {float(scale[idx]):.3g}); pass (cov + cov') / 2"
            )
        diag_max = c.diagonal(dim1=-2, dim2=-1).amax(-1).clamp_min(0.0)
        eye = torch.eye(dim, dtype=c.dtype, device=c.device)
        _, info = torch.linalg.cholesky_ex(c + (psd_tol * diag_max + 1e-300)[..., None, None] * eye)
        if bool((info != 0).any()):
            idx = tuple(torch.nonzero(info != 0)[0].tolist())
            lam = float(torch.linalg.eigvalsh(c[idx]).min())
            where = f" (batch index {list(idx)})" if idx else ""
            raise DataError(
                f"cov{where} is not positive semi-definite: smallest eigenvalue {lam:.3g} with largest "
                f"variance {float(diag_max[idx]):.3g}; an input covariance must be symmetric PSD"
            )
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


# ----------------------------------------------------------------------------------------------------------
# the moment-matching core
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Pairs:
    """Output pairs ``(a, b)``, ``a <= b``, diagonal first (``k < E`` is ``(k, k)``), as device tensors.

    Attributes:
        ia, ib: `P` first / second output of each pair, ``P = E (E + 1) / 2``.
        ia_off, ib_off: the off-diagonal part (``ia[E:]``, ``ib[E:]``).
        sym: `E x E` pair index of ``(a, b)`` and ``(b, a)`` (a gather writes the symmetric ``S``).
    """

    ia: Tensor
    ib: Tensor
    ia_off: Tensor
    ib_off: Tensor
    sym: Tensor


@functools.lru_cache(maxsize=64)
def _pairs(E: int, device: torch.device) -> _Pairs:
    iu = torch.triu_indices(E, E, offset=1)
    diag = torch.arange(E)
    ia = torch.cat([diag, iu[0]])
    ib = torch.cat([diag, iu[1]])
    sym = torch.empty(E, E, dtype=torch.long)
    k = torch.arange(len(ia))
    sym[ia, ib] = k
    sym[ib, ia] = k
    to = functools.partial(torch.Tensor.to, device=device)
    return _Pairs(to(ia), to(ib), to(iu[0]), to(iu[1]), to(sym))


@functools.lru_cache(maxsize=16)
def _eye(D: int, device: torch.device) -> Tensor:
    return torch.eye(D, dtype=torch.float64, device=device)


@dataclass
class _Uncertainty:
    """Model-uncertainty data for a group of outputs (one GP): ``q' iK q = sum_k s_k |F_k^-1 q|²``.

    Attributes:
        outputs: the ``Eu`` output indices of the group.
        m: number of centres of the group (its first ``m`` centres; the rest is zero-weight padding).
        iK: `bm x Eu x m x m` matrices of the variance term (exact: ``(K + sn2 I)^-1``; FITC:
            ``K_mm^-1 - Q_M^-1``).
        factors: ``(F, s)`` pairs, ``F`` `bm x Eu x m x m` lower triangular and ``s`` `bm x Eu` scales, with
            ``iK = sum_k s_k (F_k F_k')^-1``.
    """

    outputs: list[int]
    m: int
    iK: Tensor
    factors: list[tuple[Tensor, Tensor]]
    outs: Tensor | None = None  # ``outputs`` as a device tensor (set by ``GPMomentMatcher._set_state``)
    full: bool = False  # the group covers all outputs and all centres, in order (no indexing needed)


def _logdet_i_plus(A: Tensor, L: Tensor) -> Tensor:
    """``log det(I + A)`` for PSD ``A`` (`... x D x D`) from ``L = chol(I + A)``, accurate for tiny ``A``.

    ``L_ii² = 1 + delta_i`` with ``delta_i = A_ii - sum_{k<i} L_ik²`` (the Schur complements, ``>= 0`` for PSD
    ``A``); ``delta_i`` is formed from ``A`` and the off-diagonal of ``L`` (both of the scale of ``A``), never
    as ``L_ii² - 1``, so ``sum log1p(delta_i)`` keeps full relative accuracy as ``A -> 0``, as the
    eigenvalue form ``sum log1p(lambda_i)`` does, at the cost of one elementwise pass.
    """
    off = L.tril(-1)
    delta = A.diagonal(dim1=-2, dim2=-1) - (off * off).sum(-1)
    return torch.log1p(delta.clamp_min(-0.5)).sum(-1)


class _SolveIPlus(torch.autograd.Function):
    """``X = (I + A)^-1 R`` and ``log det(I + A)`` for symmetric PSD ``A``, with a closed-form backward.

    With ``B = (I + A)^-1`` (kept from the forward pass): ``dL/dR = B G_X`` and
    ``dL/dA = sym(g_ld B - B G_X X')``. Autograd through ``cholesky``, ``cholesky_solve`` and the
    log-determinant takes some twenty small ops and two triangular solves per use; this takes four matmuls.
    ``X`` is ``B R`` (``I + A`` has eigenvalues >= 1, so ``B`` is well conditioned and ``X`` accurate to
    round-off, also as ``A -> 0``); the log-determinant is :func:`_logdet_i_plus`. With the C library
    (``sip_forward``) the Cholesky factor, ``B`` and the log-determinant of all the small matrices come
    from one call (torch's batched Cholesky and inverse cost some 5-10 us per matrix).

    Args (forward): A `... x D x D`, R `... x D x k` (broadcasting against ``A``'s batch).
    Returns X `... x D x k`, log-determinant `...`.
    """

    @staticmethod
    def forward(ctx, A, R):  # type: ignore[override]
        D = A.shape[-1]
        kern = _fused.kernel() if A.device.type == "cpu" and A.dtype == torch.float64 and D <= 64 else None
        if kern is not None:  # Cholesky, inverse and log-determinant of the small matrices in one C call
            B, ld = kern.inverse_i_plus(A.detach().reshape(-1, D, D).contiguous())
            B, ld = B.view(A.shape), ld.view(A.shape[:-2])
        else:
            L = torch.linalg.cholesky(A + _eye(D, A.device))
            B = torch.cholesky_inverse(L)  # I + A has eigenvalues >= 1: its inverse is well conditioned
            ld = _logdet_i_plus(A, L)
        X = B @ R  # for small batched matrices cheaper than cholesky_solve, and B is needed anyway
        if any(ctx.needs_input_grad):
            ctx.save_for_backward(B, X)
            ctx.r_shape = R.shape
        return X, ld

    @staticmethod
    @once_differentiable
    def backward(ctx, gX, gld):  # type: ignore[override]
        B, X = ctx.saved_tensors
        BgX = None if gX is None else B @ gX
        gA = gR = None
        if ctx.needs_input_grad[0]:
            gA = torch.zeros_like(B) if gld is None else gld[..., None, None] * B
            if BgX is not None:
                gA = gA - BgX @ X.transpose(-1, -2)
            gA = 0.5 * (gA + gA.transpose(-1, -2))
        if ctx.needs_input_grad[1] and BgX is not None:
            gR = BgX.sum_to_size(ctx.r_shape)
        return gA, gR


def solve_i_plus(A: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """``((I + A)^-1 R, log det(I + A))`` for symmetric PSD ``A`` `... x D x D` and ``R`` `... x D x k`.

    Differentiable (first order) through a closed-form backward pass (:class:`_SolveIPlus`); raises like
    ``torch.linalg.cholesky`` when ``I + A`` is not positive definite.
    """
    return _SolveIPlus.apply(A, R)


def _pair_tiles(P: int, nd: int, per_tile: int) -> list[tuple[int, int]]:
    """Ranges of pairs ``[s, e)`` with at most ``per_tile`` pairs, none straddling ``nd``."""
    out = []
    for lo, hi in ((0, nd), (nd, P)):
        out += [(s, min(s + per_tile, hi)) for s in range(lo, hi, per_tile)]
    return out


_EXPONENT_MAX = 500.0
"""Cap on the exponent ``delta_ij`` of ``Q_ij = q_i q_j exp(delta_ij)``.

Since ``Q_ij <= sf2 sqrt(q_i q_j)``, an exponent above the cap means ``Q_ij <= sf2² exp(-500)``: the pair
contributes nothing, but its ``q_i q_j`` may have underflowed to 0 while ``expm1(delta)`` overflows, and
``0 * inf`` would poison ``S`` with NaN (seen with short lengthscales and little data). Capping keeps the
product 0.
"""


class _QContract(torch.autograd.Function):
    """``val_k = sum_ij W_k,ij expm1(X_k,ij)``, ``X_k = left_k right_k'`` (`m x m`), for the pairs ``k``.

    ``W_k = wl_k wr_k'`` (rank one: the off-diagonal output pairs ``beta_a' (Q_ab - q_a q_b') beta_b`` with
    ``wl = q_a beta_a``), and for ``k < nd`` (the diagonal pairs of a model with uncertainty)
    ``W_k = (wl_k wr_k') ∘ Wc_k`` with ``Wc_a = beta_a beta_a' - iK_a`` and ``wl = wr = q_a``, which is
    ``beta_a' (Q_aa - q q') beta_a - tr(iK_a (Q_aa - q q'))`` in one contraction.

    The `m x m` matrices are formed one cache-sized tile of pairs at a time, so that each ``expm1`` and
    contraction runs on cache-resident data, and none of them is kept: the backward pass recomputes ``X``
    tile by tile (memory ``O(tile)`` instead of ``O(P m²)`` per step of a rollout, and no cache misses on
    stored matrices). It needs only ``exp(X)``, the exact derivative of ``expm1(X)``, which is much cheaper
    than ``expm1``; the accurate ``expm1``-based vectors ``H wr`` and ``H' wl`` (``H = expm1(X) ∘ W / (wl
    wr')``), the gradients with respect to the weights, are formed in the forward pass alongside the value.

    Args (forward):
        left, right: `B x P x m x K`; wl, wr: `B x P x m`; Wc: `bm x nd x m x m` or None (``nd = 0``);
        per_tile: pairs per tile.

    Returns:
        `B x P` values.
    """

    @staticmethod
    def forward(ctx, left, right, wl, wr, Wc, per_tile):  # type: ignore[override]
        P = left.shape[-3]
        nd = 0 if Wc is None else Wc.shape[-3]
        grad = any(ctx.needs_input_grad)
        ctx.nd, ctx.per_tile = nd, per_tile
        # a gradient for Wc (the model's hyperparameters being differentiated) needs the torch path
        fused = None if Wc is not None and ctx.needs_input_grad[4] else _fused_args(left, right, wl, wr, Wc)
        ctx.kernel = None if fused is None else fused[0]
        if fused is not None:
            kern, args = fused
            val, hr, hl = kern.forward(*args, nd, _EXPONENT_MAX)
            shape = left.shape[:-2]
            val, hr, hl = val.reshape(shape), hr.reshape(shape + (-1,)), hl.reshape(shape + (-1,))
            if grad:  # the kernel's flattened arguments, so the backward pass does not prepare them again
                ctx.shape = left.shape
                ctx.save_for_backward(*args, hr, hl)
            return val
        tiles = _pair_tiles(P, nd, per_tile)
        hr, hl = [], []
        wrc, wlr = wr[..., None], wl[..., None, :]
        capping = _tiles_reaching_cap(left, right, tiles)
        for (s, e), cap in zip(tiles, capping, strict=True):
            X = torch.matmul(left[..., s:e, :, :], right[..., s:e, :, :].transpose(-1, -2))
            H = (X.clamp_(max=_EXPONENT_MAX) if cap else X).expm1_()
            if s < nd:
                H.mul_(Wc[..., s:e, :, :])
            hr.append(torch.matmul(H, wrc[..., s:e, :, :]))  # B x p x m x 1
            if grad:
                hl.append(torch.matmul(wlr[..., s:e, :, :], H))  # B x p x 1 x m
        hr = _cat(hr, -3).squeeze(-1)  # H wr, B x P x m
        if grad:
            ctx.save_for_backward(left, right, wl, wr, Wc, hr, _cat(hl, -3).squeeze(-2))
        return (wl * hr).sum(-1)

    @staticmethod
    @once_differentiable  # first derivatives only (a double backward raises instead of being wrong)
    def backward(ctx, gval):  # type: ignore[override]
        left, right, wl, wr, Wc, hr, hl = ctx.saved_tensors
        g2 = gval[..., None]
        grad_wl, grad_wr = g2 * hr, g2 * hl
        if ctx.kernel is not None:  # saved: the flattened `N x P x m x K` arguments of the kernel
            g = gval.expand(ctx.shape[:-2]).reshape(-1, left.shape[-3])
            dleft, dright = ctx.kernel.backward(left, right, wl, wr, Wc, ctx.nd, _EXPONENT_MAX, g)
            return dleft.view(ctx.shape), dright.view(ctx.shape), grad_wl, grad_wr, None, None
        need_wc = Wc is not None and ctx.needs_input_grad[4]
        tiles = _pair_tiles(left.shape[-3], ctx.nd, ctx.per_tile)
        bR = wr[..., None] * right  # B x P x m x K
        aL = wl[..., None] * left
        yl, yr, dwc = [], [], []
        for (s, e), cap in zip(tiles, _tiles_reaching_cap(left, right, tiles), strict=True):
            X = torch.matmul(left[..., s:e, :, :], right[..., s:e, :, :].transpose(-1, -2))
            capped = None
            if cap:
                capped = X > _EXPONENT_MAX
                X.clamp_(max=_EXPONENT_MAX)
            if need_wc and s < ctx.nd:
                gt = gval[..., s:e, None, None]
                dwc.append(gt * torch.expm1(X) * wl[..., s:e, :, None] * wr[..., s:e, None, :])
            A = X.exp_()  # d expm1(min(X, cap)) / dX
            if capped is not None:
                A.masked_fill_(capped, 0.0)
            if s < ctx.nd:
                A.mul_(Wc[..., s:e, :, :])
            yl.append(torch.matmul(A, bR[..., s:e, :, :]))
            yr.append(torch.matmul(A.transpose(-1, -2), aL[..., s:e, :, :]))
        ga, gb = (g2 * wl)[..., None], (g2 * wr)[..., None]
        grad_wc = _cat(dwc, -3).sum_to_size(Wc.shape) if need_wc else None
        return ga * _cat(yl, -3), gb * _cat(yr, -3), grad_wl, grad_wr, grad_wc, None


def _fused_args(left: Tensor, right: Tensor, wl: Tensor, wr: Tensor, Wc: Tensor | None):
    """``(kernel, flattened contiguous arguments)`` when the fused C kernel can run this contraction."""
    if left.device.type != "cpu" or left.dtype != torch.float64 or left.shape[-1] > _fused.MAX_K:
        return None
    kern = _fused.kernel()
    if kern is None:
        return None
    P, m, K = left.shape[-3:]
    batch = left.shape[:-3]
    flat = (-1, P, m)
    args = [
        left.reshape(-1, P, m, K).contiguous(),
        right.expand(left.shape).reshape(-1, P, m, K).contiguous(),
        wl.expand(left.shape[:-1]).reshape(flat).contiguous(),
        wr.expand(left.shape[:-1]).reshape(flat).contiguous(),
    ]
    if Wc is not None and (Wc.dtype != torch.float64 or Wc.device.type != "cpu"):
        return None
    return kern, (*args, _flat_wc(Wc, batch))


def _flat(t: Tensor, batch: torch.Size, tail: tuple[int, ...]) -> Tensor:
    """``t`` broadcast to ``batch + tail`` and flattened to a contiguous `N x tail` (the kernel's layout)."""
    return t.expand(batch + tail).reshape((-1,) + tail).contiguous()


def _flat_wc(Wc: Tensor | None, batch: torch.Size) -> Tensor | None:
    """``Wc`` `... x nd x m x m` as the kernel takes it: `1 x nd x m x m` when shared by the whole batch,
    else broadcast to ``batch`` and flattened (`N x nd x m x m`); contiguous."""
    if Wc is None:
        return None
    if math.prod(Wc.shape[:-3]) != 1 and Wc.shape[:-3] != batch:
        Wc = Wc.expand(batch + Wc.shape[-3:])
    return Wc.reshape(-1, *Wc.shape[-3:]).contiguous()


class _PairOperands(torch.autograd.Function):
    """``left``, ``right`` of the pair exponents, formed by the C kernel (forward and backward in one pass).

    For pair ``p = (a, b)``: ``left_i = [ua_i' T_p, ea_i, 1]``, ``right_i = [ub_i, 1, eb_i]`` with
    ``ea_i = ua_i' T_p ua_i / 2 - g_a,i + const_p`` and ``eb_i = ub_i' T_p ub_i / 2 - g_b,i``, so that
    ``left_i' right_j`` is the exponent of ``Q_ab,ij``. The same values as :func:`_pair_operands_torch`,
    which makes about fifteen passes over `P x m x D` tensors each way where this makes one.

    Args (forward): u `N x E x m x D`, T `N x P x D x D`, g `N x E x m`, const `N x P` (contiguous), ia,
    ib `P` int64 output indices, kern the loaded kernel. Returns left, right `N x P x m x (D + 2)`.
    """

    @staticmethod
    def forward(ctx, u, T, g, const, ia, ib, kern):  # type: ignore[override]
        left, right = kern.pair_operands(u, T, g, const, ia, ib)
        ctx.kern = kern
        ctx.save_for_backward(u, T, ia, ib, left)
        return left, right

    @staticmethod
    @once_differentiable
    def backward(ctx, dleft, dright):  # type: ignore[override]
        u, T, ia, ib, left = ctx.saved_tensors
        if dleft is None:
            dleft = torch.zeros_like(left)
        if dright is None:
            dright = torch.zeros_like(left)
        du, dT, dg, dcst = ctx.kern.pair_operands_backward(u, T, ia, ib, left, dleft, dright)
        return du, dT, dg, dcst, None, None, None


def _pair_operands_torch(u: Tensor, T: Tensor, g: Tensor, const: Tensor, ia: Tensor, ib: Tensor
                         ) -> tuple[Tensor, Tensor]:
    """``left``, ``right`` `B x P x m x (D + 2)` of the pair exponents through torch ops (see
    :class:`_PairOperands`): u `B x E x m x D`, T `B x P x D x D`, g `B x E x m`, const `B x P`."""
    ua, ub = u.index_select(-3, ia), u.index_select(-3, ib)  # B x P x m x D
    uaT, ubT = ua @ T, ub @ T
    ea = 0.5 * (uaT * ua).sum(-1) - g.index_select(-2, ia) + const[..., None]  # B x P x m
    eb = 0.5 * (ubT * ub).sum(-1) - g.index_select(-2, ib)
    one = torch.ones((), dtype=ea.dtype, device=ea.device).expand(ea.shape)[..., None]
    left = torch.cat([uaT, ea[..., None], one], dim=-1)
    return left, torch.cat([ub.expand(ubT.shape), one, eb[..., None]], dim=-1)


def _pair_operands(u: Tensor, T: Tensor, g: Tensor, const: Tensor, pairs: _Pairs) -> tuple[Tensor, Tensor]:
    """``left``, ``right`` of the pair exponents: the C kernel where it runs, else torch ops."""
    D = u.shape[-1]
    kern = None
    if u.device.type == "cpu" and u.dtype == torch.float64 and D + 2 <= _fused.MAX_K:
        kern = _fused.kernel()
    if kern is None:
        return _pair_operands_torch(u, T, g, const, pairs.ia, pairs.ib)
    batch = broadcast_shapes(u.shape[:-3], T.shape[:-3], g.shape[:-2], const.shape[:-1])
    E, m, P = u.shape[-3], u.shape[-2], T.shape[-3]
    left, right = _PairOperands.apply(
        _flat(u, batch, (E, m, D)), _flat(T, batch, (P, D, D)), _flat(g, batch, (E, m)),
        _flat(const, batch, (P,)), pairs.ia, pairs.ib, kern,
    )
    return left.view(batch + left.shape[1:]), right.view(batch + right.shape[1:])


class _PairContract(torch.autograd.Function):
    """The pairs' contraction ``val`` (as :class:`_QContract` of :class:`_PairOperands`), for operands that
    depend on the input distribution only, with its gradient formed in the forward pass.

    When the centres and lengthscales are fixed (the dynamics GP during policy search), ``u_a,i = (c_i -
    mean) / ell_a²`` moves only by the shift ``s_a = mean / ell_a²``. With ``G_ij = d val / d X_ij = wl_i wr_j
    A_ij`` (``A`` as in the kernel), its row sums ``r``, column sums ``c`` and ``N = sum_ij G_ij ua_i ub_j'``:

        d val / d T     = N + sum_i r_i ua_i ua_i' / 2 + sum_j c_j ub_j ub_j' / 2
        d val / d s_a   = -(T_s ua' r + T ub' c),   d val / d s_b = -(T_s ub' c + T' ua' r),  T_s = (T + T')/2
        d val / d g_a,i = -r_i,   d val / d g_b,j = -c_j,   d val / d const = sum_i r_i

    ``r``, ``c`` and ``N`` need ``G @ [ub, 1]`` and the column sums of ``G``, which the kernel forms in the
    same pass as the value (one more ``m x m x (D + 2)`` contraction); the backward pass only scales them.
    Through :class:`_QContract` the backward pass recomputes every ``X`` and makes two such contractions
    (for the gradients of all of ``left``/``right``, i.e. also of the centres and lengthscales).

    Args (forward): u `N x E x m x D` (values: its gradient is returned for ``shift``), shift `N x E x D`
    (``u = const - shift``), T `N x P x D x D`, g `N x E x m`, cst `N x P`, wl, wr `N x P x m`, Wc
    `Nw x nd x m x m` or None (all contiguous), ia, ib `P` int64 output indices, kern the loaded kernel.
    Returns `N x P` values.
    """

    @staticmethod
    def forward(ctx, u, shift, T, g, cst, wl, wr, Wc, ia, ib, kern):  # type: ignore[override]
        left, right = kern.pair_operands(u, T, g, cst, ia, ib)
        nd = 0 if Wc is None else Wc.shape[-3]
        grad = any(ctx.needs_input_grad)
        out = kern.forward(left, right, wl, wr, Wc, nd, _EXPONENT_MAX, gradient_parts=grad)
        if grad:
            val, hr, hl, yl, ca = out
            r, c, NT, uar, ubc = kern.pair_gradient_parts(u, ia, ib, wl, wr, yl, ca)
            ctx.E = u.shape[-3]
            ctx.save_for_backward(T, ia, ib, hr, hl, r, c, NT, uar, ubc)
        return out[0]

    @staticmethod
    @once_differentiable
    def backward(ctx, gval):  # type: ignore[override]
        T, ia, ib, hr, hl, r, c, NT, uar, ubc = ctx.saved_tensors
        N, P, m = r.shape
        D = T.shape[-1]
        gk = gval[..., None]  # N x P x 1
        Tt = T.transpose(-1, -2)
        Ts = 0.5 * (T + Tt)
        uar, ubc = uar[..., None], ubc[..., None]
        dsa = gk * (Ts @ uar + T @ ubc).squeeze(-1)  # N x P x D
        dsb = gk * (Ts @ ubc + Tt @ uar).squeeze(-1)
        dshift = T.new_zeros(N, ctx.E, D).index_add_(1, ia, dsa).index_add_(1, ib, dsb).neg_()
        dg = T.new_zeros(N, ctx.E, m).index_add_(1, ia, gk * r).index_add_(1, ib, gk * c).neg_()
        return (None, dshift, gk[..., None] * NT, dg, gval * r.sum(-1), gk * hr, gk * hl, None, None, None,
                None)


class _MeanBlock(torch.autograd.Function):
    """The moments' mean block for fixed centres, lengthscales, weights and signal variances (the dynamics
    GP during policy search), in one C call each way (``mb_forward`` / ``mb_backward`` in ``_qcontract.c``).

    Per output ``a`` and centre ``i``, with ``inn_i = (c_i - mean) / ell``, ``A = Lambda^-1/2 cov
    Lambda^-1/2``, ``B = (I + A)^-1``: ``t_i = B inn_i``, ``q_i = sf2 det(I + A)^-1/2 exp(-inn_i . t_i / 2)``,
    ``w_i = q_i beta_i``, ``M = sum w``, ``V = sum_i w_i t_i / ell``, ``g_i = t_i' A inn_i / 2`` and ``u_i =
    inn_i / ell`` (no gradient: the pair contraction takes it through ``mean / ell²``), the same formulas as
    the torch ops of :func:`_moments_core`, which take some 40 autograd nodes on `B x E x m x D` tensors.
    The backward pass forms the gradients with respect to ``mean`` and ``cov`` in closed form (see
    ``mb_backward``); the one with respect to ``cov`` is symmetrised (``cov`` is symmetric here).

    Args (forward): mean `b x D`, cov `b x D x D`, centres `bm x Ec x m x D`, ell `bm x E x D`, sf2 `bm x E`,
    beta `bm x E x m`, kern the loaded kernel. Returns ``q``, ``w``, ``g`` `B x E x m`, ``M``, ``logdet``
    `B x E`, ``V`` `B x E x D`, ``u`` `B x E x m x D`.
    """

    @staticmethod
    def forward(ctx, mean, cov, centres, ell, sf2, beta, kern):  # type: ignore[override]
        ctx.set_materialize_grads(False)
        E, m, D, Ec = beta.shape[-2], beta.shape[-1], mean.shape[-1], centres.shape[-3]
        batch = broadcast_shapes(mean.shape[:-1], cov.shape[:-2], centres.shape[:-3], ell.shape[:-2],
                                 sf2.shape[:-1], beta.shape[:-2])

        def flat(x: Tensor, tail: tuple[int, ...]) -> Tensor:
            return x.detach().expand(batch + tail).reshape((-1,) + tail).contiguous()

        mb, cb, cn = flat(mean, (D,)), flat(cov, (D, D)), flat(centres, (Ec, m, D))
        lb, bb = flat(ell, (E, D)), flat(beta, (E, m))
        q, w, g, M, ld, V, u, B, t, r = kern.mean_block(mb, cb, cn, lb, flat(sf2, (E,)), bb)
        if any(ctx.needs_input_grad[:2]):
            ctx.save_for_backward(mb, cn, lb, bb, q, w, B, t, r)
            ctx.kern, ctx.shapes = kern, (batch, mean.shape, cov.shape)
        out = (q.view(batch + (E, m)), w.view(batch + (E, m)), g.view(batch + (E, m)), M.view(batch + (E,)),
               ld.view(batch + (E,)), V.view(batch + (E, D)), u.view(batch + (E, m, D)))
        ctx.mark_non_differentiable(out[-1])
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, gq, gw, gg, gM, gld, gV, gu):  # type: ignore[override]
        mb, cn, lb, bb, q, w, B, t, r = ctx.saved_tensors
        batch, mean_shape, cov_shape = ctx.shapes
        N, E, m = q.shape
        D = mb.shape[-1]

        def flat(g: Tensor | None, tail: tuple[int, ...]) -> Tensor | None:
            return None if g is None else g.expand(batch + tail).reshape((N,) + tail).contiguous()

        gmean, gcov = ctx.kern.mean_block_backward(
            mb, cn, lb, bb, q, w, B, t, r, flat(gq, (E, m)), flat(gw, (E, m)), flat(gg, (E, m)),
            flat(gM, (E,)), flat(gld, (E,)), flat(gV, (E, D)))
        need_mean, need_cov = ctx.needs_input_grad[:2]
        gmean = gmean.view(batch + (D,)).sum_to_size(mean_shape) if need_mean else None
        gcov = gcov.view(batch + (D, D)).sum_to_size(cov_shape) if need_cov else None
        return gmean, gcov, None, None, None, None, None


def _pair_contract_kernel(centres: Tensor, ell: Tensor, Wc: Tensor | None, D: int) -> _fused.Kernel | None:
    """The kernel when :class:`_PairContract` can evaluate these pairs (fixed centres, lengthscales and
    ``Wc``; float64 on the CPU; ``D + 2`` at most the kernel's width), else None."""
    if centres.requires_grad or ell.requires_grad or (Wc is not None and Wc.requires_grad):
        return None
    if centres.device.type != "cpu" or centres.dtype != torch.float64 or D + 2 > _fused.MAX_K:
        return None
    if Wc is not None and (Wc.dtype != torch.float64 or Wc.device.type != "cpu"):
        return None
    return _fused.kernel()


def _pair_contract(kern: _fused.Kernel, u: Tensor, shift: Tensor, T: Tensor, g: Tensor, const: Tensor,
                   wl: Tensor, wr: Tensor, Wc: Tensor | None, pairs: _Pairs) -> Tensor:
    """``val`` `B x P` of :class:`_PairContract`, the arguments broadcast and flattened to its shapes."""
    batch = broadcast_shapes(u.shape[:-3], shift.shape[:-2], T.shape[:-3], g.shape[:-2],
                             const.shape[:-1], wl.shape[:-2], wr.shape[:-2])
    E, m, D = u.shape[-3:]
    P = T.shape[-3]
    val = _PairContract.apply(
        _flat(u, batch, (E, m, D)), _flat(shift, batch, (E, D)), _flat(T, batch, (P, D, D)),
        _flat(g, batch, (E, m)), _flat(const, batch, (P,)), _flat(wl, batch, (P, m)),
        _flat(wr, batch, (P, m)), _flat_wc(Wc, batch), pairs.ia, pairs.ib, kern,
    )
    return val.view(batch + (P,))


def _tiles_reaching_cap(left: Tensor, right: Tensor, tiles: list[tuple[int, int]]) -> list[bool]:
    """Per tile, whether any exponent ``X_ij = left_i' right_j`` may exceed :data:`_EXPONENT_MAX`.

    By Cauchy-Schwarz ``X_ij <= |left_i| |right_j|``; only tiles whose bound passes the cap pay for the
    clamp and the mask (one small reduction and one synchronisation instead of passes over every entry).
    Small problems (fewer than :data:`_CAP_CHECK_ENTRIES` entries in all) clamp every tile: there the
    passes cost less than the check.
    """
    if math.prod(left.shape[:-1]) * left.shape[-2] < _CAP_CHECK_ENTRIES:
        return [True] * len(tiles)
    with torch.no_grad():
        bound = left.norm(dim=-1).amax(-1) * right.norm(dim=-1).amax(-1)  # B x P
        over = (bound > _EXPONENT_MAX).reshape(-1, bound.shape[-1]).any(0).tolist()
    return [any(over[s:e]) for s, e in tiles]


def _cat(parts: list[Tensor], dim: int) -> Tensor:
    return torch.cat(parts, dim=dim) if len(parts) > 1 else parts[0]


def _mean_block_torch(centres: Tensor, beta: Tensor, iell: Tensor, sf2: Tensor, mean: Tensor, cov: Tensor,
                      fixed_centres: bool) -> tuple[Tensor, ...]:
    """The mean block of :func:`_moments_core` in torch ops (see :class:`_MeanBlock` for the formulas), with
    ``iell = 1 / ell`` `bm x E x D`: ``q``, ``w``, ``g``, ``M``, ``logdet``, ``V``, ``C = cov V'`` and ``u``
    (without a graph when ``fixed_centres``: the pair contraction then takes its gradient through ``mean /
    ell²``)."""
    zeta = centres - mean[..., None, None, :]  # B x Ec x m x D
    inn = zeta * iell[..., :, None, :]  # B x E x m x D   (zeta / ell)
    cov_ = cov[..., None, :, :]  # b x 1 x D x D
    Amat = iell[..., :, :, None] * cov_ * iell[..., :, None, :]  # Lambda^-1/2 cov Lambda^-1/2, B x E x D x D
    tT, logdet_b = solve_i_plus(Amat, inn.transpose(-1, -2))  # logdet_b: B x E
    t = tT.transpose(-1, -2)  # inn B^-1, B x E x m x D
    logc = torch.log(sf2) - 0.5 * logdet_b  # B x E
    q = torch.exp(logc[..., None] - 0.5 * (inn * t).sum(-1))  # E_x[k_a(x, c_i)], B x E x m
    w = q * beta  # B x E x m
    M = w.sum(-1)  # B x E
    tL = t * iell[..., :, None, :]  # (cov + Lambda)^-1 zeta, B x E x m x D
    V = (w[..., None, :] @ tL).squeeze(-2)  # inv(cov) Cov[x, f], B x E x D
    C = cov @ V.transpose(-1, -2)  # B x D x E
    # g_ai = zeta_i' (Lambda^-1 - (cov + Lambda)^-1) zeta_i / 2 = t_i' A inn_i / 2, proportional to cov
    g = 0.5 * (t * (inn @ Amat)).sum(-1)  # B x E x m
    with torch.no_grad() if fixed_centres else contextlib.nullcontext():
        u = inn * iell[..., :, None, :]  # zeta / ell², B x E x m x D (fixed: = const - mean / ell²)
    return q, w, g, M, logdet_b, V, C, u


def _moments_core(
    centres: Tensor,
    beta: Tensor,
    ell: Tensor,
    sf2: Tensor,
    unc: list[_Uncertainty],
    var_add: Tensor,
    mean: Tensor,
    cov: Tensor,
    Wc: Tensor | None,
    pair_budget: int = _PAIR_BUDGET,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Moments of ``f_a(x) = sf2_a sum_i beta_ai exp(-|(x - c_ai)/ell_a|²/2)`` plus optional GP variance.

    The output covariance is formed *centred*: with ``q_ai = E_x[k_a(x, c_i)]`` (so ``M_a = beta_a' q_a``),
    ``Q_ab - q_a q_b' = q_a q_b' * expm1(delta_ab)`` where the exponent ``delta_ab`` is assembled from terms
    that are each proportional to ``cov`` (log-determinants via ``log1p`` of Schur complements). This is the
    same quantity as pilco's ``beta' Q beta - M²`` but without its cancellation, which for ill-conditioned
    ``K`` (large ``|beta|``) loses ``eps (sum |beta q|)²`` and can make ``S`` indefinite at small input
    variance. Likewise ``sf2 - tr(iK Q) = (sf2 - q' iK q) - tr(iK (Q - q q'))`` with ``q' iK q`` from
    triangular solves; the trace is contracted together with the ``beta`` term through
    ``Wc = beta beta' - iK`` (see :class:`_QContract`).

    Args:
        centres: `bm x Ec x m x D` centres (``Ec`` is 1 when shared by all outputs, else ``E``).
        beta: `bm x E x m` weights.
        ell: `bm x E x D` lengthscales.
        sf2: `bm x E` signal variances.
        unc: model-uncertainty groups (empty for mean-only).
        var_add: `bm x E` added to the diagonal of ``S`` (the mean-only jitter; 0 for uncertain outputs).
        mean: `b x D`; cov: `b x D x D` (validated, symmetric).
        Wc: `bm x E x m x m` ``beta_a beta_a' - iK_a`` (zero-padded ``iK``) when ``unc``, else None.
        pair_budget: float64 entries of `m x m` matrices formed at once (at most; tiles are cache-sized).

    Returns:
        ``M`` `B x E`, ``S`` `B x E x E`, ``C`` `B x D x E`, ``V = inv(cov) C`` `B x D x E` (computed without
        inverting ``cov``), ``B`` the broadcast of ``bm`` and ``b``.
    """
    D = mean.shape[-1]
    E = beta.shape[-2]
    m = centres.shape[-2]
    pairs = _pairs(E, mean.device)
    iell = 1.0 / ell  # bm x E x D
    iell2 = iell * iell

    # ---- mean and input-output covariance --------------------------------------------------------------
    fast = _pair_contract_kernel(centres, ell, Wc, D)
    cov_ = cov[..., None, :, :]  # b x 1 x D x D
    if fast is not None and not (beta.requires_grad or sf2.requires_grad):  # one C call each way
        q, w, g, M, logdet_b, V, u = _MeanBlock.apply(mean, cov, centres, ell, sf2, beta, fast)
        C = cov @ V.transpose(-1, -2)  # B x D x E
    else:
        fixed = fast is not None
        q, w, g, M, logdet_b, V, C, u = _mean_block_torch(centres, beta, iell, sf2, mean, cov, fixed)

    # ---- output covariance: centred Q_ab via the log-sum trick, all P = E(E+1)/2 pairs at once ----------
    ia, ib = pairs.ia, pairs.ib
    sq = torch.sqrt(iell2.index_select(-2, ia) + iell2.index_select(-2, ib))  # P^1/2, bm x P x D
    A2 = sq[..., :, None] * cov_ * sq[..., None, :]  # B x P x D x D
    Tm, logdet_r = solve_i_plus(A2, A2)  # (A + I)^-1 A
    T = (Tm + Tm.transpose(-1, -2)) / (2.0 * sq[..., :, None] * sq[..., None, :])  # R^-1 cov, B x P x D x D
    const = 0.5 * (logdet_b.index_select(-1, ia) + logdet_b.index_select(-1, ib) - logdet_r)
    # delta_ij = ea_i + eb_j + ua_i' T ub_j as one matmul of augmented columns: left_i' right_j, with
    # ua = u_a, ea_i = ua_i' T ua_i / 2 - g_a,i + const (likewise eb without const)
    if Wc is not None:  # diagonal pairs: q' ((Q - q q') ∘ (beta beta' - iK)) q / (q q')
        wl = torch.cat([q, w.index_select(-2, pairs.ia_off)], dim=-2)
        wr = torch.cat([q, w.index_select(-2, pairs.ib_off)], dim=-2)
    else:
        wl, wr = w.index_select(-2, ia), w.index_select(-2, ib)
    if fast is not None:  # B x P
        val = _pair_contract(fast, u, mean[..., None, :] * iell2, T, g, const, wl, wr, Wc, pairs)
    else:
        left, right = _pair_operands(u, T, g, const, pairs)
        nb = max(1, math.prod(left.shape[:-3]))
        per_tile = max(1, min(pair_budget, _TILE_ENTRIES) // (nb * m * m))
        val = _QContract.apply(left, right, wl, wr, Wc, per_tile)

    diag = var_add.expand(M.shape)
    for grp in unc:  # + sf2 - q' iK q (the GP's variance at the "mean kernel vector")
        qg = q if grp.full else q[..., grp.outs, : grp.m]
        v0 = (sf2 if grp.full else sf2[..., grp.outs]).expand(qg.shape[:-1])
        for F, scale in grp.factors:
            z = torch.linalg.solve_triangular(F, qg[..., None], upper=False).squeeze(-1)
            v0 = v0 - scale * (z * z).sum(-1)
        diag = diag + v0 if grp.full else diag.index_add(-1, grp.outs, v0)
    S_pairs = torch.cat([val[..., :E] + diag, val[..., E:]], dim=-1)
    S = S_pairs.index_select(-1, pairs.sym.reshape(-1)).reshape(S_pairs.shape[:-1] + (E, E))
    return M, S, C, V.transpose(-1, -2)


# ----------------------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------------------
class GPMomentMatcher:
    """A GP (or RBF network) prepared for repeated moment matching at Gaussian inputs.

    Construction does the per-model work once (kernel matrices, Cholesky factors, ``beta`` and the matrices
    for the variance term); each call then only evaluates the moments at new ``(mean, cov)``. Construction is
    differentiable: build the matcher inside an objective when its hyperparameters, data or pseudo-inputs
    are being optimised (e.g. an RBF policy), outside it when they are fixed (the dynamics GP during policy
    search: pass detached tensors and the graph holds only the propagation).

    Model arguments may carry leading batch dimensions ``bm`` (e.g. one policy per restart), which broadcast
    against the leading dimensions of the Gaussian inputs.

    Args:
        X: `bm x n x D` training inputs.
        Y: `bm x n x E` training targets (the GP has zero prior mean).
        lengthscales: `bm x E x D` ARD lengthscales (plain values, same units as ``X``), > 0.
        signal_var: `bm x E` signal variances ``sf2`` (units of ``Y`` squared), > 0.
        noise_var: `bm x E` observation-noise variances ``sn2`` (units of ``Y`` squared), >= 0 (> 0 for FITC).
        inducing: `bm x m x D` FITC pseudo-inputs shared by all outputs (pilco ``gp1``), or None for the
            exact GP.
        model_uncertainty: True: full GP predictive moments (pilco ``gp0``/``gp1``); False: mean-only,
            i.e. the GP posterior mean treated as a deterministic RBF network (pilco ``gp2``); ``beta`` is
            still ``(K + sn2 I)^-1 Y`` and ``1e-6`` is added to the diagonal of ``S``.

    Raises:
        DataError: on mismatched shapes, non-finite or non-positive hyperparameters.
        ModelFittingError: when a Cholesky factorisation fails even with adaptive jitter.
    """

    def __init__(
        self,
        X: Any,
        Y: Any,
        lengthscales: Any,
        signal_var: Any,
        noise_var: Any,
        *,
        inducing: Any | None = None,
        model_uncertainty: bool = True,
    ) -> None:
        device = _first_device(X, Y, lengthscales, signal_var, noise_var, inducing)
        X = _to_tensor(X, "X", device)
        Y = _to_tensor(Y, "Y", device)
        ell = _to_tensor(lengthscales, "lengthscales", device)
        sf2 = _to_tensor(signal_var, "signal_var", device)
        sn2 = _to_tensor(noise_var, "noise_var", device)
        Z = None if inducing is None else _to_tensor(inducing, "inducing", device)
        if X.ndim < 2 or Y.ndim < 2:
            raise DataError(f"X and Y must be (n, D) and (n, E); got {tuple(X.shape)} and {tuple(Y.shape)}")
        n, D = X.shape[-2:]
        E = Y.shape[-1]
        if Y.shape[-2] != n:
            raise DataError(
                f"X has {n} rows (shape {tuple(X.shape)}) but Y has {Y.shape[-2]} (shape {tuple(Y.shape)})"
            )
        _check_hyp_shapes(ell, sf2, D, E, sn2=sn2)
        if Z is not None and (Z.ndim < 2 or Z.shape[-1] != D):
            raise DataError(
                f"inducing has shape {tuple(Z.shape)}; expected (m, {D}) to match X {tuple(X.shape)}"
            )
        shapes = {
            "X": X.shape[:-2],
            "Y": Y.shape[:-2],
            "lengthscales": ell.shape[:-2],
            "signal_var": sf2.shape[:-1],
        }
        shapes["noise_var"] = sn2.shape[:-1]
        if Z is not None:
            shapes["inducing"] = Z.shape[:-2]
        _broadcast(shapes)
        for t, name in ((X, "X"), (Y, "Y"), (ell, "lengthscales"), (sf2, "signal_var"), (sn2, "noise_var")):
            _check_finite(t, name)
        if Z is not None:
            _check_finite(Z, "inducing")
        _check_positive(ell, "lengthscales")
        _check_positive(sf2, "signal_var")
        if bool((sn2.detach() < 0).any()):
            raise DataError(f"noise_var must be >= 0; got {sn2.detach().tolist()}")
        if Z is not None and bool((sn2.detach() <= 0).any()):
            raise DataError(f"the FITC sparse GP needs noise_var > 0; got {sn2.detach().tolist()}")

        self._D, self._E = D, E
        self.model_uncertainty = bool(model_uncertainty)
        self.sparse = Z is not None
        iell = (1.0 / ell)[..., :, None, :]  # bm x E x 1 x D
        Xs = X[..., None, :, :] * iell  # bm x E x n x D
        yT = Y.transpose(-1, -2)  # bm x n x E -> bm x E x n
        if Z is None:
            K = sf2[..., None, None] * torch.exp(-0.5 * _sqdist(Xs, Xs))
            eye = torch.eye(n, dtype=K.dtype, device=K.device)
            L = robust_cholesky(
                K + sn2[..., None, None] * eye, what=f"exact GP K + noise_var I (n = {n}, D = {D})"
            )
            beta = torch.cholesky_solve(yT[..., None], L).squeeze(-1)  # bm x E x n
            unc = []
            if model_uncertainty:
                ones = torch.ones(L.shape[:-2], dtype=L.dtype, device=L.device)
                unc = [_Uncertainty(list(range(E)), n, torch.cholesky_inverse(L), [(L, ones)])]
            centres = X[..., None, :, :]
        else:
            m = Z.shape[-2]
            Zs = Z[..., None, :, :] * iell  # bm x E x m x D
            eye = torch.eye(m, dtype=X.dtype, device=X.device)
            Kmm = sf2[..., None, None] * torch.exp(-0.5 * _sqdist(Zs, Zs)) + FITC_RIDGE * eye
            Kmn = sf2[..., None, None] * torch.exp(-0.5 * _sqdist(Zs, Xs))  # bm x E x m x n
            L = robust_cholesky(Kmm, what=f"FITC K_mm + 1e-6 I (m = {m}, n = {n}, D = {D})")
            Vm = torch.linalg.solve_triangular(L, Kmn, upper=False)  # inv(chol(Kmm)) Kmn
            G = (sf2[..., None] - (Vm * Vm).sum(-2)).clamp_min(0.0)  # diag(Knn - Qnn), bm x E x n
            gam = torch.sqrt(1.0 + G / sn2[..., None])
            Vs = Vm / gam[..., None, :]
            Am = robust_cholesky(
                sn2[..., None, None] * eye + Vs @ Vs.transpose(-1, -2),
                what=f"FITC inner matrix (m = {m}, n = {n})",
            )
            At = L @ Am  # chol(sn2 * Q_M) [Snelson's thesis, p. 40]
            w = (Vs / gam[..., None, :]) @ yT[..., None]  # bm x E x m x 1
            beta = torch.linalg.solve_triangular(
                At.transpose(-1, -2), torch.linalg.solve_triangular(Am, w, upper=False), upper=True
            ).squeeze(-1)
            unc = []
            if model_uncertainty:
                iAt = torch.linalg.solve_triangular(At, eye.expand(At.shape), upper=False)
                iK = torch.cholesky_inverse(L) - sn2[..., None, None] * (iAt.transpose(-1, -2) @ iAt)
                ones = torch.ones(L.shape[:-2], dtype=L.dtype, device=L.device)
                unc = [_Uncertainty(list(range(E)), m, iK, [(L, ones), (At, -sn2.expand(ones.shape))])]
            centres = Z[..., None, :, :]
        self._set_state(
            centres=centres,
            beta=beta,
            ell=ell,
            sf2=sf2,
            unc=unc,
            var_add=torch.zeros_like(sf2) if model_uncertainty else torch.full_like(sf2, MEAN_ONLY_JITTER),
            out_map=None,
        )

    # -- alternative constructors --------------------------------------------------------------------------
    @classmethod
    def from_beta(
        cls,
        centres: Any,
        beta: Any,
        lengthscales: Any,
        signal_var: Any,
        *,
        diag_jitter: float = MEAN_ONLY_JITTER,
    ) -> GPMomentMatcher:
        """Mean-only model ``f_a(x) = sf2_a sum_i beta_ia exp(-|(x - c_i) / ell_a|² / 2)``, weights given.

        This is the RBF network of the paper (eq. 2, ``u = sum_i t_i phi_i(x)``): pass ``beta = t`` and
        ``signal_var = 1``. No linear solve is done.

        Args:
            centres: `bm x n x D` basis-function centres.
            beta: `bm x n x E` weights.
            lengthscales: `bm x E x D` widths, > 0.
            signal_var: `bm x E` scale ``sf2`` multiplying every basis function, > 0.
            diag_jitter: added to each diagonal entry of ``S`` (pilco ``gp2`` uses ``1e-6``; pass 0 for the
                exact moments of the network).
        """
        device = _first_device(centres, beta, lengthscales, signal_var)
        c = _to_tensor(centres, "centres", device)
        b = _to_tensor(beta, "beta", device)
        ell = _to_tensor(lengthscales, "lengthscales", device)
        sf2 = _to_tensor(signal_var, "signal_var", device)
        if c.ndim < 2 or b.ndim < 2 or b.shape[-2] != c.shape[-2]:
            raise DataError(
                "centres (n, D) and beta (n, E) must have the same n; got "
                f"{tuple(c.shape)} and {tuple(b.shape)}"
            )
        D, E = c.shape[-1], b.shape[-1]
        _check_hyp_shapes(ell, sf2, D, E)
        _broadcast(
            {
                "centres": c.shape[:-2],
                "beta": b.shape[:-2],
                "lengthscales": ell.shape[:-2],
                "signal_var": sf2.shape[:-1],
            }
        )
        for t, name in ((c, "centres"), (b, "beta"), (ell, "lengthscales"), (sf2, "signal_var")):
            _check_finite(t, name)
        _check_positive(ell, "lengthscales")
        _check_positive(sf2, "signal_var")
        if diag_jitter < 0:
            raise DataError(f"diag_jitter must be >= 0; got {diag_jitter}")
        self = cls.__new__(cls)
        self._D, self._E = D, E
        self.model_uncertainty = False
        self.sparse = False
        self._set_state(
            centres=c[..., None, :, :],
            beta=b.transpose(-1, -2),
            ell=ell,
            sf2=sf2,
            unc=[],
            var_add=torch.full_like(sf2, float(diag_jitter)),
            out_map=None,
        )
        return self

    @classmethod
    def sum_of(cls, parts: Sequence[GPMomentMatcher]) -> GPMomentMatcher:
        """A matcher for ``f(x) = sum_k f_k(x)`` of independent parts with the same input and output dims.

        Moments are exact: the cross-covariances ``Cov_x[f_k(x), f_l(x)]`` are computed with the same ``Q``
        formula (the parts' posteriors are independent, so the variance term appears only within a part).
        Used for a GP dynamics model whose prior mean is another GP (prior outputs mean-only).

        Args:
            parts: matchers without batch dimensions on their model arguments.
        """
        if not parts:
            raise DataError("sum_of needs at least one part")
        D, E = parts[0]._D, parts[0]._E
        for p in parts:
            if (p._D, p._E) != (D, E):
                raise DataError(f"sum_of parts must share (D, E); got {(p._D, p._E)} and {(D, E)}")
            if p._beta.ndim != 2 or p._out_map is not None:
                raise DataError("sum_of parts must be unbatched, un-combined matchers")
        m = max(p._beta.shape[-1] for p in parts)
        cs, bs, unc, offset = [], [], [], 0
        for p in parts:
            mp = p._beta.shape[-1]
            c = p._centres.expand(E, mp, D)
            pad = m - mp
            if pad:  # zero-weight padding centres contribute exactly nothing
                c = torch.cat([c, c[:, :1, :].expand(E, pad, D)], dim=1)
            b = torch.nn.functional.pad(p._beta, (0, pad))
            cs.append(c)
            bs.append(b)
            unc += [_Uncertainty([o + offset for o in g.outputs], g.m, g.iK, g.factors) for g in p._unc]
            offset += E
        self = cls.__new__(cls)
        self._D, self._E = D, E
        self.model_uncertainty = any(p.model_uncertainty for p in parts)
        self.sparse = any(p.sparse for p in parts)
        eye = torch.eye(E, dtype=torch.float64, device=bs[0].device)
        self._set_state(
            centres=torch.cat(cs, 0),
            beta=torch.cat(bs, 0),
            ell=torch.cat([p._ell for p in parts], 0),
            sf2=torch.cat([p._sf2 for p in parts], 0),
            unc=unc,
            var_add=torch.cat([p._var_add for p in parts], 0),
            out_map=torch.cat([eye] * len(parts), dim=1),
        )
        return self

    def _set_state(self, *, centres, beta, ell, sf2, unc, var_add, out_map) -> None:
        self._centres, self._beta, self._ell, self._sf2 = centres, beta, ell, sf2
        self._unc, self._var_add, self._out_map = unc, var_add, out_map
        E, m = beta.shape[-2:]
        for grp in unc:
            grp.outs = torch.tensor(grp.outputs, dtype=torch.long, device=beta.device)
            grp.full = grp.outputs == list(range(E)) and grp.m == m
        self._Wc = None
        if unc:  # beta_a beta_a' - iK_a (iK zero-padded to m x m, zero for outputs without uncertainty)
            Wc = beta[..., :, None] * beta[..., None, :]
            for grp in unc:
                if grp.full:
                    Wc = Wc - grp.iK
                else:
                    pad = m - grp.m
                    iK = torch.nn.functional.pad(grp.iK, (0, pad, 0, pad))
                    Wc = Wc.index_add(-3, grp.outs, -iK.expand(Wc.shape[:-3] + iK.shape[-3:]))
            self._Wc = Wc

    # -- properties ----------------------------------------------------------------------------------------
    @property
    def input_dim(self) -> int:
        """Input dimension ``D``."""
        return self._D

    @property
    def output_dim(self) -> int:
        """Output dimension ``E``."""
        return self._E

    @property
    def beta(self) -> Tensor:
        """`bm x m x E` weights ``(K + sn2 I)^-1 Y`` (exact), the FITC weights, or the given ``beta``."""
        if self._out_map is not None:
            raise AttributeError("beta is not defined for a combined (sum_of) matcher")
        return self._beta.transpose(-1, -2)

    @property
    def centres(self) -> Tensor:
        """`bm x m x D` centres: training inputs (exact), pseudo-inputs (FITC) or RBF centres."""
        if self._out_map is not None:
            raise AttributeError("centres is not defined for a combined (sum_of) matcher")
        return self._centres.squeeze(-3)

    # -- evaluation ----------------------------------------------------------------------------------------
    def __call__(
        self,
        mean: Any,
        cov: Any,
        *,
        validate: bool = True,
        return_v: bool = False,
        pair_budget: int = _PAIR_BUDGET,
    ) -> tuple[Tensor, ...]:
        """Moments of ``f(x)`` for ``x ~ N(mean, cov)``.

        Args:
            mean: `b x D` input means.
            cov: `b x D x D` input covariances (symmetric positive semi-definite).
            validate: check shapes, finiteness and PSD-ness of the input and symmetrise ``cov`` (cheap; keep
                on unless profiling; with False, ``cov`` must already be exactly symmetric).
            return_v: also return ``V = inv(cov) @ C`` `B x D x E` (pilco's convention), computed without
                inverting ``cov`` (so also for singular ``cov``); chain rule for a larger state ``y``
                containing ``x``: ``Cov[y, f(x)] = Cov[y, x] V``.
            pair_budget: float64 entries of ``Q`` matrices formed at once (memory knob, default 4 Mi; they
                are processed in cache-sized tiles of at most this size and recomputed by the backward pass,
                never stored).

        Returns:
            ``M``: `B x E` mean; ``S``: `B x E x E` covariance; ``C``: `B x D x E` ``Cov[x, f(x)]`` (plain
            covariance, *not* pilco's ``inv(cov) Cov``); ``B`` broadcasts ``b`` with the model batch dims;
            then ``V`` when ``return_v``.
        """
        if validate:
            mean, cov = validate_gaussian(mean, cov, self._D, device=self._beta.device)
        else:
            mean = _to_tensor(mean, "mean", self._beta.device)
            cov = _to_tensor(cov, "cov", self._beta.device)
        M, S, C, V = _moments_core(
            self._centres,
            self._beta,
            self._ell,
            self._sf2,
            self._unc,
            self._var_add,
            mean,
            cov,
            self._Wc,
            pair_budget,
        )
        if self._out_map is not None:
            A = self._out_map
            M = M @ A.T
            S = A @ S @ A.T
            S = 0.5 * (S + S.transpose(-1, -2))
            C = C @ A.T
            V = V @ A.T
        return (M, S, C, V) if return_v else (M, S, C)

    def predict(self, x: Any) -> tuple[Tensor, Tensor]:
        """Posterior mean and latent variance (no observation noise) at deterministic inputs.

        Args:
            x: `b x N x D` inputs.

        Returns:
            ``mean`` `B x N x E` and ``var`` `B x N x E` (zero for mean-only parts).
        """
        x = _to_tensor(x, "x", self._beta.device)
        if x.ndim < 2 or x.shape[-1] != self._D:
            raise DataError(f"x has shape {tuple(x.shape)}; expected (..., N, {self._D})")
        iell = (1.0 / self._ell)[..., :, None, :]
        xs = x[..., None, :, :] * iell  # B x E x N x D
        cs = self._centres * iell  # bm x E x m x D
        k = self._sf2[..., None, None] * torch.exp(-0.5 * _sqdist(xs, cs))  # B x E x N x m
        mu = (k @ self._beta[..., None]).squeeze(-1)  # B x E x N
        var = torch.zeros_like(mu)
        for grp in self._unc:  # sf2 - k' iK k via triangular solves
            outs = grp.outs
            ko = k[..., outs, :, : grp.m].transpose(-1, -2)  # B x Eu x m x N
            v = self._sf2[..., outs, None].expand(ko.shape[:-2] + ko.shape[-1:])
            for F, scale in grp.factors:
                z = torch.linalg.solve_triangular(F, ko, upper=False)
                v = v - scale[..., None] * (z * z).sum(-2)
            var = var.index_add(-2, outs, v)
        mu, var = mu.transpose(-1, -2), var.transpose(-1, -2)
        if self._out_map is not None:
            mu, var = mu @ self._out_map.T, var @ self._out_map.T
        return mu, var


def _check_hyp_shapes(ell: Tensor, sf2: Tensor, D: int, E: int, sn2: Tensor | None = None) -> None:
    if ell.ndim < 2 or ell.shape[-2:] != (E, D):
        raise DataError(f"lengthscales has shape {tuple(ell.shape)}; expected (E, D) = ({E}, {D})")
    if sf2.ndim < 1 or sf2.shape[-1] != E:
        raise DataError(f"signal_var has shape {tuple(sf2.shape)}; expected (E,) = ({E},)")
    if sn2 is not None and (sn2.ndim < 1 or sn2.shape[-1] != E):
        raise DataError(f"noise_var has shape {tuple(sn2.shape)}; expected (E,) = ({E},)")


def _check_positive(t: Tensor, name: str) -> None:
    if bool((t.detach() <= 0).any()):
        raise DataError(f"{name} must be > 0 (plain values, not logs); got min {float(t.detach().min()):.3g}")


def moment_match(
    X: Any,
    Y: Any,
    lengthscales: Any,
    signal_var: Any,
    noise_var: Any,
    mean: Any,
    cov: Any,
    inducing: Any | None = None,
    model_uncertainty: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of a zero-mean GP posterior prediction at a Gaussian input (pilcoV0.9 gp0 / gp1 / gp2).

    One call builds a :class:`GPMomentMatcher` and evaluates it; when calling repeatedly with the same model
    (a rollout, an optimiser) build the matcher once instead.

    Args:
        X: `bm x n x D` training inputs.
        Y: `bm x n x E` training targets.
        lengthscales: `bm x E x D` ARD lengthscales (plain values, units of ``X``).
        signal_var: `bm x E` signal variances (units of ``Y`` squared).
        noise_var: `bm x E` noise variances (units of ``Y`` squared).
        mean: `b x D` input means.
        cov: `b x D x D` input covariances, symmetric positive semi-definite (zero allowed).
        inducing: `bm x m x D` shared FITC pseudo-inputs, or None for the exact GP.
        model_uncertainty: False for the mean-only variant (RBF network; adds ``1e-6`` to ``diag(S)``).

    Returns:
        ``M`` `B x E` predictive mean; ``S`` `B x E x E` predictive covariance (no observation noise);
        ``C`` `B x D x E` the plain input–output covariance ``Cov[x, f(x)]`` (pilco returns
        ``inv(cov) @ C``).

    Raises:
        DataError: mismatched shapes (named in the message), non-finite values, a covariance that is not
            symmetric PSD, non-positive hyperparameters.
        ModelFittingError: Cholesky failure after adaptive jitter.
    """
    matcher = GPMomentMatcher(
        X, Y, lengthscales, signal_var, noise_var, inducing=inducing, model_uncertainty=model_uncertainty
    )
    return matcher(mean, cov)


def moment_match_from_beta(
    centres: Any,
    beta: Any,
    lengthscales: Any,
    signal_var: Any,
    mean: Any,
    cov: Any,
    *,
    diag_jitter: float = MEAN_ONLY_JITTER,
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the RBF net ``f_a(x) = sf2_a sum_i beta_ia exp(-|(x - c_i)/ell_a|²/2)`` at ``N(mean, cov)``.

    See :meth:`GPMomentMatcher.from_beta`; returns ``(M, S, C)`` as :func:`moment_match` does.

    Args:
        centres: `bm x n x D`; beta: `bm x n x E`; lengthscales: `bm x E x D`; signal_var: `bm x E`;
        mean: `b x D`; cov: `b x D x D`; diag_jitter: added to ``diag(S)`` (pilco ``gp2``: ``1e-6``).
    """
    return GPMomentMatcher.from_beta(centres, beta, lengthscales, signal_var, diag_jitter=diag_jitter)(
        mean, cov
    )
