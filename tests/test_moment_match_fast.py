"""Tests of the fast paths of ``dynamics_models.moment_match``: the custom ``Q`` contraction (gradcheck of its
hand-written backward), the Cholesky log-determinant, tiling invariance and the memory of the backward."""

from __future__ import annotations

import math

import pytest
import torch

from dynamics_models import GPMomentMatcher, trig_moments
from dynamics_models.moment_match import _logdet_i_plus, _QContract, solve_i_plus

DT = torch.float64


def _contract_inputs(seed: int, batch: tuple[int, ...], P: int, nd: int, m: int, K: int, wc_grad: bool):
    g = torch.Generator().manual_seed(seed)
    left = 0.3 * torch.randn(*batch, P, m, K, generator=g, dtype=DT)
    right = 0.3 * torch.randn(*batch, P, m, K, generator=g, dtype=DT)
    wl = torch.randn(*batch, P, m, generator=g, dtype=DT)
    wr = torch.randn(*batch, P, m, generator=g, dtype=DT)
    Wc = None
    if nd:
        Wc = torch.randn(nd, m, m, generator=g, dtype=DT)
        Wc = (0.5 * (Wc + Wc.mT)).requires_grad_(wc_grad)
    return [t.requires_grad_(True) for t in (left, right, wl, wr)] + [Wc]


def _reference_contract(left, right, wl, wr, Wc):
    Ex = torch.expm1(left @ right.transpose(-1, -2))
    W = wl[..., :, None] * wr[..., None, :]
    if Wc is not None:
        nd = Wc.shape[-3]
        W = torch.cat([W[..., :nd, :, :] * Wc, W[..., nd:, :, :]], dim=-3)
    return (W * Ex).sum((-1, -2))


@pytest.mark.parametrize("per_tile", [1, 2, 5])
@pytest.mark.parametrize("nd", [0, 2])
def test_q_contract_matches_reference_and_gradcheck(per_tile, nd, contract_path):
    inputs = _contract_inputs(0, (2,), P=5, nd=nd, m=4, K=3, wc_grad=True)
    val = _QContract.apply(*inputs, per_tile)
    torch.testing.assert_close(val, _reference_contract(*inputs), rtol=1e-13, atol=1e-14)
    assert torch.autograd.gradcheck(
        lambda *a: _QContract.apply(*a, per_tile), tuple(inputs), eps=1e-6, atol=1e-8, rtol=1e-6
    )


def test_q_contract_broadcasts_model_batch_and_skips_fixed_wc(contract_path):
    inputs = _contract_inputs(1, (3, 2), P=4, nd=1, m=5, K=4, wc_grad=False)
    assert torch.autograd.gradcheck(
        lambda *a: _QContract.apply(*a, 2), tuple(inputs), eps=1e-6, atol=1e-8, rtol=1e-6
    )
    val = _QContract.apply(*inputs, 1)
    torch.testing.assert_close(val, _reference_contract(*inputs), rtol=1e-13, atol=1e-14)


def test_logdet_i_plus_is_exact_and_accurate_for_tiny_matrices():
    g = torch.Generator().manual_seed(2)
    B = torch.randn(4, 6, 6, generator=g, dtype=DT)
    for scale in (1.0, 1e-6, 1e-13):
        A = scale * B @ B.mT
        L = torch.linalg.cholesky(A + torch.eye(6, dtype=DT))
        ref = torch.log1p(torch.linalg.eigvalsh(A)).sum(-1)  # eigenvalues of tiny A: relative accuracy
        torch.testing.assert_close(_logdet_i_plus(A, L), ref, rtol=1e-12, atol=0)
    zero = torch.zeros(2, 3, 3, dtype=DT)
    L0 = torch.linalg.cholesky(zero + torch.eye(3, dtype=DT))
    assert float(_logdet_i_plus(zero, L0).abs().max()) == 0.0


@pytest.mark.parametrize(("a_batch", "r_batch", "k"), [((), (), 1), ((3,), (3,), 4), ((2, 3), (3,), 2)])
def test_solve_i_plus_values_and_gradcheck(a_batch, r_batch, k, contract_path):
    """Closed-form backward of ((I + A)^-1 R, log det(I + A)) against finite differences, with ``A``
    parametrised as a symmetric PSD matrix, ``R`` independent or ``A`` itself (the pair exponent's use);
    the inverse and log-determinant in C on the fused path, by torch's Cholesky otherwise."""
    g = torch.Generator().manual_seed(k)
    D = 4
    root = torch.randn(*a_batch, D, D, generator=g, dtype=DT).requires_grad_(True)
    R = torch.randn(*r_batch, D, k, generator=g, dtype=DT).requires_grad_(True)
    w = torch.randn(*a_batch, D, D, generator=g, dtype=DT)

    def fn(root, R):
        A = 0.3 * root @ root.mT
        X, ld = solve_i_plus(A, R)
        Y, ld2 = solve_i_plus(A, A)  # right-hand side = A: gradient through both arguments
        return X, ld, (Y * w).sum((-1, -2)) + ld2

    assert torch.autograd.gradcheck(fn, (root, R), eps=1e-6, atol=1e-8)
    A = 0.3 * root.detach() @ root.detach().mT
    X, ld = solve_i_plus(A, R.detach())
    eye = torch.eye(D, dtype=DT)
    torch.testing.assert_close(X, torch.linalg.solve(A + eye, R.detach().expand(X.shape)), rtol=1e-12,
                               atol=1e-13)
    torch.testing.assert_close(ld, torch.logdet(A + eye), rtol=1e-12, atol=1e-13)


def test_solve_i_plus_tiny_and_indefinite(contract_path):
    """The log-determinant keeps its relative accuracy for tiny ``A`` on both paths, and an ``I + A`` that is
    not positive definite raises ``torch.linalg.LinAlgError`` (a trial point the optimiser backs off from)."""
    g = torch.Generator().manual_seed(5)
    B = torch.randn(3, 20, 20, generator=g, dtype=DT)
    for scale in (1.0, 1e-7, 1e-14):
        A = scale * B @ B.mT
        X, ld = solve_i_plus(A, A)
        torch.testing.assert_close(ld, torch.log1p(torch.linalg.eigvalsh(A)).sum(-1), rtol=1e-11, atol=0)
        eye = torch.eye(20, dtype=DT)
        torch.testing.assert_close(X, torch.linalg.solve(A + eye, A), rtol=1e-11, atol=1e-14 * scale)
    bad = torch.zeros(2, 4, 4, dtype=DT)
    bad[1, 2, 2] = -3.0
    with pytest.raises(torch.linalg.LinAlgError):
        solve_i_plus(bad, bad)
    many = 1e-2 * torch.eye(24, dtype=DT).repeat(45, 1, 1)  # a batch the C path shares among threads
    many[30, 5, 5] = -3.0
    with pytest.raises(torch.linalg.LinAlgError):
        solve_i_plus(many, many)
    many[30, 5, 5] = 1e-2
    expect = torch.full((45,), 24 * math.log1p(1e-2), dtype=DT)
    torch.testing.assert_close(solve_i_plus(many, many)[1], expect)


def test_solve_i_plus_gradient_equals_autograd_through_cholesky(contract_path):
    g = torch.Generator().manual_seed(9)
    D = 6
    B = torch.randn(D, D, generator=g, dtype=DT)
    A0, R0 = 1e-3 * B @ B.mT, torch.randn(D, 5, generator=g, dtype=DT)
    wX, wld = torch.randn(D, 5, generator=g, dtype=DT), 0.7

    def grads(use_closed_form):
        A, R = A0.clone().requires_grad_(True), R0.clone().requires_grad_(True)
        if use_closed_form:
            X, ld = solve_i_plus(A, R)
        else:
            L = torch.linalg.cholesky(A + torch.eye(D, dtype=DT))
            X, ld = torch.cholesky_solve(R, L), _logdet_i_plus(A, L)
        ((X * wX).sum() + wld * ld).backward()
        return A.grad, R.grad

    (gA, gR), (rA, rR) = grads(True), grads(False)
    torch.testing.assert_close(gR, rR, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(gA, 0.5 * (rA + rA.mT), rtol=1e-11, atol=1e-14)  # symmetric directions


def _model(variant: str, n: int = 12, D: int = 3, E: int = 3, seed: int = 3):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, D, generator=g, dtype=DT)
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=DT))
    ell = 0.8 + torch.rand(E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=DT)
    sn2 = 0.02 + 0.01 * torch.rand(E, generator=g, dtype=DT)
    Z = X[::2] + 0.1 if variant == "sparse" else None
    if variant == "sum":
        prior = GPMomentMatcher(X[: n // 2], Y[: n // 2], ell, sf2, sn2, model_uncertainty=False)
        return GPMomentMatcher.sum_of([prior, GPMomentMatcher(X, Y, ell, sf2, sn2, inducing=X[::3])])
    return GPMomentMatcher(X, Y, ell, sf2, sn2, inducing=Z, model_uncertainty=variant != "mean_only")


@pytest.mark.parametrize("variant", ["exact", "sparse", "mean_only", "sum"])
def test_tiling_does_not_change_values_or_gradients(variant, contract_path):
    mm = _model(variant)
    g = torch.Generator().manual_seed(4)
    mean = torch.randn(2, 3, generator=g, dtype=DT)
    A = torch.randn(2, 3, 3, generator=g, dtype=DT)
    cov = 0.2 * A @ A.mT
    out = []
    for budget in (1, 300, 2**22):
        m, c = mean.clone().requires_grad_(True), cov.clone().requires_grad_(True)
        M, S, C = mm(m, c, validate=False, pair_budget=budget)
        (M.sum() + (S * S).sum() + C.sum()).backward()
        out.append([M, S, C, m.grad, c.grad])
    for other in out[1:]:
        for a, b in zip(out[0], other, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-15)


def test_backward_keeps_no_pair_matrices():
    """The ``m x m`` matrices of the pairs are recomputed by the backward pass, never saved."""
    E, m = 4, 30
    mm = _model("exact", n=m, E=E)
    P = E * (E + 1) // 2
    sizes = []

    def pack(t):
        sizes.append(t.numel())
        return t

    mean = torch.zeros(3, dtype=DT, requires_grad=True)
    cov = (0.1 * torch.eye(3, dtype=DT)).requires_grad_(True)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        M, S, C = mm(mean, cov, validate=False)
    assert max(sizes) < P * m * m / 2  # the model's own E x m x m matrices are the largest saved
    (S.sum() + M.sum()).backward()
    assert torch.isfinite(cov.grad).all()


def test_far_training_points_with_a_short_lengthscale_give_finite_moments(contract_path):
    # q_i = E[k(x, c_i)] underflows to 0 for the far points while expm1 of their Q exponents (~1250) would
    # overflow: without the exponent cap the products were 0 * inf = NaN throughout S.
    from dynamics_models import moment_match

    g = torch.Generator().manual_seed(1)
    X = torch.randn(12, 3, generator=g, dtype=torch.float64)
    X[6:, 0] += 50.0
    Y = torch.randn(12, 2, generator=g, dtype=torch.float64)
    ell = torch.tensor([[0.05, 1.0, 1.0], [0.5, 1.0, 2.0]], dtype=torch.float64)
    sf2 = torch.ones(2, dtype=torch.float64)
    sn2 = torch.full((2,), 0.01, dtype=torch.float64)
    M, S, C = moment_match(
        X, Y, ell, sf2, sn2, torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    )
    assert torch.isfinite(M).all() and torch.isfinite(S).all() and torch.isfinite(C).all()
    # against Monte Carlo of the exact posterior (mean and variance per output) at x ~ N(0, I)
    x = torch.randn(200_000, 3, generator=g, dtype=torch.float64)
    for a in range(2):
        k = lambda p, q, a=a: torch.exp(-0.5 * (((p[:, None, :] - q[None, :, :]) / ell[a]) ** 2).sum(-1))  # noqa: E731
        K = k(X, X) + sn2[a] * torch.eye(12, dtype=torch.float64)
        ks = k(x, X)
        mu = ks @ torch.linalg.solve(K, Y[:, a])
        var = sf2[a] - (ks * torch.linalg.solve(K, ks.T).T).sum(-1)
        assert float(M[a]) == pytest.approx(float(mu.mean()), abs=0.01)
        assert float(S[a, a]) == pytest.approx(float(var.mean() + mu.var()), abs=0.02)


@pytest.mark.parametrize("check_below", [0, 2**15])  # bound check always / small problems clamp all tiles
def test_q_contract_caps_only_the_tiles_that_reach_the_exponent_cap(monkeypatch, check_below, contract_path):
    """Exponents past the cap (pair 1 only) are clamped with a zero derivative; other tiles need not be."""
    import sys

    from dynamics_models.moment_match import _EXPONENT_MAX, _tiles_reaching_cap

    monkeypatch.setattr(sys.modules["dynamics_models.moment_match"], "_CAP_CHECK_ENTRIES", check_below)

    left, right, wl, wr, Wc = _contract_inputs(5, (2,), P=4, nd=2, m=6, K=3, wc_grad=False)
    with torch.no_grad():
        left[0, 1, 2, :] = torch.tensor([40.0, 0.0, 0.0], dtype=DT)  # X = 800 and 600 in pair 1
        right[0, 1, :3, 0] = torch.tensor([20.0, -1.0, 15.0], dtype=DT)
        wl[0, 1, 2] = 1e-250  # keeps the capped products finite
    capping = _tiles_reaching_cap(left, right, [(0, 1), (1, 2), (2, 3), (3, 4)])
    assert capping == ([False, True, False, False] if check_below == 0 else [True] * 4)
    args = (left, right, wl, wr)
    X = (left @ right.transpose(-1, -2)).detach()
    assert float(X.max()) > _EXPONENT_MAX
    val = _QContract.apply(*args, Wc, 1)
    Ex = torch.expm1(X.clamp(max=_EXPONENT_MAX))
    W = wl[..., :, None] * wr[..., None, :]
    W = torch.cat([W[..., :2, :, :] * Wc, W[..., 2:, :, :]], dim=-3)
    torch.testing.assert_close(val, (W * Ex).sum((-1, -2)), rtol=1e-13, atol=1e-14)
    val.sum().backward()
    # row 2 of pair 1 meets the cap at columns 0 and 2: they drop out of its gradient, the others count
    x = X[0, 1, 2]
    keep = x <= _EXPONENT_MAX
    assert keep.tolist() == [False, True, False, True, True, True]
    g = torch.where(keep, torch.exp(x.clamp(max=_EXPONENT_MAX)), 0.0) * Wc[1, 2] * wr[0, 1]
    expected = wl[0, 1, 2] * (g[:, None] * right[0, 1]).sum(0)
    torch.testing.assert_close(left.grad[0, 1, 2], expected.detach(), rtol=1e-12, atol=0)


@pytest.mark.parametrize("batch", [(), (3,)])
@pytest.mark.parametrize("scale", [1.0, 1e-7, 0.0])  # ordinary, tiny and zero input covariance
def test_shared_rbf_moments_equal_the_general_matcher_and_gradcheck(batch, scale):
    from dynamics_models import shared_rbf_moments

    g = torch.Generator().manual_seed(7)
    m, D, F = 6, 4, 3
    centres = torch.randn(m, D, generator=g, dtype=DT)
    w = torch.randn(m, F, generator=g, dtype=DT)
    ell = 0.6 + torch.rand(D, generator=g, dtype=DT)
    mean = 0.5 * torch.randn(*batch, D, generator=g, dtype=DT)
    A = torch.randn(*batch, D, D, generator=g, dtype=DT)
    cov = scale * 0.3 * A @ A.mT
    M, S, V = shared_rbf_moments(centres, w, ell, mean, cov)
    ref = GPMomentMatcher.from_beta(centres, w, ell.expand(F, D), torch.ones(F, dtype=DT))
    M0, S0, _, V0 = ref(mean, cov, validate=False, return_v=True)
    torch.testing.assert_close(M, M0, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(S, S0, rtol=1e-10, atol=1e-16)  # S - jitter is O(scale): relative accuracy
    torch.testing.assert_close(V, V0, rtol=1e-12, atol=1e-14)
    assert torch.equal(S, S.mT)
    if scale == 1.0:
        args = tuple(t.clone().requires_grad_(True) for t in (centres, w, ell, mean, cov))
        def f(c, w_, ls, mu, cv):  # a symmetric covariance (the Cholesky reads one triangle)
            return shared_rbf_moments(c, w_, ls, mu, 0.5 * (cv + cv.mT))

        assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-8, rtol=1e-6)


def test_shared_rbf_moments_cap_far_centres_like_the_general_matcher():
    # far centres with a short width: their q underflows to 0 while expm1 of their exponents would overflow
    from dynamics_models import shared_rbf_moments

    g = torch.Generator().manual_seed(8)
    m, D, F = 8, 3, 2
    centres = torch.randn(m, D, generator=g, dtype=DT)
    centres[4:, 0] += 50.0
    w = torch.randn(m, F, generator=g, dtype=DT)
    ell = torch.tensor([0.05, 1.0, 1.0], dtype=DT)
    mean, cov = torch.zeros(D, dtype=DT), torch.eye(D, dtype=DT)
    M, S, V = shared_rbf_moments(centres, w, ell, mean, cov)
    assert torch.isfinite(S).all()
    ref = GPMomentMatcher.from_beta(centres, w, ell.expand(F, D), torch.ones(F, dtype=DT))
    M0, S0, _, V0 = ref(mean, cov, validate=False, return_v=True)
    for a, b in ((M, M0), (S, S0), (V, V0)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(("batch", "D", "angles"), [((), 9, [3, 4, 5]), ((3,), 6, [0, 2]), ((2,), 4, [1])])
def test_trig_moments_closed_form_backward_equals_autograd_and_gradcheck(batch, D, angles, contract_path):
    """The closed-form backward of the sin/cos moments (fixed amplitudes; in C on the fused path, in torch
    otherwise) against finite differences and against autograd through the same formulas (taken when the
    amplitudes need a gradient)."""
    g = torch.Generator().manual_seed(D)
    root = (0.4 * torch.randn(*batch, D, D, generator=g, dtype=DT)).requires_grad_(True)
    mean = torch.randn(*batch, D, generator=g, dtype=DT).requires_grad_(True)

    def fn(mean, root, scale=None):
        cov = root @ root.mT + 0.01 * torch.eye(D, dtype=DT)
        return trig_moments(mean, cov, angles, scale=scale, return_v=True, validate=False)

    assert torch.autograd.gradcheck(fn, (mean, root), eps=1e-6, atol=1e-8)
    outs = fn(mean, root)
    want = "_TrigMomentsFused" if contract_path == "fused" else "_TrigMoments"
    assert type(outs[0].grad_fn).__name__.startswith(want + "Backward")
    w = [torch.randn(o.shape, generator=g, dtype=DT) for o in outs]
    closed = torch.autograd.grad(sum((o * x).sum() for o, x in zip(outs, w, strict=True)), (mean, root))
    ones = torch.ones(len(angles), dtype=DT, requires_grad=True)  # forces autograd through the formulas
    ref_outs = fn(mean, root, ones)
    ref = torch.autograd.grad(sum((o * x).sum() for o, x in zip(ref_outs, w, strict=True)), (mean, root))
    for a, b in zip(outs, ref_outs, strict=True):
        if contract_path == "torch":
            assert torch.equal(a, b)
        else:  # libm's exp / sin / cos against torch's
            torch.testing.assert_close(a, b, rtol=1e-14, atol=1e-15)
    for a, b in zip(closed, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_trig_moments_broadcast_batches(contract_path):
    """An unbatched mean with a batch of covariances (and the reverse) gives the rows of the full batch, and
    gradients summed back to each input's own shape."""
    g = torch.Generator().manual_seed(3)
    D, angles = 5, [1, 3]
    X = torch.randn(4, D, D, generator=g, dtype=DT)
    covs = (X @ X.mT / D + 0.05 * torch.eye(D, dtype=DT)).requires_grad_(True)
    mean = torch.randn(D, generator=g, dtype=DT).requires_grad_(True)
    outs = trig_moments(mean, covs, angles, return_v=True, validate=False)
    for k in range(4):
        one = trig_moments(mean, covs[k], angles, return_v=True, validate=False)
        for a, b in zip(outs, one, strict=True):
            torch.testing.assert_close(a[k], b, rtol=0, atol=0)
    gm, gc = torch.autograd.grad(sum(o.sum() for o in outs), (mean, covs))
    assert gm.shape == mean.shape and gc.shape == covs.shape
    loop = [torch.autograd.grad(sum(o.sum() for o in trig_moments(mean, covs[k], angles, return_v=True,
                                                                   validate=False)), (mean, covs))
            for k in range(4)]
    torch.testing.assert_close(gm, sum(lg[0] for lg in loop), rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(gc, sum(lg[1] for lg in loop), rtol=1e-13, atol=1e-15)


def test_broadcast_shapes_matches_torch_and_refuses_what_torch_refuses():
    import itertools

    from dynamics_models._shapes import broadcast_shapes

    sizes = [(), (1,), (3,), (2, 1), (1, 3), (2, 3), (4, 1, 1), (4, 2, 3), (5,), (2, 5)]
    for shapes in itertools.product(sizes, repeat=3):
        try:
            want = torch.broadcast_shapes(*shapes)
        except RuntimeError:
            with pytest.raises(RuntimeError, match="do not broadcast"):
                broadcast_shapes(*shapes)
            continue
        assert broadcast_shapes(*shapes) == want
    assert broadcast_shapes(torch.Size([2, 1]), torch.Size([7])) == torch.Size([2, 7])
