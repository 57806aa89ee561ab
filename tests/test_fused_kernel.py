"""The fused C kernel of the Q contraction (``dynamics_models/_qcontract.c``) against the torch path.

Same values and gradients to round-off at realistic and awkward sizes (``m`` not a multiple of the
kernel's blocks, every supported input width, batches, broadcast weights, capped exponents), its own
``expm1``/``exp`` to a few ulp, results independent of the thread count, and the torch fallback past the
widest supported input.
"""

from __future__ import annotations

import sys
import time

import pytest
import torch

from dynamics_models import GPMomentMatcher, _fused
from dynamics_models.moment_match import (
    _EXPONENT_MAX,
    _pair_operands,
    _pair_operands_torch,
    _PairContract,
    _pairs,
    _QContract,
)

MM = sys.modules["dynamics_models.moment_match"]  # the module (the package exports a function of that name)

DT = torch.float64
EPS = torch.finfo(DT).eps


REAL_KERNEL = _fused.kernel  # the module's own chooser (tests below patch the attribute)


@pytest.fixture(autouse=True)
def _through_the_kernel(request, monkeypatch):
    """The kernel's own tests run through it (the test's width, else the host's), even on a CPU where torch
    is the faster default."""
    k = request.getfixturevalue("kern") if "kern" in request.fixturenames else _fused.built_kernel()
    if k is not None:
        monkeypatch.setattr(_fused, "kernel", lambda: k)


@pytest.fixture(scope="module", params=_fused.VECTOR_WIDTHS, ids=lambda w: f"vw{w}")
def kern(request):
    """The kernel compiled for each vector width (2, 4, 8 doubles): the host's own is one of them, and every
    width runs on any host, so the code each CPU family compiles is tested on this one."""
    if _fused._compiler() is None:
        pytest.skip("no C compiler: the fused kernel cannot be built here")
    k = _fused.Kernel(_fused.build(vector_width=request.param))
    assert k.vector_width == request.param
    return k


def test_an_unknown_vector_width_is_a_clear_error():
    with pytest.raises(ValueError, match=r"vector_width must be one of \(2, 4, 8\)"):
        _fused.build(vector_width=3)


def test_the_host_build_has_the_host_vector_width():
    k = _fused.built_kernel()
    if k is None:
        if _fused._compiler() is not None:
            pytest.fail("a C compiler is present but the fused kernel did not build (see the log)")
        pytest.skip("no C compiler: the fused kernel cannot be built here")
    flags = _fused._cpu_id()
    expect = 8 if " avx512f" in flags else 4 if " avx " in flags or " avx2" in flags else 2
    assert k.vector_width == expect


def test_kernel_expm1_and_exp_are_accurate_to_a_few_ulp(kern):
    x = torch.cat([
        torch.linspace(-720.0, 710.0, 400_001, dtype=DT),
        torch.linspace(-2.0, 2.0, 100_001, dtype=DT),
        torch.logspace(-300, 0, 2_000, dtype=DT),
        -torch.logspace(-300, 0, 2_000, dtype=DT),
        torch.tensor([0.0, -0.0, 0.5 * 0.6931471805599453, -0.5 * 0.6931471805599453], dtype=DT),
    ])
    xc = x.clamp(-700.0, 700.0)
    for which, ref in (("expm1", torch.expm1(xc)), ("exp", torch.exp(xc))):
        y = kern.elementwise(x, which)
        rel = (y - ref).abs() / ref.abs().clamp_min(1e-300)
        assert float(rel.max()) < 4 * EPS, which
    assert float(kern.elementwise(torch.tensor([0.0], dtype=DT), "expm1")[0]) == 0.0


def _contract_args(seed, batch, P, nd, m, K, wc_batch=()):
    g = torch.Generator().manual_seed(seed)
    left = 0.3 * torch.randn(*batch, P, m, K, generator=g, dtype=DT)
    right = 0.3 * torch.randn(*batch, P, m, K, generator=g, dtype=DT)
    wl = torch.randn(*batch, P, m, generator=g, dtype=DT)
    wr = torch.randn(*batch, P, m, generator=g, dtype=DT)
    Wc = torch.randn(*wc_batch, nd, m, m, generator=g, dtype=DT) if nd else None
    return left, right, wl, wr, Wc


def _value_and_grads(args, per_tile=3):
    left, right, wl, wr, Wc = (None if t is None else t.detach().clone() for t in args)
    for t in (left, right, wl, wr):
        t.requires_grad_(True)
    val = _QContract.apply(left, right, wl, wr, Wc, per_tile)
    gw = torch.linspace(0.5, 1.5, val.numel(), dtype=DT).reshape(val.shape)
    (val * gw).sum().backward()
    return [val.detach(), left.grad, right.grad, wl.grad, wr.grad]


def _assert_same(a, b, rtol=1e-12):
    for x, y in zip(a, b, strict=True):
        scale = float(y.abs().max())
        assert float((x - y).abs().max()) <= rtol * max(scale, 1e-300), (float((x - y).abs().max()), scale)


@pytest.mark.parametrize(
    ("batch", "P", "nd", "m", "K", "wc_batch"),
    [
        ((), 6, 3, 37, 20, ()),  # m not a multiple of 8 or 16
        ((2,), 10, 4, 16, 8, ()),  # exact multiples
        ((3,), 3, 0, 9, 1, ()),  # no diagonal weights, one input column
        ((2, 2), 5, 2, 23, 17, (2, 2)),  # weights per batch element
        ((2,), 4, 2, 40, 32, (1,)),  # widest supported input, broadcast weights
        ((), 3, 1, 1, 5, ()),  # a single centre
    ],
)
def test_fused_contraction_equals_the_torch_path(kern, monkeypatch, batch, P, nd, m, K, wc_batch):
    args = _contract_args(0, batch, P, nd, m, K, wc_batch)
    fused = _value_and_grads(args)
    monkeypatch.setattr(_fused, "kernel", lambda: None)
    _assert_same(fused, _value_and_grads(args))


def test_fused_contraction_caps_exponents_like_the_torch_path(kern, monkeypatch):
    left, right, wl, wr, Wc = _contract_args(1, (2,), 4, 2, 19, 6)
    with torch.no_grad():
        left[1, 0, 3, 0], right[1, 0, :5, 0] = 60.0, torch.tensor([12.0, -3.0, 9.0, 0.5, 20.0], dtype=DT)
        wl[1, 0, 3] = 1e-300  # keeps the capped products finite
    assert float((left @ right.mT).max()) > _EXPONENT_MAX
    args = (left, right, wl, wr, Wc)
    fused = _value_and_grads(args)
    assert all(bool(torch.isfinite(t).all()) for t in fused)
    monkeypatch.setattr(_fused, "kernel", lambda: None)
    _assert_same(fused, _value_and_grads(args))


@pytest.mark.parametrize("scale", [0.02, 0.09, 0.3, (0.02, 0.3)])
@pytest.mark.parametrize(("K", "nd"), [(26, 2), (1, 1), (2, 0), (11, 1)])
def test_forward_and_gradient_parts_equal_torch_in_every_exponent_tier(kern, monkeypatch, scale, K, nd):
    """Each row block evaluates expm1 / exp by the range of its exponents (|X| below 1/16, below ln2 / 2, or
    any): values, ``yl`` and ``ca`` of the forward against torch's formulas, and the general path's
    gradients, with exponents in one tier, and (``scale`` a pair) tiny in some blocks and large in others."""
    left, right, wl, wr, Wc = _contract_args(6, (2,), 3, nd, 43, K)
    with torch.no_grad():
        if isinstance(scale, tuple):  # rows 0-15 tiny, the rest large: blocks of different tiers
            left[..., :16, :] *= scale[0] / 0.3
            left[..., 16:, :] *= scale[1] / 0.3
            right *= scale[0] / 0.3
        else:
            left *= scale / 0.3
            right *= scale / 0.3
    X = left @ right.mT
    W = torch.ones_like(X)
    if nd:
        W[..., :nd, :, :] = Wc
    H, A = torch.expm1(X) * W, torch.exp(X) * W
    Wk = None if Wc is None else Wc[None]
    val, hr, hl, yl, ca = kern.forward(left.contiguous(), right.contiguous(), wl, wr, Wk, nd, _EXPONENT_MAX,
                                       gradient_parts=True)
    expect = [(wl[..., :, None] * H * wr[..., None, :]).sum((-1, -2)), (H * wr[..., None, :]).sum(-1),
              (wl[..., :, None] * H).sum(-2), A @ (wr[..., None] * right), (wl[..., :, None] * A).sum(-2)]
    _assert_same([val, hr, hl, yl, ca], expect, rtol=1e-13)
    fused = _value_and_grads((left, right, wl, wr, Wc))
    monkeypatch.setattr(_fused, "kernel", lambda: None)
    _assert_same(fused, _value_and_grads((left, right, wl, wr, Wc)))


def test_fused_results_do_not_depend_on_the_thread_count(kern):
    args = _contract_args(2, (2,), 15, 5, 70, 20)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _value_and_grads(args)
        torch.set_num_threads(2)
        two = _value_and_grads(args)
    finally:
        torch.set_num_threads(before)
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize(("ub", "tb", "E", "m", "D"), [
    ((), (), 1, 1, 1), ((), (), 3, 5, 4), ((2,), (2,), 4, 9, 7), ((1,), (3,), 2, 6, 30), ((3,), (), 3, 4, 5),
])
def test_pair_operands_in_c_equal_the_torch_ops_and_gradcheck(kern, ub, tb, E, m, D):
    g = torch.Generator().manual_seed(E * 100 + m + D)
    pairs = _pairs(E, torch.device("cpu"))
    P = len(pairs.ia)
    # a general (non-symmetric) T, so the gradient formulas are checked in full
    args = [torch.randn(*shape, generator=g, dtype=DT).requires_grad_(True)
            for shape in ((*ub, E, m, D), (*tb, P, D, D), (*ub, E, m), (*tb, P))]
    left, right = _pair_operands(*args, pairs)
    ref_left, ref_right = _pair_operands_torch(*args, pairs.ia, pairs.ib)
    torch.testing.assert_close(left, ref_left, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(right, ref_right, rtol=1e-13, atol=1e-13)
    if m * D <= 60:
        fn = lambda *a: _pair_operands(*a, pairs)  # noqa: E731
        assert torch.autograd.gradcheck(fn, tuple(args), eps=1e-6, atol=1e-8)
    w = [torch.randn(ref_left.shape, generator=g, dtype=DT) for _ in range(2)]
    grads = torch.autograd.grad((left * w[0]).sum() + (right * w[1]).sum(), args)
    ref = torch.autograd.grad((ref_left * w[0]).sum() + (ref_right * w[1]).sum(), args)
    _assert_same(list(grads), list(ref), rtol=1e-12)


def test_pair_operands_do_not_depend_on_the_thread_count(kern):
    g = torch.Generator().manual_seed(5)
    E, m, D = 4, 300, 16  # above the kernel's threshold for running on several threads
    pairs = _pairs(E, torch.device("cpu"))
    args = [torch.randn(*shape, generator=g, dtype=DT).requires_grad_(True)
            for shape in ((E, m, D), (len(pairs.ia), D, D), (E, m), (len(pairs.ia),))]
    w = torch.randn(len(pairs.ia), m, D + 2, generator=g, dtype=DT)

    def run():
        left, right = _pair_operands(*args, pairs)
        grads = torch.autograd.grad((left * w).sum() + (right * w).sum(), args)
        return [left.detach(), right.detach(), *grads]

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(2)
        two = run()
    finally:
        torch.set_num_threads(before)
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)


def test_moment_matching_through_the_kernel_equals_the_torch_path(kern, monkeypatch):
    g = torch.Generator().manual_seed(3)
    n, D, E = 45, 18, 4
    X = torch.randn(n, D, generator=g, dtype=DT)
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=DT) / 4)
    ell = 1.5 + torch.rand(E, D, generator=g, dtype=DT)
    sf2, sn2 = 0.5 + torch.rand(E, generator=g, dtype=DT), torch.full((E,), 0.01, dtype=DT)
    mm = GPMomentMatcher(X, Y, ell, sf2, sn2)
    A = torch.randn(D, D, generator=g, dtype=DT)
    mean0 = 0.1 * torch.randn(3, D, generator=g, dtype=DT)
    cov0 = (0.05 * A @ A.T / D + 0.01 * torch.eye(D, dtype=DT)).expand(3, D, D)

    def run():
        mean, cov = mean0.clone().requires_grad_(True), cov0.clone().requires_grad_(True)
        M, S, C = mm(mean, cov)
        (M.sum() + (S * S).sum() + C.sum()).backward()
        return [M.detach(), S.detach(), C.detach(), mean.grad, cov.grad]

    fused = run()
    monkeypatch.setattr(_fused, "kernel", lambda: None)
    _assert_same(fused, run(), rtol=1e-11)


def _gp(seed, n, D, E, *, kind="exact", model_batch=()):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(*model_batch, n, D, generator=g, dtype=DT)
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=DT) / 3)
    ell = 0.8 + 2 * torch.rand(*model_batch, E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(*model_batch, E, generator=g, dtype=DT)
    if kind == "rbf":  # the policy's network, weights given
        return GPMomentMatcher.from_beta(X, Y, ell, sf2)
    sn2 = 0.01 + 0.02 * torch.rand(*model_batch, E, generator=g, dtype=DT)
    Z = X[..., : n // 3, :] + 0.05 if kind == "fitc" else None
    return GPMomentMatcher(X, Y, ell, sf2, sn2, inducing=Z, model_uncertainty=kind != "mean-only")


def _gaussian(seed, batch, D, scale=0.05):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(*batch, D, D, generator=g, dtype=DT)
    return (0.3 * torch.randn(*batch, D, generator=g, dtype=DT),
            scale * A @ A.mT / D + 1e-3 * torch.eye(D, dtype=DT))


def _moments_and_grads(mm, mean0, cov0):
    mean, cov = mean0.clone().requires_grad_(True), cov0.clone().requires_grad_(True)
    M, S, C = mm(mean, cov)
    wS = torch.linspace(0.2, 1.7, S.shape[-1] ** 2, dtype=DT).reshape(S.shape[-2:])
    (M.sum() + (S * wS).sum() + (C * C).sum()).backward()
    return [M.detach(), S.detach(), C.detach(), mean.grad, cov.grad]


@pytest.mark.parametrize(("Ec", "batch", "model_batch"),
                         [(1, (), ()), (4, (), ()), (1, (3,), ()), (4, (2,), (2,))])
def test_mean_block_equals_the_torch_ops(kern, Ec, batch, model_batch):
    """The C mean block against the torch ops it replaces: the seven outputs, and the gradients with respect
    to the input mean and (symmetrised) covariance for weighted incoming gradients on every output; centres
    shared (``Ec = 1``) or per output, several input distributions and model batches."""
    g = torch.Generator().manual_seed(21)
    E, m, D = 4, 29, 7
    centres = torch.randn(*model_batch, Ec, m, D, generator=g, dtype=DT)
    ell = 0.7 + torch.rand(*model_batch, E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(*model_batch, E, generator=g, dtype=DT)
    beta = torch.randn(*model_batch, E, m, generator=g, dtype=DT)
    mean0, cov0 = _gaussian(22, batch, D, scale=0.3)
    weights = None

    def run(fused):
        nonlocal weights
        mean, cov = mean0.clone().requires_grad_(True), cov0.clone().requires_grad_(True)
        if fused:
            out = MM._MeanBlock.apply(mean, cov, centres, ell, sf2, beta, kern)
        else:
            q, w, gg, M, ld, V, _, u = MM._mean_block_torch(centres, beta, 1.0 / ell, sf2, mean, cov, True)
            out = (q, w, gg, M, ld, V, u)
        if weights is None:
            weights = [torch.randn(o.shape, generator=g, dtype=DT) for o in out[:-1]]
        sum(((o * wo).sum() for o, wo in zip(out[:-1], weights, strict=True))).backward()
        assert not out[-1].requires_grad
        return [o.detach() for o in out] + [mean.grad, 0.5 * (cov.grad + cov.grad.mT)]

    _assert_same(run(True), run(False), rtol=1e-12)


def test_mean_block_gradcheck(kern):
    g = torch.Generator().manual_seed(23)
    E, m, D = 3, 11, 4
    centres = torch.randn(1, m, D, generator=g, dtype=DT)
    ell = 0.7 + torch.rand(E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=DT)
    beta = torch.randn(E, m, generator=g, dtype=DT)
    mean0, cov0 = _gaussian(24, (2,), D, scale=0.3)
    root = torch.linalg.cholesky(cov0).requires_grad_(True)

    def fn(mean, L):
        return MM._MeanBlock.apply(mean, L @ L.mT, centres, ell, sf2, beta, kern)[:-1]

    assert torch.autograd.gradcheck(fn, (mean0.requires_grad_(True), root), eps=1e-6, atol=1e-8)


def test_mean_block_names_an_indefinite_input(kern):
    mean, cov = torch.zeros(2, 3, dtype=DT), torch.zeros(2, 3, 3, dtype=DT)
    cov[1, 1, 1] = -5.0
    with pytest.raises(torch.linalg.LinAlgError, match=r"input 1, output 0"):
        MM._MeanBlock.apply(mean, cov, torch.zeros(1, 4, 3, dtype=DT), torch.ones(2, 3, dtype=DT),
                            torch.ones(2, dtype=DT), torch.ones(2, 4, dtype=DT), kern)


def _spy_pair_contract(monkeypatch):
    calls = []
    apply = _PairContract.apply

    def spy(*args):
        calls.append(1)
        return apply(*args)

    monkeypatch.setattr(_PairContract, "apply", spy)
    return calls


@pytest.mark.parametrize(("kind", "n", "D", "E", "batch", "model_batch"), [
    ("exact", 37, 18, 4, (), ()),
    ("exact", 30, 6, 3, (3,), ()),  # several input distributions
    ("fitc", 45, 7, 3, (2,), ()),
    ("mean-only", 25, 5, 5, (), ()),
    ("rbf", 10, 12, 8, (2,), (2,)),  # one network per restart
    ("exact", 300, 20, 9, (), ()),  # the swimmer's size (several threads)
])
def test_pair_contract_equals_the_general_kernel_path(kern, monkeypatch, kind, n, D, E, batch, model_batch):
    """The fast path (fixed centres: gradients formed in the forward pass) against the kernel's backward."""
    mm = _gp(10 + n, n, D, E, kind=kind, model_batch=model_batch)
    mean0, cov0 = _gaussian(n + D, batch, D)
    calls = _spy_pair_contract(monkeypatch)
    fast = _moments_and_grads(mm, mean0, cov0)
    assert calls, "the fast path was not taken"
    monkeypatch.setattr(MM, "_pair_contract_kernel", lambda *a: None)
    _assert_same(fast, _moments_and_grads(mm, mean0, cov0), rtol=1e-11)


def test_pair_contract_gradcheck(kern, monkeypatch):
    """Gradients of all three moments with respect to the input mean and covariance, against finite
    differences, through the fast path (exact GP with model uncertainty, and FITC)."""
    calls = _spy_pair_contract(monkeypatch)
    for kind in ("exact", "fitc"):
        mm = _gp(7, 14, 3, 2, kind=kind)
        mean0, cov0 = _gaussian(8, (2,), 3, scale=0.3)
        root = torch.linalg.cholesky(cov0).requires_grad_(True)
        fn = lambda mean, L, mm=mm: mm(mean, L @ L.mT)  # noqa: E731
        assert torch.autograd.gradcheck(fn, (mean0.requires_grad_(True), root), eps=1e-6, atol=1e-8)
    assert calls


def test_pair_contract_caps_exponents_like_the_general_path(kern, monkeypatch):
    mm = _gp(11, 20, 4, 3, kind="exact")
    mm._ell = 0.03 * mm._ell  # lengthscales near the input's spread, centres far out: exponents > 1000
    mean0, cov0 = _gaussian(12, (), 4, scale=0.002)
    top = []
    forward = kern.forward
    monkeypatch.setattr(kern, "forward", lambda left, right, *a, **k: (
        top.append(float((left @ right.mT).max())), forward(left, right, *a, **k))[1])
    fast = _moments_and_grads(mm, mean0, cov0)
    assert max(top) > 2 * _EXPONENT_MAX
    assert all(bool(torch.isfinite(t).all()) for t in fast)
    monkeypatch.setattr(MM, "_pair_contract_kernel", lambda *a: None)
    _assert_same(fast, _moments_and_grads(mm, mean0, cov0), rtol=1e-11)


def test_pair_contract_does_not_depend_on_the_thread_count(kern):
    mm = _gp(13, 200, 10, 5, kind="exact")
    mean0, cov0 = _gaussian(14, (), 10)
    before = torch.get_num_threads()
    runs = []
    try:
        for torch_threads, kernel_threads in ((1, 0), (2, 0), (1, 2), (2, 1)):
            torch.set_num_threads(torch_threads)
            kern.set_threads(kernel_threads)
            assert kern.threads == kernel_threads
            runs.append(_moments_and_grads(mm, mean0, cov0))
    finally:
        torch.set_num_threads(before)
        kern.set_threads(0)
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a, b)


def test_inputs_wider_than_the_kernel_fall_back_to_torch(kern):
    left, right, wl, wr, Wc = _contract_args(4, (), 3, 1, 11, _fused.MAX_K + 1)
    val = _value_and_grads((left, right, wl, wr, Wc))[0]
    W = wl[..., :, None] * wr[..., None, :]
    W = torch.cat([W[:1] * Wc, W[1:]])
    torch.testing.assert_close(val, (W * torch.expm1(left @ right.mT)).sum((-1, -2)), rtol=1e-13, atol=1e-14)


def test_disabled_by_the_environment(monkeypatch):
    monkeypatch.setenv("SWIMGAIT_FUSED", "0")
    REAL_KERNEL.cache_clear()
    try:
        assert REAL_KERNEL() is None
    finally:
        monkeypatch.delenv("SWIMGAIT_FUSED")
        REAL_KERNEL.cache_clear()


def test_a_failing_compiler_gives_a_clear_error_and_the_torch_path(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("SWIMGAIT_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    with pytest.raises(RuntimeError, match="compiling _qcontract.c with .*false failed"):
        _fused.build(force=True)
    assert [p.suffix for p in tmp_path.iterdir()] == [".lock"]  # no half-written library left behind
    REAL_KERNEL.cache_clear()
    monkeypatch.setattr(_fused, "kernel", REAL_KERNEL)
    try:
        assert REAL_KERNEL() is None
        assert "using the torch implementation" in caplog.text
        args = _contract_args(5, (), 3, 1, 7, 4)
        assert torch.isfinite(_value_and_grads(args)[0]).all()
    finally:
        REAL_KERNEL.cache_clear()


def _copy_of(kern, folder):
    import shutil

    path = folder / kern.path.name
    shutil.copy(kern.path, path)
    return _fused.Kernel(path)


def test_the_default_is_the_faster_path_measured_once_and_recorded(tmp_path, monkeypatch, caplog):
    import json

    host = _fused.built_kernel()
    if host is None:
        pytest.skip("no C compiler: the fused kernel cannot be built here")
    k = _copy_of(host, tmp_path)
    with torch.no_grad():  # a process's first moment matching may be a prediction, without gradients
        entry = _fused.choose(k)  # a real measurement on this CPU, its gradients included
    assert entry["fused_ms"] > 0 and entry["torch_ms"] > 0
    assert entry["use_fused"] == (entry["fused_ms"] <= entry["torch_ms"])
    record = json.loads(k.path.with_suffix(".choice.json").read_text())
    assert record[str(torch.get_num_threads())] == entry and entry["cpu"]
    print(f"{entry['cpu']}: fused {entry['fused_ms']} ms, torch {entry['torch_ms']} ms per step")
    monkeypatch.setattr(_fused, "_time_paths", lambda *a, **kw: pytest.fail("measured again"))
    assert _fused.choose(k) == entry  # later processes read the decision
    monkeypatch.setattr(_fused, "built_kernel", lambda: k)

    def chosen_after(fused_s: float, torch_s: float):
        monkeypatch.setattr(_fused, "_time_paths", lambda *a, **kw: (fused_s, torch_s))
        _fused.choose(k, remeasure=True)
        _fused._chosen_kernel.cache_clear()
        try:
            return _fused._chosen_kernel()
        finally:
            _fused._chosen_kernel.cache_clear()

    assert chosen_after(2e-3, 1e-3) is None and chosen_after(1e-3, 2e-3) is k
    assert "the torch path is faster than the fused kernel on this CPU" in caplog.text
    monkeypatch.setenv("SWIMGAIT_FUSED", "1")  # forcing the kernel skips the choice
    assert chosen_after(2e-3, 1e-3) is k


def test_processes_that_choose_at_once_take_one_decision(tmp_path, monkeypatch):
    """Study workers start together: one measures and the others read its decision, even where their
    own timings would have chosen the other path (the paths agree to round-off, not bit for bit)."""
    import threading

    host = _fused.built_kernel()
    if host is None:
        pytest.skip("no C compiler: the fused kernel cannot be built here")
    k = _copy_of(host, tmp_path)
    calls = []

    def timings(*args, **kwargs):  # each caller would see the other path as faster than the last did
        calls.append(threading.get_ident())
        time.sleep(0.3)  # long enough for the other callers to arrive and wait
        return (1e-3, 2e-3) if len(calls) % 2 else (2e-3, 1e-3)

    monkeypatch.setattr(_fused, "_time_paths", timings)
    chosen = []
    workers = [threading.Thread(target=lambda: chosen.append(_fused.choose(k))) for _ in range(3)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert len(calls) == 1 and len(chosen) == 3
    assert all(c == chosen[0] for c in chosen) and chosen[0]["use_fused"]
