"""Multi-output GP dynamics model for PILCO: one ARD SE GP per state dimension, as one gpytorch batch.

The model learns state differences ``Delta = x_{t+1} - x_t`` (all ``S`` entries, angles unwrapped) from GP
inputs ``z = [non-angle states, sin/cos of each angle (interleaved), commands]`` (``D_gp = S + A + F``
entries for ``A`` angles). Its analytic propagation :meth:`GPDynamicsModel.predict_moments` takes a Gaussian
over the *state + command* vector ``(x, u)`` (``D_in = S + F`` entries), maps the angles to sin/cos with exact
moments (:func:`~dynamics_models.trig.trig_moments`) and moment-matches the GP
(:class:`~dynamics_models.moment_match.GPMomentMatcher`).

Fitting (pilcoV0.9 ``train.m``, with botorch / gpytorch):

1. hyperparameters by maximising the exact marginal likelihood of every output (independent outputs,
   :func:`curbed_exact_nlml`: analytic gradients in log parameters, scipy L-BFGS-B per output; the
   original botorch batched L-BFGS-B on gpytorch's ``ExactMarginalLogLikelihood`` of a multi-output
   ``SingleTaskGP`` is kept as ``fitter="botorch"``, same objective, ~20-50x slower), on inputs
   standardised to zero mean / unit variance and targets divided by their standard
   deviation (*not* centred: the GP keeps a zero prior mean on the raw targets, so the exported
   hyperparameters are exact for the raw data). The marginal likelihood carries pilco's ``hypCurb``
   penalty, ``sum(((log ell - log std(z)) / log(lengthscale_max))**30) +
   ((log sf - log sn) / log(snr_max))**30`` per output, which keeps lengthscales within
   ``[std/100, 100 std]`` and the signal-to-noise ratio ``sf / sn`` below ``1000``; the noise variance has a
   hard floor of ``noise_floor`` (default ``1e-4``) times the target's variance (a noise standard deviation
   of at least 1 % of the target's), as a constraint. The first attempt starts from ``fit(init=...)`` (a
   previous model's hyperparameters, as pilco's ``train.m`` continues from ``gp.hyp``) when given, else
   from pilco's initialisation; retries start from seeded, resampled initial values
   (log-uniform around pilco's initialisation); after ``max_attempts`` failures
   :class:`~sim.errors.ModelFittingError` names the model and the data size.
2. past ``max_exact_points`` training points: the FITC sparse GP (Snelson & Ghahramani 2006, pilco
   ``gp1``) with ``n_inducing`` pseudo-inputs shared by all outputs, optimised with torch L-BFGS on the
   FITC negative log marginal likelihood summed over outputs (analytic gradients), the hyperparameters of
   step 1 held fixed (pilco ``fitc.m``). As pilco's ``train.m``: the first time from a seeded random
   subset of the training inputs for ``inducing_iter`` iterations; when ``fit(init=...)`` carries the
   previous fit's pseudo-inputs (same ``m``), from those for ``inducing_iter_warm`` (by default a third:
   pilco trains "a lot for the first time").
   Hyperparameters are trained on at most ``max_hyp_points`` points (a seeded random subset).

Units: :meth:`GPDynamicsModel.hyperparameters` returns plain (not log) values in raw data units, so
``moment_match(train_inputs, train_targets, **hyperparameters(), inducing=inducing)`` reproduces the model's
GP. Internally the moment matching runs on targets divided by :attr:`GPDynamicsModel.target_scale` (so
FITC's absolute ``1e-6`` ridge on ``K_mm`` is relative to a unit signal variance) and rescales the result.
"""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dynamics_models.moment_match import (
    FITC_RIDGE,
    GPMomentMatcher,
    _sqdist,
    _to_tensor,
    robust_cholesky,
    validate_gaussian,
)
from dynamics_models.trig import trig_moments
from dynamics_models.trig_product import TrigProductMean, parse_term
from sim.errors import ConfigError, DataError, ModelFittingError
from sim.interface import Episode, StateSpace, as_episodes

__all__ = ["GPDynamicsModel", "curbed_exact_nlml", "fitc_nlml", "fitc_nlml_grad"]

logger = logging.getLogger(__name__)
DT = torch.float64
PriorMean = Callable[[Tensor, Tensor], Any]
"""``prior(x (N, S), u (N, F)) -> (N, S)`` predicted state difference, float64 tensors in."""


def fitc_nlml(X: Tensor, Y: Tensor, Z: Tensor, ell: Tensor, sf2: Tensor, sn2: Tensor) -> Tensor:
    """FITC negative log marginal likelihood per output (pilcoV0.9 ``fitc.m``, ``1e-6`` ridge on ``K_mm``).

    Differentiable by autograd in every argument; :func:`fitc_nlml_grad` gives the pseudo-inputs' gradient
    analytically at about half the cost.

    Args:
        X: `n x D` inputs; Y: `n x E` targets; Z: `m x D` shared pseudo-inputs;
        ell: `E x D` lengthscales; sf2: `E` signal variances; sn2: `E` noise variances.

    Returns:
        `E` negative log marginal likelihoods (nats).
    """
    return _fitc_forward(X, Y, Z, ell, sf2, sn2)[0]


def _fitc_forward(
    X: Tensor, Y: Tensor, Z: Tensor, ell: Tensor, sf2: Tensor, sn2: Tensor
) -> tuple[Tensor, dict[str, Tensor]]:
    """:func:`fitc_nlml` and the intermediates :func:`fitc_nlml_grad` reuses."""
    n, m = X.shape[0], Z.shape[0]
    iell = (1.0 / ell)[:, None, :]
    Xs, Zs = X[None] * iell, Z[None] * iell
    eye = torch.eye(m, dtype=X.dtype, device=X.device)
    Kmm = sf2[:, None, None] * torch.exp(-0.5 * _sqdist(Zs, Zs)) + FITC_RIDGE * eye
    Kmn = sf2[:, None, None] * torch.exp(-0.5 * _sqdist(Zs, Xs))
    L = robust_cholesky(Kmm, what=f"FITC K_mm (m = {m}, n = {n})")
    V0 = torch.linalg.solve_triangular(L, Kmn, upper=False)  # L^-1 K_mn
    excess = sf2[:, None] - (V0 * V0).sum(-2)  # E x n: K_nn - Q_nn on the diagonal
    gam = 1.0 + excess.clamp_min(0.0) / sn2[:, None]  # E x n; Lambda = sn2 gam
    V = V0 / gam.sqrt()[:, None, :]
    y = Y.T / gam.sqrt()
    Am = robust_cholesky(
        sn2[:, None, None] * eye + V @ V.transpose(-1, -2), what=f"FITC inner matrix (m = {m})"
    )
    b = torch.linalg.solve_triangular(Am, (V @ y[..., None]), upper=False).squeeze(-1)
    nlml = (
        torch.log(torch.diagonal(Am, dim1=-2, dim2=-1)).sum(-1)
        + 0.5 * (n - m) * torch.log(sn2)
        + 0.5 * torch.log(gam).sum(-1)
        + 0.5 * ((y * y).sum(-1) - (b * b).sum(-1)) / sn2
        + 0.5 * n * math.log(2 * math.pi)
    )
    parts = {"Kmm": Kmm, "Kmn": Kmn, "L": L, "V0": V0, "V": V, "gam": gam, "Am": Am, "b": b,
             "clamped": excess <= 0}
    return nlml, parts


def fitc_nlml_grad(
    X: Tensor, Y: Tensor, Z: Tensor, ell: Tensor, sf2: Tensor, sn2: Tensor
) -> tuple[Tensor, Tensor]:
    """:func:`fitc_nlml` and the gradient of its sum over outputs with respect to the pseudo-inputs.

    Analytic (no autograd graph): with ``C = Q + Lambda`` (``Q = K_nm K_mm^-1 K_mn``, ``Lambda`` the FITC
    diagonal ``sn2 + diag(K_nn - Q)``) and ``W = C^-1 - alpha alpha^T`` (``alpha = C^-1 y``), the NLML's
    differential is ``<B W~, dK_mn> - 1/2 <B W~ B^T, dK_mm>``, ``B = K_mm^-1 K_mn``, ``W~ = W - diag(W)``
    (off the clamped entries); every ``n x n`` product is taken through the Woodbury identity in the
    Cholesky factors the forward pass already holds. The cost is ``O(E m^2 n)``, like the forward pass.

    Args: as :func:`fitc_nlml` (hyperparameters held fixed).

    Returns:
        `E` negative log marginal likelihoods (nats) and the `m x D` gradient of their sum.
    """
    nlml, p = _fitc_forward(X, Y, Z, ell, sf2, sn2)
    L, V0, V, Am, b, gam = p["L"], p["V0"], p["V"], p["Am"], p["b"], p["gam"]

    def lt(A: Tensor, B: Tensor) -> Tensor:  # A^-T B for lower-triangular A
        return torch.linalg.solve_triangular(A.transpose(-1, -2), B, upper=True)

    eye = torch.eye(L.shape[-1], dtype=L.dtype, device=L.device)
    Vt = torch.linalg.solve_triangular(Am, V, upper=False)  # Am^-1 V, E x m x n
    beta = lt(L, lt(Am, b[..., None])).squeeze(-1)  # A^-1 K_mn Lambda^-1 y (A = L Am Am^T L^T / sn2)
    lam = sn2[:, None] * gam  # E x n: Lambda
    alpha = (Y.T - (p["Kmn"] * beta[..., None]).sum(-2)) / lam  # C^-1 y, E x n
    diag_w = (1.0 - (Vt * Vt).sum(-2)) / lam - alpha * alpha  # diag(C^-1) - alpha^2
    diag_w = torch.where(p["clamped"], torch.zeros_like(diag_w), diag_w)
    Va = (V0 * alpha[:, None, :]).sum(-1)  # L^-1 K_mn alpha, E x m
    # L^T G_mn = L^T (B C^-1 - B alpha alpha^T - B diag(w)); B C^-1 = A^-1 K_mn Lambda^-1
    G_mn = lt(L, lt(Am, Vt * gam.rsqrt()[:, None, :]) - Va[..., None] * alpha[:, None, :]
              - V0 * diag_w[:, None, :])
    # L^T G_mm L = -1/2 (I - sn2 (Am Am^T)^-1 - Va Va^T - V0 diag(w) V0^T)
    inner = eye - sn2[:, None, None] * torch.cholesky_inverse(Am) - Va[..., None] * Va[:, None, :] - (
        V0 * diag_w[:, None, :]) @ V0.transpose(-1, -2)
    G_mm = -0.5 * lt(L, lt(L, inner).transpose(-1, -2))
    # chain rule through the squared-exponential kernels (the ridge has no gradient)
    P = G_mn * p["Kmn"]  # E x m x n
    R = G_mm * (p["Kmm"] - FITC_RIDGE * eye)  # E x m x m
    il2 = (1.0 / ell**2)[:, None, :]  # E x 1 x D
    grad = -(Z[None] * P.sum(-1, keepdim=True) - P @ X) * il2
    grad = grad - 2.0 * (Z[None] * R.sum(-1, keepdim=True) - R @ Z) * il2
    return nlml, grad.sum(0)


_JITTERS = (0.0, 1e-8, 1e-7, 1e-6)  # gpytorch psd_safe_cholesky in float64: 1e-8, x10, 3 tries


def curbed_exact_nlml(
    zs: Tensor,
    y: Tensor,
    log_ell: Tensor,
    log_sf2: Tensor,
    log_sn2: Tensor,
    *,
    lengthscale_max: float = 100.0,
    snr_max: float = 1000.0,
    power: int = 30,
    grad: bool = True,
) -> tuple[Tensor, Tensor | None]:
    """Exact negative log marginal likelihood plus ``hypCurb`` penalty, per point, with analytic gradients.

    The objective of the hyperparameter fit (the negative of gpytorch's ``ExactMarginalLogLikelihood``
    with the penalty subtracted, i.e. divided by ``n``) for a batch of independent zero-mean ARD SE GPs
    on standardised inputs (``std(z) = 1``, so the penalty's lengthscale centre is ``log 1 = 0``).

    Args:
        zs: `n x D` (standardised) inputs, shared by the batch; y: `B x n` targets.
        log_ell: `B x D` log lengthscales; log_sf2: `B` log signal variances;
        log_sn2: `B` log noise variances.
        lengthscale_max, snr_max, power: the penalty's limits and exponent.
        grad: also return the gradient.

    Returns:
        `B` losses per point and the `B x (D + 2)` gradient with respect to ``(log_ell, log_sf2, log_sn2)``
        (None when ``grad`` is False).

    Raises:
        RuntimeError: the Cholesky factorisation failed even with jitter up to ``1e-6``.
    """
    n, D = zs.shape
    ell = torch.exp(log_ell)
    sf2, sn2 = torch.exp(log_sf2), torch.exp(log_sn2)
    u = zs[None] / ell[:, None, :]  # B x n x D
    usq = (u * u).sum(-1)
    eye = torch.eye(n, dtype=zs.dtype, device=zs.device)
    sq = (usq[:, :, None] + usq[:, None, :] - 2.0 * (u @ u.transpose(-1, -2))).clamp_min(0.0) * (1 - eye)
    Kf = sf2[:, None, None] * torch.exp(-0.5 * sq)  # B x n x n, noise-free (differentiable: for tests)
    for jitter in _JITTERS:
        K = Kf + (sn2[:, None, None] + jitter) * eye
        L, info = torch.linalg.cholesky_ex(K)
        if not bool(info.any()):
            break
    else:
        raise RuntimeError(f"exact GP Cholesky failed with jitter up to {_JITTERS[-1]} (n = {n})")
    alpha = torch.cholesky_solve(y[..., None], L).squeeze(-1)  # B x n
    logdet_half = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    nlml = 0.5 * (y * alpha).sum(-1) + logdet_half + 0.5 * n * math.log(2 * math.pi)
    c_ell, c_snr = math.log(lengthscale_max), math.log(snr_max)
    r_ell = log_ell / c_ell
    r_snr = 0.5 * (log_sf2 - log_sn2) / c_snr
    pen = (r_ell**power).sum(-1) + r_snr**power
    loss = (nlml + pen) / n
    if not grad:
        return loss, None
    W = torch.cholesky_inverse(L).neg_()
    W.add_(alpha[:, :, None] * alpha[:, None, :])  # alpha alpha' - inv(K)
    tr_W = torch.diagonal(W, dim1=-2, dim2=-1).sum(-1)
    M = W.mul_(Kf)  # (alpha alpha' - inv(K)) o Kf  (W no longer needed)
    s = M.sum(-1)  # B x n
    # d nlml / d log ell_d = -1/2 sum_ij M_ij (u_id - u_jd)^2 = -(s . u_d^2 - u_d' M u_d)
    g_ell = -((s[:, :, None] * u * u).sum(-2) - (u * (M @ u)).sum(-2))
    g_sf2 = -0.5 * s.sum(-1)
    g_sn2 = -0.5 * sn2 * tr_W  # d K / d log sn2 = sn2 I
    g_ell = g_ell + power * r_ell ** (power - 1) / c_ell
    dpen_snr = power * r_snr ** (power - 1) * 0.5 / c_snr
    g = torch.cat([g_ell, (g_sf2 + dpen_snr)[:, None], (g_sn2 - dpen_snr)[:, None]], dim=-1)
    return loss, g / n


@contextlib.contextmanager
def _one_blas_thread():
    """numpy / scipy BLAS on one thread: scipy's L-BFGS-B makes many tiny BLAS calls, and a multi-threaded
    OpenBLAS spends ~10x their cost waking its threads (worse on busy shared cores). Torch is unaffected."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn / scipy installs
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def _torch_threads(n: int):
    """Torch's intra-op threads set to ``n`` for the block (restored after)."""
    before = torch.get_num_threads()
    if before == n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _curbed_mll_class():
    """ExactMarginalLogLikelihood plus pilco's hypCurb penalty (built lazily: gpytorch import is slow)."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    class CurbedExactMLL(ExactMarginalLogLikelihood):
        """Exact MLL minus ``hypCurb`` penalties per batch element (inputs standardised: ``std = 1``)."""

        def __init__(self, likelihood, model, lengthscale_max: float, snr_max: float, power: int = 30):
            super().__init__(likelihood, model)
            self.log_ls_max = math.log(lengthscale_max)
            self.log_snr_max = math.log(snr_max)
            self.power = power

        def _add_other_terms(self, res, params):
            res = super()._add_other_terms(res, params)
            kern = self.model.covar_module
            log_ell = torch.log(kern.base_kernel.lengthscale).squeeze(-2)  # E x D
            lsf = 0.5 * torch.log(kern.outputscale)  # E
            lsn = 0.5 * torch.log(self.likelihood.noise).squeeze(-1)  # E
            pen = ((log_ell / self.log_ls_max) ** self.power).sum(-1)
            pen = pen + ((lsf - lsn) / self.log_snr_max) ** self.power
            return res - pen

    return CurbedExactMLL


def _product_term(
    term: Sequence[Any], state_space: StateSpace, command_dim: int, known: set[int]
) -> list[Any]:
    """A validated ``product_mean`` term ``[state index, a, b, kind, c]`` (indices into ``(x, u)``)."""
    S, width = state_space.dim, state_space.dim + command_dim
    j, a, b, kind, c = parse_term(term, first="state index")
    if not 0 <= j < S or j in known:
        raise ConfigError(
            f"product_mean term {term!r}: the state index must be one of 0..{S - 1} "
            f"({', '.join(state_space.names)}) that the GP models (not a linear_outputs entry)"
        )
    if not (0 <= a < width and 0 <= b < width) or kind not in ("sin", "cos") or not math.isfinite(c):
        raise ConfigError(
            f"product_mean term {term!r}: the factor and angle indices must be in 0..{width - 1}, the "
            "kind 'sin' or 'cos' and the coefficient finite"
        )
    return [j, a, b, str(kind), c]


def _linear_outputs(
    spec: Sequence[Sequence[Any]], state_space: StateSpace, command_dim: int, *,
    what: str = "linear_outputs", all_allowed: bool = False,
) -> list[list[Any]]:
    """Validated ``linear_outputs`` (or ``linear_mean``): ``[[state index, [S + F coefficients]], ...]``
    sorted by index; a ``linear_outputs`` entry may carry a third item, a constant (its map is then
    affine: ``a . (x, u) + c``), kept only where it is not 0."""
    S, width = state_space.dim, state_space.dim + command_dim
    affine = what == "linear_outputs"
    out: dict[int, list[Any]] = {}
    for item in spec:
        try:
            j, coefficients, *rest = item
            j, a, c = int(j), [float(v) for v in coefficients], [float(v) for v in rest]
        except (TypeError, ValueError):
            c = [math.nan]
        if len(c) > int(affine) or not all(math.isfinite(v) for v in c):
            extra = ", and optionally a constant" if affine else ""
            raise ConfigError(
                f"{what} entry {item!r}: each is (state index, {width} coefficients over (x, u){extra})"
            ) from None
        if not 0 <= j < S or j in out or len(a) != width or not all(math.isfinite(v) for v in a):
            raise ConfigError(
                f"{what} entry {item!r}: the state index must be a distinct one of 0..{S - 1} "
                f"({', '.join(state_space.names)}) and the {width} coefficients finite"
            )
        out[j] = [a, *(v for v in c if v != 0.0)]
    if len(out) == S and not all_allowed:
        raise ConfigError("linear_outputs covers every state entry: the GP would model nothing")
    return [[j, *out[j]] for j in sorted(out)]


class GPDynamicsModel:
    """GP model of ``Delta = x_{t+1} - x_t`` given ``(x_t, u_t)``, with analytic moment propagation.

    Args:
        state_space: the robot's state layout; its ``angle_indices`` enter the GP as sin/cos.
        command_dim: number of command entries ``F``.
        max_exact_points: above this many training points the FITC sparse GP is used.
        n_inducing: FITC pseudo-inputs (shared by all outputs); None: ``max_exact_points`` (pilco's choice
            of a constant propagation cost past the threshold).
        seed: seeds the hyperparameter retries, the pseudo-input initialisation and the data subsets.
        noise_floor: minimum noise variance as a fraction of each target's variance.
        snr_max: signal-to-noise ratio limit ``sf / sn`` of the hypCurb penalty (pilco: 1000).
        lengthscale_max: lengthscale limit, in input standard deviations, of the penalty (pilco: 100).
        max_attempts: hyperparameter fits tried (first from pilco's initialisation, then resampled) until
            one lands inside the penalty's box (``sf / sn <= 1.5 snr_max``, ``ell <= 1.5 lengthscale_max``).
        restarts: resampled fits that always run after the first; the best penalised marginal likelihood
            wins (guards against small-data optima where a short lengthscale interpolates the noise).
        max_iter: L-BFGS-B iterations per hyperparameter fit.
        inducing_iter: L-BFGS iterations for the pseudo-inputs when they start from a random subset.
        inducing_iter_warm: L-BFGS iterations when they start from ``fit(init=...)``'s pseudo-inputs; None:
            a third of ``inducing_iter`` (100 by default).
        max_hyp_points: at most this many (seeded random) points are used to train hyperparameters.
        warm_start: whether :meth:`fit` starts the first hyperparameter attempt from the ``init=`` it is
            given (a previous model's hyperparameters, as pilco's ``train.m`` does); False ignores ``init``.
        fitter: ``"direct"`` (default): scipy L-BFGS-B per output on :func:`curbed_exact_nlml` (analytic
            gradients, log parameters, the noise floor as a bound); ``"botorch"``: the original botorch /
            gpytorch batched fit (same objective and constraints; ~20-50x slower), kept for comparison.
        ignored_states: names of state entries the dynamics do not depend on, left out of the GP inputs
            (pilcoV0.9's ``dyni`` lists the entries kept). The model still predicts their differences.
            For example ``("yaw",)`` for a swimmer at fixed depth in still water, whose dynamics are the
            same at every heading: data gathered at one heading then informs every other.
        command_phases: periodic-command phases that enter the GP inputs as sin/cos: each
            ``(frequency_index, phase_index, period)`` adds ``psi = 2 pi period u[frequency_index] +
            u[phase_index]`` (radians; the phase a periodic command ``A sin(2 pi f t + phi)`` started at the
            control instant reaches one period later). A swimmer's flipper angle at the next control instant
            is ``A sin(psi) + b``: smooth in ``sin psi``, far too fast in ``f`` for the kernel. ``psi`` is
            linear in the command, so its sin/cos moments under a Gaussian input stay exact.
        linear_outputs: state entries whose difference is a known linear function of the state and
            command, ``Delta_j = a_j . (x, u) [+ c_j]``: each ``(state_index, a_j)`` with ``S + F``
            coefficients, or ``(state_index, a_j, c_j)`` with a constant (a PLC phase whose frequency is
            held fixed advances by the same ``2 pi T f`` every period).
            They are not fitted: :meth:`predict` and :meth:`predict_moments` give them exactly (zero
            noise; under a Gaussian ``(x, u)`` a linear map's moments and its covariance with the GP's
            outputs are exact), and the GP models the other entries (:attr:`outputs`). A PLC oscillator
            phase advances by ``2 pi T f`` over a control period ``T`` (``sim.plc.plc_phase_advances``).
            :meth:`fit` checks that the training data obey the map. ``()``: every entry is modelled.
        linear_mean: a linear prior mean for modelled entries, ``E[Delta_j] = a_j . (x, u)`` before the
            data: each ``(state_index, a_j)`` with ``S + F`` coefficients; the GP learns the residual
            ``Delta_j - a_j . (x, u)``, so far from the data the prediction reverts to the map instead of to
            zero (e.g. an angle's change over a control period ``T`` is about ``T`` times its rate: a
            sustained rotation the data have not shown at this angle still goes on in the model). Its
            moments under a Gaussian ``(x, u)`` and its covariance with the GP's outputs are exact, as for
            ``linear_outputs``. With a GP ``prior_mean`` the two models must have the same ``linear_mean``
            (the prior's posterior mean carries it). ``()``: a zero prior mean (pilcoV0.9).
        product_mean: a prior mean of products for modelled entries: each ``(state_index, a, b, kind, c)``
            adds ``c * z_a * trig(z_b)`` to ``E[Delta_j]`` (``z = (x, u)``, ``a`` and ``b`` indices into it,
            ``kind`` ``"sin"`` or ``"cos"``); an entry may have several terms, and a ``linear_mean`` too.
            A rigid body's Euler-angle rates are such sums of its body rates (at zero pitch the heading
            turns at ``q sin(roll) + r cos(roll)``: the same body yaw rate turns it the other way upside
            down), so the GP learns only what the kinematics leave. Exact mean, covariance and
            ``Cov[(x, u), .]`` (:class:`~dynamics_models.trig_product.TrigProductMean`); its covariance
            with the GP's outputs through its expected gradient, as the sin/cos inputs are chained. With
            a GP ``prior_mean`` the two models must have the same ``product_mean``. ``()``: none.
        prior_mean: None (zero prior mean), a fitted :class:`GPDynamicsModel` (e.g. fitted to simulator
            data; its posterior mean is used as this model's prior mean, and :meth:`predict_moments` stays
            exact), or a callable ``prior(x (N, S), u (N, F)) -> (N, S)`` on float64 tensors (then only
            :meth:`predict` is available, not :meth:`predict_moments`). The GP learns ``Delta - prior``.
        name: used in messages.

    Raises:
        ConfigError: invalid options.
    """

    def __init__(
        self,
        state_space: StateSpace,
        command_dim: int,
        *,
        max_exact_points: int = 300,
        n_inducing: int | None = None,
        seed: int = 0,
        noise_floor: float = 1e-4,
        snr_max: float = 1000.0,
        lengthscale_max: float = 100.0,
        max_attempts: int = 5,
        restarts: int = 0,
        max_iter: int = 500,
        inducing_iter: int = 300,
        inducing_iter_warm: int | None = None,
        max_hyp_points: int = 1000,
        warm_start: bool = True,
        fitter: str = "direct",
        ignored_states: Sequence[str] = (),
        command_phases: Sequence[Sequence[float]] = (),
        linear_outputs: Sequence[Sequence[Any]] = (),
        linear_mean: Sequence[Sequence[Any]] = (),
        product_mean: Sequence[Sequence[Any]] = (),
        prior_mean: GPDynamicsModel | PriorMean | None = None,
        name: str = "dynamics GP",
    ) -> None:
        if not isinstance(state_space, StateSpace):
            raise ConfigError(
                f"state_space must be a sim.interface.StateSpace, got {type(state_space).__name__}"
            )
        if int(command_dim) < 0:
            raise ConfigError(f"command_dim must be >= 0, got {command_dim}")
        if max_exact_points < 1 or (n_inducing is not None and n_inducing < 1):
            raise ConfigError(
                f"max_exact_points ({max_exact_points}) and n_inducing ({n_inducing}) must be >= 1"
            )
        if not 0 < noise_floor < 1:
            raise ConfigError(f"noise_floor is a variance fraction in (0, 1), got {noise_floor}")
        if snr_max <= 1 or lengthscale_max <= 1 or max_attempts < 1:
            raise ConfigError("snr_max and lengthscale_max must exceed 1 and max_attempts must be >= 1")
        if inducing_iter < 1 or (inducing_iter_warm is not None and inducing_iter_warm < 1):
            raise ConfigError(
                f"inducing_iter ({inducing_iter}) and inducing_iter_warm ({inducing_iter_warm}) must be >= 1"
            )
        if fitter not in ("direct", "botorch"):
            raise ConfigError(f"fitter must be 'direct' or 'botorch', got {fitter!r}")
        if not 0 <= restarts < max_attempts:
            raise ConfigError(f"restarts ({restarts}) must be in 0..max_attempts-1 ({max_attempts - 1})")
        if isinstance(ignored_states, str):
            ignored_states = (ignored_states,)
        ignored = tuple(str(n) for n in ignored_states)
        unknown = [n for n in ignored if n not in state_space.names]
        if unknown or len(set(ignored)) != len(ignored) or len(ignored) == state_space.dim:
            raise ConfigError(
                f"ignored_states {list(ignored)}: must be distinct names of state entries "
                f"({', '.join(state_space.names)}), not all of them; unknown: {unknown}"
            )
        phases = [(int(f), int(p), float(T)) for f, p, T in command_phases]
        F = int(command_dim)
        if any(not (0 <= f < F and 0 <= p < F and f != p and T > 0) for f, p, T in phases):
            raise ConfigError(
                f"command_phases {list(command_phases)}: each is (frequency index, phase index, period > 0) "
                f"with distinct indices in 0..{int(command_dim) - 1}"
            )
        linear = _linear_outputs(linear_outputs, state_space, F)
        lin_mean = _linear_outputs(linear_mean, state_space, F, what="linear_mean", all_allowed=True)
        both = sorted({e[0] for e in linear} & {j for j, _ in lin_mean})
        if both:
            raise ConfigError(
                f"linear_mean and linear_outputs both name {[state_space.names[j] for j in both]}: an entry"
                " is either known exactly (linear_outputs) or modelled around a linear prior mean"
            )
        known_ = {e[0] for e in linear}
        products = [_product_term(t, state_space, F, known_) for t in product_mean]
        if isinstance(prior_mean, GPDynamicsModel):
            if prior_mean.options.get("product_mean", []) != products:
                raise ConfigError(
                    f"prior_mean {prior_mean.name!r} has another product_mean than this model: the prior's "
                    "posterior mean carries its product mean, so the two must agree"
                )
            if prior_mean.options.get("linear_outputs", []) != linear:
                raise ConfigError(
                    f"prior_mean {prior_mean.name!r} has other linear_outputs than this model: the analytic "
                    "sum of the two needs the same modelled outputs"
                )
            if prior_mean.options.get("linear_mean", []) != lin_mean:
                raise ConfigError(
                    f"prior_mean {prior_mean.name!r} has another linear_mean than this model: the prior's "
                    "posterior mean carries its linear mean, so the two must agree"
                )
            if [tuple(c) for c in prior_mean.options.get("command_phases", ())] != phases:
                raise ConfigError(f"prior_mean {prior_mean.name!r} has other command_phases than this model")
            if prior_mean.state_space != state_space or prior_mean.command_dim != command_dim:
                raise ConfigError(f"prior_mean {prior_mean.name!r} models a different state/command layout")
            theirs = list(prior_mean.options.get("ignored_states", ()))
            if tuple(theirs) != ignored:
                raise ConfigError(
                    f"prior_mean {prior_mean.name!r} ignores states {theirs} but this model ignores "
                    f"{list(ignored)}: the analytic sum of the two needs the same GP inputs"
                )
            if not prior_mean.is_fitted:
                raise ConfigError(f"prior_mean {prior_mean.name!r} must be fitted first")
        elif prior_mean is not None and not callable(prior_mean):
            raise ConfigError(
                "prior_mean must be None, a fitted GPDynamicsModel or a callable (x, u) -> Delta"
            )
        elif prior_mean is not None and (lin_mean or products):
            raise ConfigError(
                "linear_mean or product_mean with a callable prior_mean: put them in the callable"
            )
        self.state_space = state_space
        self.command_dim = int(command_dim)
        self.options = {
            "max_exact_points": int(max_exact_points),
            "n_inducing": int(n_inducing) if n_inducing is not None else int(max_exact_points),
            "seed": int(seed),
            "noise_floor": float(noise_floor),
            "snr_max": float(snr_max),
            "lengthscale_max": float(lengthscale_max),
            "max_attempts": int(max_attempts),
            "restarts": int(restarts),
            "max_iter": int(max_iter),
            "inducing_iter": int(inducing_iter),
            "inducing_iter_warm": int(inducing_iter_warm) if inducing_iter_warm is not None
            else max(1, int(inducing_iter) // 3),
            "max_hyp_points": int(max_hyp_points),
            "warm_start": bool(warm_start),
            "fitter": str(fitter),
            "ignored_states": list(ignored),
            "command_phases": [list(c) for c in phases],
        }
        if linear:  # only when set: saved models and their options stay as they were without it
            self.options["linear_outputs"] = linear
        if lin_mean:
            self.options["linear_mean"] = lin_mean
        if products:
            self.options["product_mean"] = products
        self.prior_mean = prior_mean
        self.name = name
        S = state_space.dim
        skip = {state_space.names.index(n) for n in ignored}
        self._angles = [i for i in state_space.angle_indices if i not in skip]  # angles in the GP inputs
        self._plain = [i for i in range(S) if i not in set(state_space.angle_indices) | skip]
        # psi = W (x, u): one row per command phase
        W = torch.zeros(len(phases), S + int(command_dim), dtype=DT)
        for k, (f, p, T) in enumerate(phases):
            W[k, S + f], W[k, S + p] = 2.0 * math.pi * T, 1.0
        self._phase_map = W
        known = [e[0] for e in linear]
        self._known = known
        self._outputs = [j for j in range(S) if j not in set(known)]
        # where each state entry sits in [GP outputs, linear outputs]: the join's permutation, once
        self._join_order = torch.tensor(self._outputs + known, dtype=torch.long).argsort()
        self._linear_map = torch.tensor([e[1] for e in linear], dtype=DT).reshape(len(linear), self.input_dim)
        self._linear_bias = torch.tensor([e[2] if len(e) > 2 else 0.0 for e in linear], dtype=DT)
        # the linear prior mean of the GP outputs, E x (S + F) (zero rows for outputs without one)
        mean_map = torch.zeros(len(self._outputs), self.input_dim, dtype=DT)
        for j, a in lin_mean:
            mean_map[self._outputs.index(j)] = torch.tensor(a, dtype=DT)
        self._mean_map = mean_map if lin_mean else None
        self._product = TrigProductMean(
            [(self._outputs.index(j), a, b, kind, c) for j, a, b, kind, c in products], self.input_dim,
            len(self._outputs),
        ) if products else None
        self._state: dict[str, Tensor | None] | None = None
        self._matcher: GPMomentMatcher | None = None
        self.fit_log: list[str] = []
        self._last_evals: int | None = None

    # -- layout ----------------------------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        """``S``."""
        return self.state_space.dim

    @property
    def outputs(self) -> list[int]:
        """State entries the GP models (all ``S`` unless ``linear_outputs`` gives some exactly), in order:
        the rows of :meth:`hyperparameters` and the columns of :attr:`train_targets`."""
        return list(self._outputs)

    @property
    def input_dim(self) -> int:
        """``D_in = S + F``: the state + command vector that :meth:`predict_moments` takes."""
        return self.state_dim + self.command_dim

    @property
    def gp_input_dim(self) -> int:
        """``D_gp``: the state entries not ignored (each angle as its sin and cos), sin and cos of each
        command phase, and the ``F`` commands."""
        return len(self._plain) + 2 * (len(self._angles) + self._phase_map.shape[0]) + self.command_dim

    @property
    def gp_input_names(self) -> list[str]:
        """Names of the GP input entries, in order."""
        names = [self.state_space.names[i] for i in self._plain]
        for i in self._angles:
            names += [f"sin({self.state_space.names[i]})", f"cos({self.state_space.names[i]})"]
        for f, p, T in self.options["command_phases"]:
            psi = f"2pi*{T:g}*u[{f}]+u[{p}]"
            names += [f"sin({psi})", f"cos({psi})"]
        return names + [f"u[{k}]" for k in range(self.command_dim)]

    def gp_inputs(self, x: Any, u: Any) -> Tensor:
        """GP inputs ``z`` `N x D_gp` from states `N x S` (angles in radians) and commands `N x F`."""
        x = _to_tensor(x, "x")
        u = _to_tensor(u, "u", x.device)
        parts = [x[..., self._plain]]
        a = x[..., self._angles]
        if self._phase_map.shape[0]:
            a = torch.cat([a, torch.cat([x, u], dim=-1) @ self._phase_map.to(x.device).T], dim=-1)
        if a.shape[-1]:
            parts.append(torch.stack([torch.sin(a), torch.cos(a)], dim=-1).flatten(-2))
        parts.append(u)
        return torch.cat(parts, dim=-1)

    # -- state -----------------------------------------------------------------------------------------------
    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` (or :meth:`from_dict`) has set the model up."""
        return self._state is not None

    def _require_fitted(self) -> dict[str, Tensor | None]:
        if self._state is None:
            raise ConfigError(f"{self.name} is not fitted; call fit(episodes) first")
        return self._state

    @property
    def sparse(self) -> bool:
        """True when the model uses the FITC approximation."""
        return self._require_fitted()["inducing"] is not None

    @property
    def num_data(self) -> int:
        """Number of training transitions."""
        return int(self._require_fitted()["train_inputs"].shape[0])

    @property
    def train_inputs(self) -> Tensor:
        """`n x D_gp` GP training inputs (raw units, angles as sin/cos)."""
        return self._require_fitted()["train_inputs"]

    @property
    def train_targets(self) -> Tensor:
        """`n x E` GP training targets of the modelled :attr:`outputs`: ``Delta`` minus the prior mean (raw
        units)."""
        return self._require_fitted()["train_targets"]

    @property
    def inducing(self) -> Tensor | None:
        """`m x D_gp` FITC pseudo-inputs (raw units), or None for the exact GP."""
        return self._require_fitted()["inducing"]

    @property
    def target_scale(self) -> Tensor:
        """`E` target standard deviations (the modelled :attr:`outputs`) the targets are divided by inside
        the model."""
        return self._require_fitted()["target_scale"]

    def hyperparameters(self) -> dict[str, Tensor]:
        """Plain-valued hyperparameters in raw data units.

        Returns:
            ``lengthscales`` `E x D_gp` (units of the GP inputs), ``signal_var`` `E` and ``noise_var`` `E`
            (units of ``Delta`` squared): the keyword arguments of :func:`moment_match`. One row per
            modelled output (:attr:`outputs`: all ``S`` state entries unless ``linear_outputs`` is set).
        """
        st = self._require_fitted()
        return {
            "lengthscales": st["lengthscales"],
            "signal_var": st["signal_var"],
            "noise_var": st["noise_var"],
        }

    def noise_variances(self) -> Tensor:
        """`S` noise variances of every state entry's difference (units squared): the fitted ones, and 0
        for the ``linear_outputs``, which are exact."""
        noise = self._require_fitted()["noise_var"]
        out = torch.zeros(self.state_dim, dtype=noise.dtype)
        out[self._outputs] = noise
        return out

    def warm_start_state(self) -> dict[str, Tensor]:
        """What a refit continues from (``fit(init=...)``): :meth:`hyperparameters`, plus ``inducing``
        (`m x D_gp`, raw units) when the model is sparse."""
        out = dict(self.hyperparameters())
        if self.sparse:
            out["inducing"] = self.inducing
        return out

    # -- fitting ---------------------------------------------------------------------------------------------
    def fit(
        self, episodes: Sequence[Episode], *, init: GPDynamicsModel | dict[str, Any] | None = None
    ) -> GPDynamicsModel:
        """Fit hyperparameters (and pseudo-inputs past the sparse threshold) to the episodes' transitions.

        Args:
            episodes: experience; every transition ``(x_t, u_t) -> x_{t+1}`` is a training point.
            init: warm start (used unless the model was built with ``warm_start=False``): a fitted
                :class:`GPDynamicsModel` of the same layout, or its :meth:`warm_start_state` /
                :meth:`hyperparameters` dict (raw units; tensors, arrays or lists). The first
                hyperparameter attempt starts there instead of at pilco's initialisation (which becomes
                the second attempt); pseudo-inputs in it (``inducing``, when their number is this fit's
                ``m``) start the FITC optimisation, which then runs ``inducing_iter_warm`` iterations.
                Refitting on a superset of the previous data, this typically needs a fraction of the
                L-BFGS iterations. The result is a deterministic function of the data, the seed and
                ``init``.

        Returns:
            ``self``, fitted.

        Raises:
            DataError: no transitions, wrong dimensions, NaN/inf (naming episode and step).
            ModelFittingError: every hyperparameter fit failed (names the model and data size).
            ConfigError: ``init`` does not match this model's layout or holds invalid values.
        """
        warm = self._warm_hyperparameters(init) if self.options["warm_start"] else None
        eps = as_episodes(episodes)
        if not eps:
            raise DataError(f"{self.name}: fit needs at least one episode")
        S, F = self.state_dim, self.command_dim
        if eps[0].states.shape[1] != S or eps[0].commands.shape[1] != F:
            raise DataError(
                f"{self.name}: episodes have state dim {eps[0].states.shape[1]} and command dim "
                f"{eps[0].commands.shape[1]}; the model expects {S} ({', '.join(self.state_space.names)}) "
                f"and {F}"
            )
        x = torch.as_tensor(np.concatenate([e.states[:-1] for e in eps]), dtype=DT)
        u = torch.as_tensor(np.concatenate([e.commands for e in eps]), dtype=DT).reshape(len(x), F)
        delta = torch.as_tensor(np.concatenate([np.diff(e.states, axis=0) for e in eps]), dtype=DT)
        if len(x) == 0:
            raise DataError(f"{self.name}: the episodes hold no transitions (every episode has T = 0)")
        if self._known:
            self._check_linear(eps, x, u, delta)
        y = delta[:, self._outputs] - self._prior_at(x, u)[:, self._outputs]
        if not bool(torch.isfinite(y).all()):
            raise DataError(f"{self.name}: the prior mean returned non-finite values on the training data")
        z = self.gp_inputs(x, u)
        self._fit_arrays(z, y, warm)
        return self

    def _check_linear(self, eps: Sequence[Episode], x: Tensor, u: Tensor, delta: Tensor) -> None:
        """DataError naming the first episode and step where a ``linear_outputs`` entry's difference is not
        its map's value (relative tolerance 1e-6)."""
        pred = torch.cat([x, u], dim=-1) @ self._linear_map.T + self._linear_bias
        actual = delta[:, self._known]
        bad = (actual - pred).abs() > 1e-9 + 1e-6 * actual.abs()
        if bool(bad.any()):
            row, col = (int(v) for v in bad.nonzero()[0])
            lengths = np.cumsum([e.length for e in eps])
            ep = int(np.searchsorted(lengths, row, side="right"))
            step = row - (int(lengths[ep - 1]) if ep else 0)
            name = self.state_space.names[self._known[col]]
            raise DataError(
                f"{self.name}: episode {ep}, step {step}: {name} changed by {float(actual[row, col]):.6g} "
                f"but its linear_outputs map gives {float(pred[row, col]):.6g}; the map must hold exactly on "
                f"the data (or leave {name} to the GP)"
            )

    def _warm_hyperparameters(
        self, init: GPDynamicsModel | dict[str, Any] | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None] | None:
        """Validated raw-unit ``(lengthscales S x D_gp, signal_var S, noise_var S, inducing m x D_gp or
        None)`` from ``init``."""
        if init is None:
            return None
        if isinstance(init, GPDynamicsModel):
            if init.state_space != self.state_space or init.command_dim != self.command_dim:
                raise ConfigError(
                    f"{self.name}: init model {init.name!r} has a different state/command layout"
                )
            init = init.warm_start_state()
        if not isinstance(init, dict) or not {"lengthscales", "signal_var", "noise_var"} <= set(init):
            raise ConfigError(
                f"{self.name}: init must be a fitted GPDynamicsModel or a dict with lengthscales, signal_var "
                "and noise_var"
            )
        E, D = len(self._outputs), self.gp_input_dim
        out = []
        for key, shape in (("lengthscales", (E, D)), ("signal_var", (E,)), ("noise_var", (E,))):
            t = torch.as_tensor(np.asarray(init[key], dtype=np.float64), dtype=DT).clone()
            if tuple(t.shape) != shape:
                raise ConfigError(f"{self.name}: init {key} has shape {tuple(t.shape)}; expected {shape}")
            if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
                raise ConfigError(f"{self.name}: init {key} must be finite and positive")
            out.append(t)
        inducing = init.get("inducing")
        if inducing is not None:
            inducing = torch.as_tensor(np.asarray(inducing, dtype=np.float64), dtype=DT).clone()
            if inducing.ndim != 2 or inducing.shape[1] != D or not bool(torch.isfinite(inducing).all()):
                raise ConfigError(
                    f"{self.name}: init inducing has shape {tuple(inducing.shape)} (finite values, m x {D} "
                    "expected)"
                )
        return out[0], out[1], out[2], inducing

    def _prior_at(self, x: Tensor, u: Tensor) -> Tensor:
        """`N x S` prior mean of ``Delta``: a GP prior's posterior mean (its linear mean included), the
        callable's value, or the linear mean (zero without one)."""
        if isinstance(self.prior_mean, GPDynamicsModel):
            return self.prior_mean.predict(x, u)[0]
        if self.prior_mean is None:
            out = torch.zeros_like(x)
            xu = torch.cat([x, u], dim=-1)
            if self._mean_map is not None:
                out[:, self._outputs] = xu @ self._mean_map.to(x.device).T
            if self._product is not None:
                out[:, self._outputs] = out[:, self._outputs] + self._product(xu)
            return out
        out = _to_tensor(self.prior_mean(x, u), "prior_mean(x, u)")
        if out.shape != x.shape:
            raise DataError(f"prior_mean(x, u) returned shape {tuple(out.shape)}; expected {tuple(x.shape)}")
        return out

    def _fit_arrays(
        self, z: Tensor, y: Tensor, warm: tuple[Tensor, Tensor, Tensor, Tensor | None] | None = None
    ) -> None:
        """Fit to GP inputs `n x D_gp` and targets `n x S` (raw units); ``warm``: raw-unit start values."""
        opts = self.options
        n, D = z.shape
        gen = torch.Generator().manual_seed(opts["seed"])
        z_mu, z_sd = z.mean(0), z.std(0) if n > 1 else torch.ones(D, dtype=DT)
        z_sd = torch.where(z_sd > 1e-12, z_sd, torch.ones_like(z_sd))
        # targets divided by their standard deviation, not centred (zero-mean GP); a target with zero
        # variance falls back to its root mean square, then to 1
        y_rms = y.pow(2).mean(0).sqrt()
        y_sd = y.std(0) if n > 1 else torch.zeros_like(y_rms)
        y_sd = torch.where(y_sd > 1e-12 * y_rms, y_sd, y_rms)
        y_sd = torch.where(y_sd > 0, y_sd, torch.ones_like(y_sd))
        ms_ratio = (y_rms / y_sd) ** 2  # mean square in scaled units (>= 1 up to n/(n-1))
        zs, ys = (z - z_mu) / z_sd, y / y_sd
        hyp_idx = torch.arange(n)
        if n > opts["max_hyp_points"]:
            hyp_idx = torch.randperm(n, generator=gen)[: opts["max_hyp_points"]].sort().values
        warm_s = None
        if warm is not None:  # to the scaled units of this data
            warm_s = (warm[0] / z_sd, warm[1] / y_sd**2, warm[2] / y_sd**2)
        ell_s, sf2_s, sn2_s = self._fit_hyperparameters(zs[hyp_idx], ys[hyp_idx], ms_ratio, gen, warm_s)
        ell = ell_s * z_sd  # raw units
        inducing = None
        if n > opts["max_exact_points"]:
            m = min(opts["n_inducing"], n)
            if warm is not None and warm[3] is not None and warm[3].shape[0] == m:
                Zs0, iters = (warm[3] - z_mu) / z_sd, opts["inducing_iter_warm"]
            else:
                Zs0, iters = zs[torch.randperm(n, generator=gen)[:m]].clone(), opts["inducing_iter"]
            Zs = self._fit_inducing(zs, ys, Zs0, ell_s, sf2_s, sn2_s, iters)
            inducing = Zs * z_sd + z_mu
        self._state = {
            "train_inputs": z,
            "train_targets": y,
            "lengthscales": ell,
            "signal_var": sf2_s * y_sd**2,
            "noise_var": sn2_s * y_sd**2,
            "inducing": inducing,
            "target_scale": y_sd,
        }
        self._build_matcher()

    def _fit_hyperparameters(
        self,
        zs: Tensor,
        ys: Tensor,
        ms_ratio: Tensor,
        gen: torch.Generator,
        warm: tuple[Tensor, Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Penalised type-II ML on scaled data; returns `E x D` lengthscales, `E` sf2, `E` sn2 (scaled units).

        ``ms_ratio`` `E` is each scaled target's mean square: the zero-mean GP's initial signal variance
        (pilco initialises ``sf`` at the targets' standard deviation, which under-covers a target with a
        large mean and can leave the fit in a noise-explains-the-offset optimum). ``warm`` (scaled
        ``ell``, ``sf2``, ``sn2``), when given, is the first attempt's starting point (pilco ``train.m``
        continues from the previous hyperparameters); pilco's initialisation then comes second.
        """
        opts = self.options
        n, D = zs.shape
        E = ys.shape[1]
        floor = opts["noise_floor"]
        run = self._run_botorch if opts["fitter"] == "botorch" else self._run_direct
        best: tuple[float, Tensor, Tensor, Tensor] | None = None
        errors = []
        n_fixed = 1 if warm is None else 2  # deterministic starts before the resampled ones
        for attempt in range(opts["max_attempts"]):
            if warm is not None and attempt == 0:
                ell0, sf0, sn0 = (t.clone() for t in warm)
                sn0 = sn0.clamp_min(floor * (1 + 1e-6))
            elif attempt < n_fixed:  # pilco train.m: ell = std(z), sn = std(y) / 10; sf² = mean(y²)
                ell0 = torch.ones(E, D, dtype=DT)
                sf0 = ms_ratio.clone()
                sn0 = torch.full((E,), 0.01, dtype=DT).clamp_min(2 * floor)
            else:
                ell0 = torch.exp(
                    torch.empty(E, D, dtype=DT).uniform_(math.log(0.3), math.log(5.0), generator=gen)
                )
                sf0 = ms_ratio * torch.exp(
                    torch.empty(E, dtype=DT).uniform_(math.log(0.3), math.log(3.0), generator=gen)
                )
                sn0 = torch.exp(
                    torch.empty(E, dtype=DT).uniform_(math.log(1e-3), math.log(0.3), generator=gen)
                ).clamp_min(2 * floor)
            try:
                ell, sf2, sn2, loss = run(zs, ys, ell0, sf0, sn0, attempt)
            except (ModelFittingError, RuntimeError, ValueError) as exc:
                errors.append(f"attempt {attempt + 1}: {type(exc).__name__}: {exc}")
                continue
            total = float(loss.sum())
            ok = all(bool(torch.isfinite(t).all()) for t in (ell, sf2, sn2)) and math.isfinite(total)
            msg = f"{self.name} hyperparameter attempt {attempt + 1}: loss/point {total:.4g}"
            if self._last_evals is not None:
                msg += f" ({self._last_evals} evaluations)"
            self.fit_log.append(msg)
            logger.info(msg)
            if not ok:
                errors.append(f"attempt {attempt + 1}: non-finite result")
                continue
            if best is None or total < best[0]:
                best = (total, ell, sf2, sn2)
            # accept the first fit inside the penalty's intended box; otherwise keep trying
            snr = (sf2 / sn2).sqrt()
            in_box = bool((snr <= opts["snr_max"] * 1.5).all()) and bool(
                (ell <= 1.5 * opts["lengthscale_max"]).all()
            )
            if in_box and attempt >= opts["restarts"]:
                break
        if best is None:
            raise ModelFittingError(
                f"{self.name}: hyperparameter fitting failed in all {opts['max_attempts']} attempts on "
                f"n = {n} points with D = {D} inputs and E = {E} outputs: " + "; ".join(errors[-3:])
            )
        return best[1], best[2], best[3]

    def _run_direct(
        self, zs: Tensor, ys: Tensor, ell0: Tensor, sf0: Tensor, sn0: Tensor, attempt: int
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One fit: scipy L-BFGS-B per output on :func:`curbed_exact_nlml` (log parameters, analytic
        gradients, ``log sn2 >= log noise_floor`` as a bound).

        The outputs' fits are independent: they run side by side on ``torch.get_num_threads()`` Python
        threads, each with one torch thread (torch releases the GIL inside its operations; at ``n`` of a few
        hundred, two threads inside one ``n x n`` operation gain much less than two operations at once). The
        results do not depend on the thread count.

        Returns ``ell``, ``sf2``, ``sn2`` and the `E` losses per point (scaled units)."""
        from concurrent.futures import ThreadPoolExecutor

        from scipy.optimize import minimize

        opts = self.options
        n, D = zs.shape
        E = ys.shape[1]
        lo = math.log(opts["noise_floor"])
        bounds = [(None, None)] * (D + 1) + [(lo, None)]
        kw = {"lengthscale_max": opts["lengthscale_max"], "snr_max": opts["snr_max"]}
        theta0 = torch.cat([ell0.log(), sf0.log()[:, None], sn0.log()[:, None]], dim=-1)
        yt = ys.T.contiguous()

        def fit_output(e: int) -> tuple[Tensor, Tensor, int]:
            ye = yt[e : e + 1]

            def fun(th: np.ndarray) -> tuple[float, np.ndarray]:
                t = torch.from_numpy(th)[None]
                loss, g = curbed_exact_nlml(zs, ye, t[:, :D], t[:, D], t[:, D + 1], **kw)
                return float(loss[0]), g[0].numpy()

            res = minimize(
                fun, theta0[e].numpy(), jac=True, method="L-BFGS-B", bounds=bounds,
                options={"maxiter": opts["max_iter"]},
            )
            if not res.success:
                logger.debug("%s attempt %d output %d: %s", self.name, attempt, e, res.message)
            th = torch.as_tensor(res.x, dtype=DT)
            th[D + 1] = th[D + 1].clamp_min(lo)
            t = th[None]
            loss = curbed_exact_nlml(zs, ye, t[:, :D], t[:, D], t[:, D + 1], grad=False, **kw)[0][0]
            return th, loss, int(res.nfev)

        workers = max(1, min(E, torch.get_num_threads()))
        with _one_blas_thread(), _torch_threads(1):
            if workers == 1:
                fits = [fit_output(e) for e in range(E)]
            else:
                with ThreadPoolExecutor(workers, thread_name_prefix="gp-fit") as pool:
                    fits = list(pool.map(fit_output, range(E)))
        out = torch.stack([th for th, _, _ in fits])
        losses = torch.stack([loss for _, loss, _ in fits])
        self._last_evals = sum(k for _, _, k in fits)
        # the noise bound is on log sn2: keep the floor exact after exp()
        sn2 = torch.exp(out[:, D + 1]).clamp_min(opts["noise_floor"])
        return torch.exp(out[:, :D]), torch.exp(out[:, D]), sn2, losses

    def _run_botorch(
        self, zs: Tensor, ys: Tensor, ell0: Tensor, sf0: Tensor, sn0: Tensor, attempt: int
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One fit with botorch's batched L-BFGS-B on gpytorch's ExactMarginalLogLikelihood plus the penalty
        (the original implementation, kept selectable with ``fitter="botorch"`` for comparison)."""
        import gpytorch
        from botorch.exceptions.errors import ModelFittingError as BotorchFittingError
        from botorch.exceptions.warnings import InputDataWarning, OptimizationWarning
        from botorch.fit import fit_gpytorch_mll
        from botorch.models import SingleTaskGP
        from gpytorch.constraints import GreaterThan
        from gpytorch.kernels import RBFKernel, ScaleKernel
        from gpytorch.likelihoods import GaussianLikelihood
        from gpytorch.means import ZeroMean

        opts = self.options
        n, D = zs.shape
        E = ys.shape[1]
        floor = opts["noise_floor"]
        CurbedMLL = _curbed_mll_class()
        lik = GaussianLikelihood(batch_shape=torch.Size([E]), noise_constraint=GreaterThan(floor))
        # gpytorch stores the bound in the default dtype (float32 rounds 1e-4 down): set it in float64
        lik.noise_covar.raw_noise_constraint.lower_bound = torch.tensor(floor, dtype=DT)
        kern = ScaleKernel(
            RBFKernel(ard_num_dims=D, batch_shape=torch.Size([E])), batch_shape=torch.Size([E])
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InputDataWarning)
            model = SingleTaskGP(
                zs,
                ys,
                likelihood=lik,
                covar_module=kern,
                mean_module=ZeroMean(batch_shape=torch.Size([E])),
                outcome_transform=None,
            )
        model = model.to(DT)
        kern.base_kernel.lengthscale = ell0[:, None, :]
        kern.outputscale = sf0
        lik.noise = sn0[:, None]
        mll = CurbedMLL(lik, model, opts["lengthscale_max"], opts["snr_max"])
        self._last_evals = None
        try:
            with (
                warnings.catch_warnings(record=True) as caught,
                gpytorch.settings.max_cholesky_size(10**6),
            ):
                warnings.simplefilter("always", OptimizationWarning)
                warnings.simplefilter("ignore", InputDataWarning)
                fit_gpytorch_mll(
                    mll,
                    optimizer_kwargs={"options": {"maxiter": opts["max_iter"]}},
                    max_attempts=1,
                    warning_handler=lambda w: True,  # judged by the caller, on the result
                )
                mll.train()
                with torch.no_grad():
                    loss = -mll(model(*model.train_inputs), model.train_targets)  # E, per point
        except BotorchFittingError as exc:
            raise ModelFittingError(str(exc)) from exc
        for w in caught:
            logger.debug("%s attempt %d: %s", self.name, attempt, w.message)
        ell = kern.base_kernel.lengthscale.detach().reshape(E, D).clone()
        sf2 = kern.outputscale.detach().reshape(E).clone()
        sn2 = lik.noise.detach().reshape(E).clone()
        return ell, sf2, sn2, loss.detach().reshape(E)

    def _fit_inducing(
        self, zs: Tensor, ys: Tensor, Z0: Tensor, ell: Tensor, sf2: Tensor, sn2: Tensor, max_iter: int
    ) -> Tensor:
        """Optimise shared pseudo-inputs (standardised units) on the FITC NLML, hyperparameters fixed
        (torch L-BFGS, ``max_iter`` iterations, analytic gradients: :func:`fitc_nlml_grad`)."""
        Z = Z0.clone().requires_grad_(True)
        opt = torch.optim.LBFGS([Z], max_iter=max_iter, line_search_fn="strong_wolfe")

        def closure():
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                loss, grad = fitc_nlml_grad(zs, ys, Z, ell, sf2, sn2)
            Z.grad = grad
            return loss.sum()

        with torch.no_grad():
            start = float(fitc_nlml(zs, ys, Z0, ell, sf2, sn2).sum())
        try:
            opt.step(closure)
            with torch.no_grad():
                end = float(fitc_nlml(zs, ys, Z, ell, sf2, sn2).sum())
        except (ModelFittingError, RuntimeError) as exc:
            self.fit_log.append(
                f"{self.name}: pseudo-input optimisation failed ({exc}); keeping the initial ones"
            )
            return Z0
        if not (math.isfinite(end) and end <= start) or not bool(torch.isfinite(Z).all()):
            self.fit_log.append(
                f"{self.name}: pseudo-input optimisation did not improve; keeping the initial ones"
            )
            return Z0
        self.fit_log.append(
            f"{self.name}: FITC NLML {start:.6g} -> {end:.6g} with m = {Z0.shape[0]} ({max_iter} iterations)"
        )
        return Z.detach()

    def _mean_parts(self) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
        """This model's posterior mean (and prior chain) as RBF nets: (centres, raw beta, ell, sf2)."""
        st = self._require_fitted()
        mm = self._own_matcher(st)
        parts = [(mm.centres, mm.beta * st["target_scale"], st["lengthscales"], mm._sf2)]
        if isinstance(self.prior_mean, GPDynamicsModel):
            parts += self.prior_mean._mean_parts()
        elif self.prior_mean is not None:
            raise ConfigError(
                f"{self.name}: analytic propagation needs prior_mean to be None or a GPDynamicsModel, "
                "not a callable"
            )
        return parts

    def _own_matcher(self, st: dict[str, Tensor | None]) -> GPMomentMatcher:
        ys = st["target_scale"]
        return GPMomentMatcher(
            st["train_inputs"],
            st["train_targets"] / ys,
            st["lengthscales"],
            st["signal_var"] / ys**2,
            st["noise_var"] / ys**2,
            inducing=st["inducing"],
        )

    def _build_matcher(self) -> None:
        st = self._require_fitted()
        own = self._own_matcher(st)
        self._own = own
        if self.prior_mean is None:
            self._matcher = own
        elif isinstance(self.prior_mean, GPDynamicsModel):
            ys = st["target_scale"]
            parts = [own] + [
                GPMomentMatcher.from_beta(c, b / ys, ell, sf2, diag_jitter=0.0)
                for c, b, ell, sf2 in self.prior_mean._mean_parts()
            ]
            self._matcher = GPMomentMatcher.sum_of(parts)
        else:
            self._matcher = None  # callable prior: point predictions only

    # -- prediction ------------------------------------------------------------------------------------------
    def predict(self, x: Any, u: Any, *, include_noise: bool = False) -> tuple[Tensor, Tensor]:
        """Point predictions of ``Delta`` (for diagnostics).

        Args:
            x: `N x S` states (radians for angles); u: `N x F` commands.
            include_noise: add the learned observation-noise variance.

        Returns:
            ``mean`` `N x S` (prior mean included) and ``var`` `N x S` (the GP's latent variance).
        """
        st = self._require_fitted()
        x = _to_tensor(x, "x")
        u = _to_tensor(u, "u", x.device)
        if x.ndim != 2 or x.shape[1] != self.state_dim or u.shape != (x.shape[0], self.command_dim):
            raise DataError(
                f"predict needs x (N, {self.state_dim}) and u (N, {self.command_dim}); got "
                f"{tuple(x.shape)} and {tuple(u.shape)}"
            )
        mu_e, var_e = self._own.predict(self.gp_inputs(x, u))
        ys = st["target_scale"]
        out = self._outputs
        mu = torch.zeros(x.shape[0], self.state_dim, dtype=DT, device=x.device)
        var = torch.zeros_like(mu)
        mu[:, out] = mu_e * ys + self._prior_at(x, u)[:, out]
        var[:, out] = var_e * ys**2
        if self._known:
            mu[:, self._known] = (torch.cat([x, u], dim=-1) @ self._linear_map.to(x.device).T
                                  + self._linear_bias.to(x.device))
        if include_noise:
            var = var + self.noise_variances().to(x.device)
        return mu, var

    def held_out_residuals(self, sizes: Sequence[int]) -> tuple[Tensor, Tensor]:
        """Leave-one-group-out one-step residuals of the training data, in closed form (no refit).

        The training points are split into consecutive groups of the given sizes (e.g. the transitions of
        each episode, in the order :meth:`fit` saw them). For each group ``B`` and modelled output, the GP
        conditioned on all other points (same hyperparameters) predicts ``y_B`` with mean
        ``y_B - inv([K^-1]_BB) [K^-1 y]_B`` and covariance ``inv([K^-1]_BB)`` (``K`` the noisy training
        covariance; Rasmussen & Williams eq. 5.12 for blocks): what the model would have predicted for an
        episode it had not seen.

        Args:
            sizes: group sizes, summing to :attr:`num_data`.

        Returns:
            ``(residual, var)``, each `n x S` (raw units): observed minus held-out predicted ``Delta``, and
            the held-out predictive variance with noise; 0 for the ``linear_outputs``, which are exact.

        Raises:
            ConfigError: for the FITC sparse model (only the exact GP has this closed form), or sizes that
                do not add up to the training data.
        """
        st = self._require_fitted()
        if st["inducing"] is not None:
            raise ConfigError(f"{self.name}: held_out_residuals needs the exact GP (this one is FITC sparse)")
        sizes = [int(k) for k in sizes]
        n = self.num_data
        if any(k < 1 for k in sizes) or sum(sizes) != n:
            raise ConfigError(
                f"{self.name}: group sizes {sizes} must be >= 1 and sum to the {n} training points"
            )
        ys = st["target_scale"]
        z = st["train_inputs"] / st["lengthscales"][:, None, :]  # E x n x D
        K = st["signal_var"][:, None, None] / ys[:, None, None] ** 2 * torch.exp(-0.5 * _sqdist(z, z))
        K = K + torch.diag_embed((st["noise_var"] / ys**2)[:, None].expand(-1, n))
        Kinv = torch.cholesky_inverse(robust_cholesky(K, what=f"{self.name} training covariance"))
        alpha = Kinv @ (st["train_targets"] / ys).T[..., None]  # E x n x 1
        res = torch.zeros(n, self.state_dim, dtype=DT)
        var = torch.zeros_like(res)
        out = self._outputs
        start = 0
        for k in sizes:
            b = slice(start, start + k)
            cov_b = torch.linalg.inv(Kinv[:, b, b])  # E x k x k
            res[b, out] = ((cov_b @ alpha[:, b]).squeeze(-1) * ys[:, None]).T
            var[b, out] = (torch.diagonal(cov_b, dim1=-2, dim2=-1) * ys[:, None] ** 2).T
            start += k
        return res, var

    def predict_moments(
        self, mean: Any, cov: Any, *, include_noise: bool = False, return_v: bool = False
    ) -> tuple[Tensor, ...]:
        """Moments of ``Delta`` for a Gaussian state + command ``(x, u) ~ N(mean, cov)``.

        Angles are mapped to sin/cos with exact moments; the GP prediction is exact moment matching on
        that augmented Gaussian. ``Cov[(x, u), Delta]`` is chained through the augmentation as pilco's
        ``propagate.m`` does, ``Cov[(x, u), z] inv(Cov[z]) Cov[z, Delta]`` (exact when there are no angles).
        The ``linear_outputs`` ``Delta_k = A (x, u)`` join exactly: mean ``A mean``, covariance
        ``A cov A^T``, ``Cov[(x, u), Delta_k] = cov A^T`` and ``Cov[Delta_gp, Delta_k] = C_gp^T A^T``.

        Args:
            mean: `... x (S + F)` mean of the state (radians for angles) and command.
            cov: `... x (S + F) x (S + F)` covariance.
            include_noise: add the learned noise variance to ``S`` (predicting a measured next state);
                pilco's ``propagate.m`` does not.
            return_v: also return ``V = inv(cov) C`` (computed without inverting ``cov``).

        Returns:
            ``M`` `... x S` mean of ``Delta``; ``S`` `... x S x S` its covariance; ``C`` `... x (S + F) x S`
            ``Cov[(x, u), Delta]`` (plain covariance); ``V`` when ``return_v``.
        """
        st = self._require_fitted()
        if self._matcher is None:
            self._mean_parts()  # raises the explanatory ConfigError
        mean, cov = validate_gaussian(mean, cov, self.input_dim)
        S = self.state_dim
        n_phase = self._phase_map.shape[0]
        A = len(self._angles) + n_phase
        lin_x = self._plain + list(range(S, self.input_dim))  # entries of (x, u) copied into z
        D_in, D_z = self.input_dim, self.gp_input_dim
        n_plain = len(self._plain)
        # z = [x_plain, trig (state angles, then command phases), u]; Cxz = Cov[(x,u), z]; Vxz = inv(cov) Cxz
        eye = torch.eye(D_in, dtype=DT, device=mean.device)
        if n_phase:  # the phases psi = W (x, u) appended to the Gaussian: (x, u, psi), singular, exact
            W = self._phase_map.to(mean.device)
            cw = cov @ W.T
            ym = torch.cat([mean, mean @ W.T], dim=-1)
            yc = torch.cat([torch.cat([cov, cw], dim=-1),
                            torch.cat([cw.transpose(-1, -2), W @ cw], dim=-1)], dim=-2)
            idx = self._angles + list(range(D_in, D_in + n_phase))
            Mt, St, Ct, Vt = trig_moments(ym, yc, idx, return_v=True, validate=False)
            Ct, Vt = Ct[..., :D_in, :], Vt[..., :D_in, :] + W.T @ Vt[..., D_in:, :]  # back to (x, u)
        elif A:
            Mt, St, Ct, Vt = trig_moments(mean, cov, self._angles, return_v=True, validate=False)
        lin_i = torch.tensor(lin_x, dtype=torch.long, device=mean.device)
        C_lin = cov[..., :, lin_i]
        V_lin = eye[:, lin_i].expand(C_lin.shape)
        if A:
            Cxz = torch.cat([C_lin[..., :n_plain], Ct, C_lin[..., n_plain:]], dim=-1)
            Vxz = torch.cat([V_lin[..., :n_plain], Vt, V_lin[..., n_plain:]], dim=-1)
            mz = torch.cat([mean[..., self._plain], Mt, mean[..., S:]], dim=-1)
            rows_lin = Cxz[..., lin_i, :]  # Cov[z_lin, z]
            trig_rows = torch.cat([Ct[..., self._plain, :], St, Ct[..., S:, :]], dim=-2).transpose(-1, -2)
            cov_z = torch.cat([rows_lin[..., :n_plain, :], trig_rows, rows_lin[..., n_plain:, :]], dim=-2)
            cov_z = 0.5 * (cov_z + cov_z.transpose(-1, -2))
        else:
            Cxz, Vxz = C_lin, V_lin
            mz = mean[..., lin_i]
            cov_z = cov[..., lin_i[:, None], lin_i[None, :]]
        assert cov_z.shape[-1] == D_z
        M, Sd, _, Vz = self._matcher(mz, cov_z, validate=False, return_v=True)
        ys = st["target_scale"]
        M = M * ys
        Sd = Sd * (ys[:, None] * ys[None, :])
        Vz = Vz * ys
        C = Cxz @ Vz
        V = Vxz @ Vz if return_v else None
        if self._mean_map is not None:
            M, Sd, C, V = self._with_linear_mean(mean, cov, M, Sd, C, V)
        if self._product is not None:
            M, Sd, C, V = self._with_product_mean(mean, cov, M, Sd, C, V)
        if self._known:
            M, Sd, C, V = self._with_linear(mean, cov, M, Sd, C, V)
        if include_noise:
            Sd = Sd + torch.diag(self.noise_variances().to(Sd.device))
        if return_v:
            return M, Sd, C, V
        return M, Sd, C

    def _with_linear_mean(
        self, mean: Tensor, cov: Tensor, M: Tensor, Sd: Tensor, C: Tensor, V: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """The GP outputs' moments with the linear prior mean ``L (x, u)`` added: mean ``+ L mean``,
        covariance ``+ L cov L^T + L C + C^T L^T`` (``C = Cov[(x, u), Delta_gp]``), ``C + cov L^T``."""
        L = self._mean_map.to(mean.device)  # E x D_in
        cl = cov @ L.T  # Cov[(x, u), L (x, u)], ... x D_in x E
        lc = L @ C  # Cov[L (x, u), Delta_gp], ... x E x E
        M = M + mean @ L.T
        Sd = Sd + L @ cl + lc + lc.transpose(-1, -2)
        C = C + cl
        if V is not None:  # inv(cov) cov L^T = L^T
            V = V + L.T
        return M, Sd, C, V

    def _with_product_mean(
        self, mean: Tensor, cov: Tensor, M: Tensor, Sd: Tensor, C: Tensor, V: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """The GP outputs' moments with the product prior mean ``h(x, u)`` added (after the linear mean):
        mean ``+ E[h]``, covariance ``+ Var[h] + G' C + C' G`` (``G = E[grad h]``, ``C = Cov[(x, u),
        Delta_gp]``: ``h``'s covariance with the GP through its expected linearisation), ``C + cov G``
        (exact: Stein's lemma) and ``V + G``."""
        Mh, Sh, G = self._product.moments(mean, cov)  # ... x E, ... x E x E, ... x D_in x E
        gc = G.transpose(-1, -2) @ C  # ~ Cov[h, Delta_gp], ... x E x E
        M = M + Mh
        Sd = Sd + Sh + gc + gc.transpose(-1, -2)
        C = C + cov @ G
        if V is not None:
            V = V + G
        return M, Sd, C, V

    def _with_linear(
        self, mean: Tensor, cov: Tensor, M: Tensor, Sd: Tensor, C: Tensor, V: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """The GP outputs' moments (`E` entries) joined with the exact ``linear_outputs`` into all ``S``."""
        A = self._linear_map.to(mean.device)  # k x D_in
        ca = cov @ A.T  # Cov[(x, u), Delta_k], ... x D_in x k
        cross = C.transpose(-1, -2) @ A.T  # Cov[Delta_gp, Delta_k], ... x E x k
        order = self._join_order.to(mean.device)
        M = torch.cat([M, mean @ A.T + self._linear_bias.to(mean.device)], dim=-1)[..., order]
        top = torch.cat([Sd, cross], dim=-1)
        bottom = torch.cat([cross.transpose(-1, -2), A @ ca], dim=-1)
        Sd = torch.cat([top, bottom], dim=-2)[..., order, :][..., :, order]
        C = torch.cat([C, ca], dim=-1)[..., order]
        if V is not None:  # inv(cov) cov A^T = A^T
            V = torch.cat([V, A.T.expand(*V.shape[:-1], A.shape[0])], dim=-1)[..., order]
        return M, Sd, C, V

    # -- persistence -----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-tensor description of the fitted model (no refit needed to restore it).

        A GP prior mean is stored nested under ``"prior"``; a callable prior is not serialisable, so
        ``"prior_kind"`` records ``"callable"`` and :meth:`from_dict` must be given it again.
        """
        st = self._require_fitted()
        if isinstance(self.prior_mean, GPDynamicsModel):
            prior, kind = self.prior_mean.to_dict(), "gp"
        else:
            prior, kind = None, "callable" if self.prior_mean is not None else "none"
        return {
            "format": "swimgait.GPDynamicsModel/1",
            "name": self.name,
            "state_space": {
                "names": list(self.state_space.names),
                "units": list(self.state_space.units),
                "angle_indices": list(self.state_space.angle_indices),
            },
            "command_dim": self.command_dim,
            "options": dict(self.options),
            "state": {k: (None if v is None else v.detach().clone()) for k, v in st.items()},
            "prior": prior,
            "prior_kind": kind,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, prior_mean: PriorMean | None = None) -> GPDynamicsModel:
        """Rebuild a model saved by :meth:`to_dict`.

        Args:
            data: the dictionary.
            prior_mean: the callable prior, when the saved model had one.
        """
        if data.get("format") != "swimgait.GPDynamicsModel/1":
            raise DataError(f"not a saved GPDynamicsModel (format {data.get('format')!r})")
        ss = data["state_space"]
        space = StateSpace(tuple(ss["names"]), tuple(ss["units"]), tuple(ss["angle_indices"]))
        if data["prior_kind"] == "gp":
            prior: Any = cls.from_dict(data["prior"])
        elif data["prior_kind"] == "callable":
            if prior_mean is None:
                raise ConfigError(
                    f"{data['name']} was fitted with a callable prior_mean; pass it to from_dict"
                )
            prior = prior_mean
        else:
            prior = None
        model = cls(space, data["command_dim"], prior_mean=prior, name=data["name"], **data["options"])
        model._state = {k: (None if v is None else _to_tensor(v, k)) for k, v in data["state"].items()}
        model._build_matcher()
        return model
