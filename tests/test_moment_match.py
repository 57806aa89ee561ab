"""Tests of analytic GP moment matching (``dynamics_models.moment_match``) against independent references.

References are computed here without the module under test: GP posteriors by dense solves with explicit
pairwise differences, and the moments of ``f(x)``, ``x ~ N(m, s)``, by seeded Monte Carlo with 1e5 samples,
compared within 5 Monte Carlo standard errors (estimated from the same samples), and by 2-D
tensor-product Gauss-Hermite quadrature, compared to ~1e-9.
"""

from __future__ import annotations

import pytest
import torch

from dynamics_models import GPMomentMatcher, moment_match, moment_match_from_beta, robust_cholesky
from sim.errors import DataError, ModelFittingError

DT = torch.float64
N_MC = 100_000


# ---------------------------------------------------------------------------------------------------------
# independent references
# ---------------------------------------------------------------------------------------------------------
def se_kernel(a: torch.Tensor, b: torch.Tensor, ell: torch.Tensor, sf2: torch.Tensor) -> torch.Tensor:
    """`E x N x M` SE kernel from explicit differences (no distance expansion)."""
    diff = (a[None, :, None, :] - b[None, None, :, :]) / ell[:, None, None, :]
    return sf2[:, None, None] * torch.exp(-0.5 * (diff**2).sum(-1))


def exact_posterior(X, Y, ell, sf2, sn2):
    """Returns ``f(x) -> (mean N x E, latent var N x E)`` of the exact GP by dense solves."""
    n = X.shape[0]
    K = se_kernel(X, X, ell, sf2) + sn2[:, None, None] * torch.eye(n, dtype=DT)
    alpha = torch.linalg.solve(K, Y.T[..., None]).squeeze(-1)  # E x n
    Kinv = torch.linalg.inv(K)

    def post(x):
        k = se_kernel(x, X, ell, sf2)  # E x N x n
        mu = (k * alpha[:, None, :]).sum(-1)
        var = sf2[:, None] - ((k @ Kinv) * k).sum(-1)
        return mu.T, var.T

    return post


def fitc_posterior(X, Y, Z, ell, sf2, sn2, ridge=1e-6):
    """FITC posterior (Snelson & Ghahramani 2006) from explicit inverses, ``K_mm`` with an absolute ridge."""
    m = Z.shape[0]
    Kmm = se_kernel(Z, Z, ell, sf2) + ridge * torch.eye(m, dtype=DT)
    Kmn = se_kernel(Z, X, ell, sf2)
    Kmm_inv = torch.linalg.inv(Kmm)
    lam = sf2[:, None] - ((Kmn.transpose(-1, -2) @ Kmm_inv) * Kmn.transpose(-1, -2)).sum(-1)  # E x n
    w = 1.0 / (lam + sn2[:, None])
    QM = Kmm + (Kmn * w[:, None, :]) @ Kmn.transpose(-1, -2)
    QM_inv = torch.linalg.inv(QM)
    b = (QM_inv @ (Kmn * w[:, None, :]) @ Y.T[..., None]).squeeze(-1)  # E x m

    def post(x):
        k = se_kernel(x, Z, ell, sf2)
        mu = (k * b[:, None, :]).sum(-1)
        var = sf2[:, None] - ((k @ (Kmm_inv - QM_inv)) * k).sum(-1)
        return mu.T, var.T

    return post


def mc_moments(post, mean, cov, n=N_MC, seed=0, with_var=True, diag_add=0.0):
    """MC estimates and standard errors of M, S, C for ``f(x)``, ``x ~ N(mean, cov)``."""
    g = torch.Generator().manual_seed(seed)
    L = torch.linalg.cholesky(cov)
    x = mean + torch.randn(n, mean.shape[0], generator=g, dtype=DT) @ L.T
    mu, var = post(x)
    E = mu.shape[1]
    M = mu.mean(0)
    dm = mu - M
    dx = x - x.mean(0)
    prod = dm[:, :, None] * dm[:, None, :]
    S = prod.mean(0)
    S_se = prod.std(0) / n**0.5
    if with_var:
        S = S + torch.diag(var.mean(0))
        S_se = S_se + torch.diag(var.std(0) / n**0.5)
    S = S + diag_add * torch.eye(E, dtype=DT)
    cx = dx[:, :, None] * dm[:, None, :]
    return M, dm.std(0) / n**0.5, S, S_se, cx.mean(0), cx.std(0) / n**0.5


def problem(seed=0, n=25, D=3, E=3):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, D, generator=g, dtype=DT) * 4 - 2
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=DT)) + 0.1 * torch.randn(
        n, E, generator=g, dtype=DT
    )
    ell = 0.7 + torch.rand(E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=DT)
    sn2 = 0.01 + 0.02 * torch.rand(E, generator=g, dtype=DT)
    mean = torch.tensor([0.3, -0.2, 0.1], dtype=DT)[:D]
    A = torch.randn(D, D, generator=g, dtype=DT)
    cov = 0.3 * A @ A.T / D + 0.1 * torch.eye(D, dtype=DT)
    return X, Y, ell, sf2, sn2, mean, cov


def assert_within_mc(analytic, mc, se, what, k=5.0):
    err = (analytic - mc).abs()
    tol = k * se + 1e-8
    assert bool((err <= tol).all()), (
        f"{what}: max |analytic - MC| / se = {float((err / (se + 1e-12)).max()):.2f}"
    )


# ---------------------------------------------------------------------------------------------------------
# Monte Carlo checks
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["exact", "sparse", "mean_only"])
def test_moments_match_monte_carlo(variant):
    X, Y, ell, sf2, sn2, mean, cov = problem()
    Z = None
    if variant == "sparse":
        Z = X[::3].clone() + 0.05
        post = fitc_posterior(X, Y, Z, ell, sf2, sn2)
    else:
        post = exact_posterior(X, Y, ell, sf2, sn2)
    unc = variant != "mean_only"
    M, S, C = moment_match(X, Y, ell, sf2, sn2, mean, cov, inducing=Z, model_uncertainty=unc)
    Mm, Mse, Sm, Sse, Cm, Cse = mc_moments(post, mean, cov, with_var=unc, diag_add=0.0 if unc else 1e-6)
    assert M.shape == (3,) and S.shape == (3, 3) and C.shape == (3, 3)
    assert_within_mc(M, Mm, Mse, f"{variant} M")
    assert_within_mc(S, Sm, Sse, f"{variant} S")
    assert_within_mc(C, Cm, Cse, f"{variant} C")
    # the test is sensitive: the input uncertainty moves the mean by many standard errors
    mu0, _ = post(mean[None])
    assert float(((M - mu0[0]).abs() / Mse).max()) > 20


@pytest.mark.parametrize("variant", ["exact", "sparse"])
def test_moments_match_gauss_hermite_quadrature(variant):
    """Deterministic high-accuracy reference (2-D tensor-product Gauss-Hermite): agreement to ~1e-9."""
    import numpy as np

    X, Y, ell, sf2, sn2, _, _ = problem(seed=4, D=2, E=2)
    Z = X[::3].clone() if variant == "sparse" else None
    post = fitc_posterior(X, Y, Z, ell, sf2, sn2) if Z is not None else exact_posterior(X, Y, ell, sf2, sn2)
    mean = torch.tensor([0.3, -0.2], dtype=DT)
    cov = torch.tensor([[0.25, 0.08], [0.08, 0.16]], dtype=DT)
    t, w = np.polynomial.hermite.hermgauss(60)
    T1, T2 = np.meshgrid(t, t, indexing="ij")
    nodes = torch.as_tensor(np.stack([T1.ravel(), T2.ravel()], -1), dtype=DT)
    wts = torch.as_tensor(np.outer(w, w).ravel() / np.pi, dtype=DT)
    x = mean + (2.0**0.5) * nodes @ torch.linalg.cholesky(cov).T
    mu, var = post(x)
    Mq = wts @ mu
    d = mu - Mq
    Sq = (wts[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) + torch.diag(wts @ var)
    Cq = (wts[:, None, None] * (x - mean)[:, :, None] * d[:, None, :]).sum(0)
    M, S, C = moment_match(X, Y, ell, sf2, sn2, mean, cov, inducing=Z)
    torch.testing.assert_close(M, Mq, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(S, Sq, rtol=1e-8, atol=1e-11)
    torch.testing.assert_close(C, Cq, rtol=1e-8, atol=1e-11)


def test_rbf_network_from_beta_matches_monte_carlo():
    g = torch.Generator().manual_seed(3)
    c = torch.randn(6, 2, generator=g, dtype=DT)
    t = torch.randn(6, 2, generator=g, dtype=DT)
    ell = torch.tensor([[0.8, 1.2], [1.0, 0.6]], dtype=DT)
    sf2 = torch.tensor([1.0, 2.0], dtype=DT)
    mean = torch.tensor([0.2, -0.1], dtype=DT)
    cov = torch.tensor([[0.4, 0.1], [0.1, 0.3]], dtype=DT)

    def post(x):
        diff = (x[None, :, None, :] - c[None, None]) / ell[:, None, None, :]
        phi = torch.exp(-0.5 * (diff**2).sum(-1))  # E x N x n
        return (sf2[:, None] * (phi * t.T[:, None, :]).sum(-1)).T, None

    M, S, C = moment_match_from_beta(c, t, ell, sf2, mean, cov, diag_jitter=0.0)
    Mm, Mse, Sm, Sse, Cm, Cse = mc_moments(post, mean, cov, with_var=False)
    assert_within_mc(M, Mm, Mse, "rbf M")
    assert_within_mc(S, Sm, Sse, "rbf S")
    assert_within_mc(C, Cm, Cse, "rbf C")
    _, S_j, _ = moment_match_from_beta(c, t, ell, sf2, mean, cov)
    torch.testing.assert_close(S_j - S, 1e-6 * torch.eye(2, dtype=DT), rtol=0, atol=1e-14)


def test_sum_of_parts_matches_monte_carlo():
    """A GP plus a mean-only GP prior: exact moments of the sum, cross-covariances included."""
    X, Y, ell, sf2, sn2, mean, cov = problem(seed=1)
    X2, Y2, ell2, sf22, sn22, _, _ = problem(seed=2)
    prior = GPMomentMatcher(X2, Y2, ell2, sf22, sn22, model_uncertainty=False)
    resid = GPMomentMatcher(X, Y, ell, sf2, sn2, inducing=X[::2])
    both = GPMomentMatcher.sum_of([prior, resid])
    p1, p2 = exact_posterior(X2, Y2, ell2, sf22, sn22), fitc_posterior(X, Y, X[::2], ell, sf2, sn2)

    def post(x):
        a, _ = p1(x)
        b, v = p2(x)
        return a + b, v

    M, S, C = both(mean, cov)
    Mm, Mse, Sm, Sse, Cm, Cse = mc_moments(post, mean, cov, diag_add=1e-6)
    assert_within_mc(M, Mm, Mse, "sum M")
    assert_within_mc(S, Sm, Sse, "sum S")
    assert_within_mc(C, Cm, Cse, "sum C")
    mu, var = both.predict(mean[None])
    torch.testing.assert_close(mu, post(mean[None])[0])
    torch.testing.assert_close(var, post(mean[None])[1])


# ---------------------------------------------------------------------------------------------------------
# structure: batching, symmetry, limits
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["exact", "sparse", "mean_only"])
def test_batched_equals_loop_and_S_is_symmetric_psd(variant):
    X, Y, ell, sf2, sn2, _, _ = problem(n=15)
    Z = X[::2] if variant == "sparse" else None
    mm = GPMomentMatcher(X, Y, ell, sf2, sn2, inducing=Z, model_uncertainty=variant != "mean_only")
    g = torch.Generator().manual_seed(5)
    means = torch.randn(2, 3, 3, generator=g, dtype=DT)
    A = torch.randn(2, 3, 3, 3, generator=g, dtype=DT)
    covs = A @ A.transpose(-1, -2) * 0.2
    covs[1, 2] = 0.0  # a deterministic input inside the batch
    M, S, C = mm(means, covs, pair_budget=50)  # tiny budget: exercises pair chunking too
    assert M.shape == (2, 3, 3) and S.shape == (2, 3, 3, 3) and C.shape == (2, 3, 3, 3)
    for i in range(2):
        for j in range(3):
            Mi, Si, Ci = mm(means[i, j], covs[i, j])
            torch.testing.assert_close(M[i, j], Mi, rtol=1e-12, atol=1e-13)
            torch.testing.assert_close(S[i, j], Si, rtol=1e-12, atol=1e-13)
            torch.testing.assert_close(C[i, j], Ci, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(S, S.transpose(-1, -2), rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(S).min()) > -1e-12


def test_model_batch_dims_broadcast_against_input_batch():
    """Several RBF policies (e.g. restarts) evaluated at once equal separate evaluations."""
    g = torch.Generator().manual_seed(7)
    c = torch.randn(4, 5, 2, generator=g, dtype=DT)
    t = torch.randn(4, 5, 1, generator=g, dtype=DT)
    ell = 0.5 + torch.rand(4, 1, 2, generator=g, dtype=DT)
    sf2 = torch.ones(4, 1, dtype=DT)
    mean = torch.randn(4, 2, generator=g, dtype=DT)
    cov = 0.1 * torch.eye(2, dtype=DT).expand(4, 2, 2)
    M, S, C = moment_match_from_beta(c, t, ell, sf2, mean, cov)
    for r in range(4):
        Mr, Sr, Cr = moment_match_from_beta(c[r], t[r], ell[r], sf2[r], mean[r], cov[r])
        torch.testing.assert_close(M[r], Mr)
        torch.testing.assert_close(S[r], Sr)
        torch.testing.assert_close(C[r], Cr)


@pytest.mark.parametrize("variant", ["exact", "sparse", "mean_only"])
def test_zero_input_covariance_gives_posterior_at_the_point(variant):
    X, Y, ell, sf2, sn2, mean, _ = problem()
    Z = X[::3] if variant == "sparse" else None
    post = fitc_posterior(X, Y, Z, ell, sf2, sn2) if Z is not None else exact_posterior(X, Y, ell, sf2, sn2)
    unc = variant != "mean_only"
    zero = torch.zeros(3, 3, dtype=DT)
    M, S, C = moment_match(X, Y, ell, sf2, sn2, mean, zero, inducing=Z, model_uncertainty=unc)
    mu, var = post(mean[None])
    torch.testing.assert_close(M, mu[0], rtol=1e-10, atol=1e-12)
    expected_S = torch.diag(var[0]) if unc else 1e-6 * torch.eye(3, dtype=DT)
    torch.testing.assert_close(S, expected_S, rtol=1e-8, atol=1e-10)
    assert float(C.abs().max()) == 0.0
    # and continuity: a tiny covariance gives almost the same result
    M2, S2, _ = moment_match(X, Y, ell, sf2, sn2, mean, 1e-10 * torch.eye(3, dtype=DT), Z, unc)
    torch.testing.assert_close(M2, M, rtol=0, atol=1e-8)
    torch.testing.assert_close(S2, S, rtol=0, atol=1e-8)


def test_numpy_inputs_are_accepted():
    X, Y, ell, sf2, sn2, mean, cov = problem(n=8)
    args = [a.numpy() for a in (X, Y, ell, sf2, sn2, mean, cov)]
    M, S, C = moment_match(*args)
    M2, S2, C2 = moment_match(X, Y, ell, sf2, sn2, mean, cov)
    assert M.dtype == torch.float64
    torch.testing.assert_close(M, M2)
    torch.testing.assert_close(S, S2)
    torch.testing.assert_close(C, C2)


# ---------------------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["exact", "sparse", "mean_only"])
def test_gradcheck_all_arguments(variant):
    g = torch.Generator().manual_seed(11)
    n, D, E = 4, 2, 2
    X = torch.randn(n, D, generator=g, dtype=DT)
    Y = torch.randn(n, E, generator=g, dtype=DT)
    ell = 0.8 + torch.rand(E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=DT)
    sn2 = 0.05 + 0.05 * torch.rand(E, generator=g, dtype=DT)
    Z = torch.randn(3, D, generator=g, dtype=DT)
    mean = torch.randn(D, generator=g, dtype=DT)
    cov = torch.tensor([[0.3, 0.05], [0.05, 0.2]], dtype=DT)
    inputs = [X, Y, ell, sf2, sn2, mean, cov] + ([Z] if variant == "sparse" else [])
    inputs = [t.clone().requires_grad_(True) for t in inputs]

    def f(X, Y, ell, sf2, sn2, mean, cov, Z=None):
        cov = 0.5 * (cov + cov.T)
        return moment_match(X, Y, ell, sf2, sn2, mean, cov, Z, variant != "mean_only")

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_from_beta_batched():
    g = torch.Generator().manual_seed(12)
    c = torch.randn(2, 3, 2, generator=g, dtype=DT, requires_grad=True)
    t = torch.randn(2, 3, 2, generator=g, dtype=DT, requires_grad=True)
    ell = (0.7 + torch.rand(2, 2, 2, generator=g, dtype=DT)).requires_grad_(True)
    mean = torch.randn(2, 2, generator=g, dtype=DT, requires_grad=True)
    cov = (0.2 * torch.eye(2, dtype=DT).repeat(2, 1, 1) + 0.05).requires_grad_(True)

    def f(c, t, ell, mean, cov):
        return moment_match_from_beta(c, t, ell, torch.ones(2, dtype=DT), mean, 0.5 * (cov + cov.mT))

    assert torch.autograd.gradcheck(f, (c, t, ell, mean, cov), eps=1e-6, atol=1e-6, rtol=1e-4)


# ---------------------------------------------------------------------------------------------------------
# bad input and numerical failure paths
# ---------------------------------------------------------------------------------------------------------
def test_bad_inputs_raise_data_error_naming_shapes():
    X, Y, ell, sf2, sn2, mean, cov = problem(n=6)
    with pytest.raises(DataError, match=r"mean has shape \(2,\)"):
        moment_match(X, Y, ell, sf2, sn2, mean[:2], cov)
    with pytest.raises(DataError, match=r"cov has shape \(2, 2\)"):
        moment_match(X, Y, ell, sf2, sn2, mean, cov[:2, :2])
    with pytest.raises(DataError, match=r"X has 6 rows .* Y has 5"):
        moment_match(X, Y[:5], ell, sf2, sn2, mean, cov)
    with pytest.raises(DataError, match=r"lengthscales has shape \(3, 2\)"):
        moment_match(X, Y, ell[:, :2], sf2, sn2, mean, cov)
    with pytest.raises(DataError, match=r"inducing has shape \(2, 2\)"):
        moment_match(X, Y, ell, sf2, sn2, mean, cov, inducing=X[:2, :2])
    with pytest.raises(DataError, match="non-finite"):
        moment_match(X, Y, ell, sf2, sn2, mean * float("nan"), cov)
    bad_y = Y.clone()
    bad_y[2, 1] = float("inf")
    with pytest.raises(DataError, match=r"Y has a non-finite entry at index \(2, 1\)"):
        moment_match(X, bad_y, ell, sf2, sn2, mean, cov)
    with pytest.raises(DataError, match="> 0"):
        moment_match(X, Y, -ell, sf2, sn2, mean, cov)


def test_covariance_must_be_symmetric_psd_but_may_be_singular():
    X, Y, ell, sf2, sn2, mean, _ = problem(n=6)
    indefinite = torch.diag(torch.tensor([0.5, 0.2, -0.1], dtype=DT))
    with pytest.raises(DataError, match="not positive semi-definite: smallest eigenvalue -0.1"):
        moment_match(X, Y, ell, sf2, sn2, mean, indefinite)
    asym = torch.eye(3, dtype=DT) * 0.3
    asym[0, 1] = 0.1
    with pytest.raises(DataError, match="not symmetric"):
        moment_match(X, Y, ell, sf2, sn2, mean, asym)
    batch = torch.stack([torch.eye(3, dtype=DT), indefinite])
    with pytest.raises(DataError, match=r"batch index \[1\]"):
        moment_match(X, Y, ell, sf2, sn2, mean.expand(2, 3), batch)
    v = torch.tensor([1.0, 2.0, -1.0], dtype=DT)
    singular = 0.2 * torch.outer(v, v)  # rank one: PSD, allowed
    M, S, _ = moment_match(X, Y, ell, sf2, sn2, mean, singular)
    assert bool(torch.isfinite(M).all()) and bool(torch.isfinite(S).all())


def test_cholesky_failure_uses_adaptive_jitter_then_raises():
    X, Y, ell, sf2, _, mean, cov = problem(n=6)
    Xd = torch.cat([X, X[:3]])  # duplicate inputs
    Yd = torch.cat([Y, Y[:3]])
    zero = torch.zeros(3, dtype=DT)
    with pytest.warns(RuntimeWarning, match="jitter"):
        M, S, _ = moment_match(Xd, Yd, ell, sf2, zero, mean, cov)
    assert bool(torch.isfinite(M).all()) and bool(torch.isfinite(S).all())
    with pytest.raises(ModelFittingError, match=r"matrices of size 2 x 2"):
        robust_cholesky(torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=DT), what="test matrix")
    with pytest.raises(DataError, match="noise_var > 0"):
        moment_match(X, Y, ell, sf2, zero, mean, cov, inducing=X[:2])
