"""Moments of the PILCO building blocks (squash, trig features, loss, policies) against seeded Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynamics_models import _fused
from sim.errors import ConfigError
from sim.interface import CommandSpace, StateSpace
from transfer.pilco import LinearPolicy, RBFLinearPolicy, RBFPolicy, SaturatingLoss, squash, squash_moments
from transfer.pilco._features import TrigFeatures
from transfer.pilco._squash import _SquashMomentsFused, sin_moments, squash_moments_gain

N_MC = 200_000
D64 = torch.float64


def _gaussian(dim: int, seed: int, scale: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(dim, generator=g, dtype=D64)
    A = scale * torch.randn(dim, dim, generator=g, dtype=D64)
    return m, A @ A.T + 1e-3 * torch.eye(dim, dtype=D64)


def _samples(m: torch.Tensor, s: torch.Tensor, seed: int, n: int = N_MC) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return m + torch.randn(n, len(m), generator=g, dtype=D64) @ torch.linalg.cholesky(s).T


def _mc(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    yc, xc = y - y.mean(0), x - x.mean(0)
    return y.mean(0), yc.T @ yc / len(y), xc.T @ yc / len(y)


def _close(a: torch.Tensor, b: torch.Tensor, atol: float) -> None:
    assert torch.allclose(a, b, atol=atol, rtol=0), f"max |diff| {float((a - b).abs().max()):.3g}\n{a}\n{b}"


# --------------------------------------------------------------------------------------------------
def test_sin_moments_match_mc() -> None:
    m, s = _gaussian(3, 0)
    A = torch.tensor([[1.0, 0.0, 0.5], [0.0, 2.0, -1.0], [1.0, 1.0, 1.0]], dtype=D64)
    b = torch.tensor([0.1, -0.4, 1.0], dtype=D64)
    M, S, V = sin_moments(m, s, A, b)
    x = _samples(m, s, 1)
    Mm, Sm, Cm = _mc(x, torch.sin(x @ A.T + b))
    _close(M, Mm, 5e-3)
    _close(S, Sm, 5e-3)
    _close(s @ V, Cm, 1e-2)


@pytest.mark.parametrize("seed", [0, 1])
def test_squash_moments_match_mc(seed: int, contract_path: str) -> None:
    m, s = _gaussian(3, seed, scale=0.8)
    low = torch.tensor([-2.0, 0.0, 0.5], dtype=D64)
    high = torch.tensor([2.0, 3.0, 0.7], dtype=D64)
    M, S, C = squash_moments(m, s, low, high)
    x = _samples(m, s, 10 + seed)
    u = squash(x, low, high)
    assert torch.all(u >= low - 1e-12) and torch.all(u <= high + 1e-12)
    Mm, Sm, Cm = _mc(x, u)
    half = (high - low) / 2
    _close(M / half, Mm / half, 6e-3)
    _close(S / torch.outer(half, half), Sm / torch.outer(half, half), 6e-3)
    _close(C / half, Cm / half, 1e-2)


def test_squash_batched_equals_loop(contract_path: str) -> None:
    ms, ss = zip(*[_gaussian(2, k) for k in range(4)], strict=True)
    m, s = torch.stack(ms), torch.stack(ss)
    low, high = -torch.ones(2, dtype=D64), 2 * torch.ones(2, dtype=D64)
    Mb, Sb, Cb = squash_moments(m.view(2, 2, 2), s.view(2, 2, 2, 2), low, high)
    for k in range(4):
        M, S, C = squash_moments(m[k], s[k], low, high)
        i, j = divmod(k, 2)
        _close(Mb[i, j], M, 1e-14)
        _close(Sb[i, j], S, 1e-14)
        _close(Cb[i, j], C, 1e-14)


def test_trig_features_match_mc() -> None:
    f = TrigFeatures(4, angle_indices=(1, 3))
    m, s = _gaussian(4, 3, scale=0.6)
    fm, fs, G = f.moments(m, s)
    assert f.dim == 6 and fm.shape == (6,) and fs.shape == (6, 6) and G.shape == (4, 6)
    x = _samples(m, s, 4)
    Mm, Sm, Cm = _mc(x, f.point(x))
    _close(fm, Mm, 5e-3)
    _close(fs, Sm, 5e-3)
    _close(s @ G, Cm, 1e-2)
    assert torch.linalg.eigvalsh(fs).min() > -1e-12


# --------------------------------------------------------------------------------------------------
STATE = StateSpace(("roll_rate", "roll", "depth"), ("rad/s", "rad", "m"), angle_indices=(1,))


def test_loss_rates_only_is_exact_vs_mc() -> None:
    """Without weighted angles the loss features are the state itself: the expectation is exact."""
    loss = SaturatingLoss(STATE, target=[1.0, 0.0, 2.0], weights=[1.0, 0.0, 0.5], width=0.7)
    m, s = _gaussian(3, 5, scale=0.6)
    E, V = loss.moments(m, s, variance=True)
    lv = loss.point(_samples(m, s, 6))
    assert abs(float(E) - float(lv.mean())) < 4e-3
    assert abs(float(V) - float(lv.var())) < 4e-3


@pytest.mark.parametrize("angle_sd", [0.05, 0.3])
def test_loss_with_angle_target_vs_mc(angle_sd: float) -> None:
    """Angle targets go through (sin, cos), moment-matched as Gaussian (pilco lossSat): close to MC.

    The Gaussian treatment of (sin, cos) is an approximation; its error grows with the angle's variance,
    hence the wider tolerance at 0.3 rad.
    """
    loss = SaturatingLoss(STATE, target=[0.5, np.pi, 0.0], weights=[0.3, 1.0, 0.0], width=0.5)
    m = torch.tensor([0.2, 2.6, 5.0], dtype=D64)
    s = torch.diag(torch.tensor([0.2, angle_sd, 0.1], dtype=D64) ** 2)
    s[0, 1] = s[1, 0] = 0.5 * 0.2 * angle_sd
    E, V = loss.moments(m, s, variance=True)
    lv = loss.point(_samples(m, s, 7))
    tol = 3e-3 if angle_sd < 0.1 else 2e-2
    assert abs(float(E) - float(lv.mean())) < tol
    assert abs(float(V) - float(lv.var())) < tol


def test_loss_scale_mixture_is_exact_vs_mc() -> None:
    """Several widths (pilcoV0.9's scale mixture): the mean of the per-width losses; without weighted
    angles its expectation and its variance (with the covariances between the terms) are exact."""
    loss = SaturatingLoss(STATE, target=[1.0, 0.0, 2.0], weights=[1.0, 0.0, 0.5], width=[1.0, 0.5, 0.25])
    assert loss.width == (1.0, 0.5, 0.25) and loss.widths == (1.0, 0.5, 0.25)
    m, s = _gaussian(3, 5, scale=0.6)
    m = m + torch.tensor([0.6, 0.0, 1.5], dtype=D64)  # near the target, where the widths differ most
    E, V = loss.moments(m, s, variance=True)
    lv = loss.point(_samples(m, s, 6))
    assert abs(float(E) - float(lv.mean())) < 3e-3
    assert abs(float(V) - float(lv.var())) < 2e-3
    terms = [SaturatingLoss(STATE, loss.target, loss.weights, w) for w in loss.widths]
    x = _samples(m, s, 8, n=50)
    _close(loss.point(x), sum(t.point(x) for t in terms) / 3, 1e-15)
    _close(E, sum(t.expected(m, s) for t in terms) / 3, 1e-15)
    # the mixture's variance is not the mean of the terms' variances: the terms are correlated
    assert float(V) > float(sum(t.moments(m, s, variance=True)[1] for t in terms)) / 9
    one = SaturatingLoss(STATE, loss.target, loss.weights, [0.7])
    assert one.width == (0.7,)
    _close(one.point(x), SaturatingLoss(STATE, loss.target, loss.weights, 0.7).point(x), 1e-15)
    again = SaturatingLoss.from_dict(loss.to_dict(), STATE)
    assert again.width == loss.width and loss.to_dict()["width"] == [1.0, 0.5, 0.25]
    assert SaturatingLoss.from_dict(terms[1].to_dict(), STATE).width == 0.5


def test_loss_scale_mixture_gradient() -> None:
    """The mixture's expected loss is differentiable in the state mean and covariance (finite differences)."""
    loss = SaturatingLoss(STATE, target=[0.5, np.pi, 0.0], weights=[0.3, 1.0, 0.1], width=(1.0, 0.5))
    m0 = torch.tensor([0.2, 2.6, 0.4], dtype=D64, requires_grad=True)
    A = torch.tensor([[0.3, 0.0, 0.0], [0.1, 0.2, 0.0], [0.0, 0.1, 0.4]], dtype=D64, requires_grad=True)

    def f(m: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return loss.expected(m, a @ a.T + 1e-3 * torch.eye(3, dtype=D64))

    assert torch.autograd.gradcheck(f, (m0, A))


def test_loss_point_values_and_zero_cov_limit() -> None:
    loss = SaturatingLoss(STATE, target=[0.0, np.pi, 0.0], weights=[0.0, 1.0, 0.0], width=0.5)
    # at the target (up to 2 pi wraps) the loss is 0; hanging down (angle 0) it is 1 - exp(-0.5 * 4 / 0.25)
    x = torch.tensor(
        [[3.0, np.pi, 9.0], [0.0, -np.pi, 0.0], [0.0, 3 * np.pi, 1.0], [0.0, 0.0, 0.0]], dtype=D64
    )
    _close(loss.point(x), torch.tensor([0.0, 0.0, 0.0, 1 - np.exp(-8.0)], dtype=D64), 1e-12)
    m = torch.tensor([0.1, 2.0, 0.0], dtype=D64)
    E, _ = loss.moments(m, torch.zeros(3, 3, dtype=D64))
    _close(E, loss.point(m), 1e-12)
    states = np.array([[0.0, 0.0, 0.0], [0.0, np.pi, 0.0], [0.0, 0.0, 0.0]])
    assert loss.episode_cost(states) == pytest.approx(1 - np.exp(-8.0), abs=1e-12)


def test_loss_from_task_and_validation() -> None:
    class Task:
        width = 0.4

        def loss_target(self, ss: StateSpace) -> np.ndarray:
            return np.array([0.0, 1.0, 0.0])

        def loss_weights(self, ss: StateSpace) -> np.ndarray:
            return np.array([0.0, 1.0, 2.0])

    loss = SaturatingLoss.from_task(Task(), STATE)
    assert loss.width == 0.4 and loss.features.dim == 3  # depth + sin/cos(roll); roll_rate ignored
    with pytest.raises(ValueError, match=r"needs \(3,\)"):
        SaturatingLoss(STATE, [0.0, 1.0], [1.0, 1.0], 0.5)
    for bad in (0.0, [], [1.0, -0.5], [1.0, float("nan")], "wide", [[1.0]]):
        with pytest.raises(ValueError, match="width must be a positive number or a list"):
            SaturatingLoss(STATE, [0.0, 1.0, 0.0], [1.0, 1.0, 1.0], bad)
    with pytest.raises(ValueError, match="at least one"):
        SaturatingLoss(STATE, [0.0, 1.0, 0.0], [0.0, 0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="expected"):
        loss.episode_cost(np.zeros((4, 2)))


# --------------------------------------------------------------------------------------------------
CMD = CommandSpace(("a", "b"), low=np.array([-1.0, 0.0]), high=np.array([1.0, 2.5]))


def test_rbf_pre_moments_exact_vs_mc() -> None:
    """The RBF network under a Gaussian input (feature space): mean-only moment matching is exact."""
    pol = RBFPolicy.random(STATE, CMD, 6, seed=0, init_state_std=[0.5, 0.8, 0.5])
    D = pol.feature_dim
    m, s = _gaussian(D, 8, scale=0.4)
    with torch.no_grad():
        M, S, V = pol.pre_moments(m, s)
        x = _samples(m, s, 9)
        Mm, Sm, Cm = _mc(x, pol.pre_command(x))
    _close(M, Mm, 5e-3)
    _close(S, Sm, 5e-3)  # includes pilco gp2's 1e-6 diagonal jitter
    _close(s @ V, Cm, 5e-3)


def _rbf_linear(n_basis: int, seed: int, scale: float = 0.6) -> RBFLinearPolicy:
    """A random RBF-plus-linear policy with a non-zero linear part (random() starts it at zero)."""
    pol = RBFLinearPolicy.random(STATE, CMD, n_basis, seed=seed, init_state_std=[0.5, 0.8, 0.5])
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        pol.weight.copy_(scale * torch.randn(pol.weight.shape, generator=g, dtype=D64))
        pol.bias.copy_(scale * torch.randn(pol.bias.shape, generator=g, dtype=D64))
    return pol


def test_rbf_linear_pre_moments_exact_vs_mc() -> None:
    """RBF network plus linear map under a Gaussian input: exact, cross terms included."""
    pol = _rbf_linear(6, seed=3)
    m, s = _gaussian(pol.feature_dim, 8, scale=0.4)
    with torch.no_grad():
        M, S, V = pol.pre_moments(m, s)
        x = _samples(m, s, 9)
        Mm, Sm, Cm = _mc(x, pol.pre_command(x))
        # without the cross terms the covariance would be off by far more than the MC error
        _, S_rbf, V_rbf = RBFPolicy.pre_moments(pol, m, s)
        A = pol.weight
        assert float((S_rbf + A @ s @ A.T - Sm).abs().max()) > 0.05
    _close(M, Mm, 5e-3)
    _close(S, Sm, 5e-3)
    _close(s @ V, Cm, 5e-3)
    assert torch.allclose(S, S.T, atol=0)


def test_rbf_linear_starts_as_its_rbf_network() -> None:
    """random() starts the linear part at zero: the same commands and moments as the RBF policy drawn with
    the same seed."""
    a = RBFLinearPolicy.random(STATE, CMD, 5, seed=4)
    b = RBFPolicy.random(STATE, CMD, 5, seed=4)
    assert not a.weight.detach().any() and not a.bias.detach().any()
    m = torch.tensor([0.1, 0.3, -0.2], dtype=D64)
    s = torch.diag(torch.tensor([0.04, 0.03, 0.02], dtype=D64))
    with torch.no_grad():
        for x, y in zip(a.moments(m, s), b.moments(m, s), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-15)
    assert len(a.get_params()) == len(b.get_params()) + a.command_dim * (a.feature_dim + 1)
    with pytest.raises(ConfigError, match=r"RBFLinearPolicy needs weight \(2, 4\) and bias \(2,\)"):
        RBFLinearPolicy(STATE, CMD, b.centres.detach(), b.targets.detach(), weight=np.zeros((4, 2)))


def test_linear_policy_without_angles_is_exact_vs_mc() -> None:
    """No angles and a linear pre-command: the state-to-command chain is exact (Gaussian then gSat)."""
    state = StateSpace(("p", "q", "r"), ("m", "m", "m"))
    pol = LinearPolicy.random(state, CMD, seed=1, scale=0.8)
    m, s = _gaussian(3, 11, scale=0.5)
    with torch.no_grad():
        M, S, C = pol.moments(m, s)
        x = _samples(m, s, 12)
        Mm, Sm, Cm = _mc(x, pol.command(x))
    _close(M, Mm, 6e-3)
    _close(S, Sm, 6e-3)
    _close(C, Cm, 1e-2)


@pytest.mark.parametrize("kind", ["rbf", "rbf_linear", "linear"])
def test_policy_moments_close_to_mc_with_angles(kind: str) -> None:
    """Full chain state -> sin/cos -> pre-command -> squash: moment-matched, close to MC at small spread."""
    if kind == "rbf":
        pol = RBFPolicy.random(STATE, CMD, 8, seed=2, init_state_std=[0.5, 0.5, 0.5])
    elif kind == "rbf_linear":
        pol = _rbf_linear(8, seed=2, scale=0.5)
    else:
        pol = LinearPolicy.random(STATE, CMD, seed=2, scale=1.0)
    m = torch.tensor([0.1, 0.3, -0.2], dtype=D64)
    s = torch.tensor([[0.04, 0.01, 0.0], [0.01, 0.03, 0.005], [0.0, 0.005, 0.02]], dtype=D64)
    with torch.no_grad():
        M, S, C = pol.moments(m, s)
        x = _samples(m, s, 13)
        Mm, Sm, Cm = _mc(x, pol.command(x))
    _close(M, Mm, 1e-2)
    _close(S, Sm, 1e-2)
    _close(C, Cm, 5e-3)
    assert torch.linalg.eigvalsh(S).min() > 0


def test_loss_agrees_with_task_definitions() -> None:
    """Point losses equal ``sim.tasks.Task.loss`` for every paper task on the swimmer state."""
    from sim.tasks import TASKS

    ss = StateSpace(
        ("roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "yaw", "depth"),
        ("rad/s",) * 3 + ("rad",) * 3 + ("m",),
        angle_indices=(3, 4, 5),
    )
    x = np.random.default_rng(0).normal(0.0, 2.0, size=(50, 7))
    for task in TASKS:
        loss = SaturatingLoss.from_task(task, ss)
        assert np.allclose(loss.point(torch.as_tensor(x)).numpy(), task.loss(x, ss), atol=1e-13), task.name


def test_squash_moments_finite_for_huge_variance(contract_path: str) -> None:
    """Wild optimiser trial points give huge pre-command variances: moments stay finite and correct."""
    low, high = -torch.ones(2, dtype=D64), torch.ones(2, dtype=D64)
    m = torch.tensor([3.0, -1.0], dtype=D64, requires_grad=True)
    s = torch.tensor([[1e4, 3e3], [3e3, 2e3]], dtype=D64).requires_grad_(True)
    M, S, C = squash_moments(m, s, low, high)
    (M.sum() + S.sum() + C.sum()).backward()
    assert all(bool(torch.isfinite(t).all()) for t in (M, S, C, m.grad, s.grad))
    # the angle is spread over many periods: E[u] ~ 0 and Var[u] -> (81 + 1) / 64 / 2 (sum of two sines)
    assert torch.allclose(M, torch.zeros(2, dtype=D64), atol=1e-12)
    assert torch.allclose(torch.diagonal(S), torch.full((2,), 82 / 128, dtype=D64), atol=1e-9)


@pytest.mark.parametrize(("batch", "scale"), [((), 0.3), ((3,), 1.5)])
def test_squash_moments_in_c_equal_the_formulas_and_gradcheck(batch, scale, monkeypatch) -> None:
    """The C squash moments (scale 1.5 reaches the large-variance branch) against the torch formulas,
    values and gradients, and against finite differences; an unbatched mean broadcasts against batched
    covariances."""
    k = _fused.built_kernel()
    if k is None:
        if _fused._compiler() is not None:
            pytest.fail("a C compiler is present but the fused kernel did not build (see the log)")
        pytest.skip("no C compiler: the fused kernel cannot be built here")
    monkeypatch.setattr(_fused, "kernel", lambda: k)  # the kernel, even where torch is the faster default
    g = torch.Generator().manual_seed(len(batch))
    F = 8
    low = torch.tensor([0.0, 0.0, -np.pi, -1.0] * 2, dtype=D64)
    high = torch.tensor([1.0, 3.0, np.pi, 1.0] * 2, dtype=D64)
    X = scale * torch.randn(*batch, F, F, generator=g, dtype=D64)
    cov = (X @ X.mT / F + 0.01 * torch.eye(F, dtype=D64)).requires_grad_(True)
    mean = torch.randn(F, generator=g, dtype=D64).requires_grad_(True)
    fused = squash_moments_gain(mean, cov, low, high)
    assert type(fused[0].grad_fn).__name__.startswith(_SquashMomentsFused.__name__)
    w = [torch.randn(o.shape, generator=g, dtype=D64) for o in fused]
    g_fused = torch.autograd.grad(sum((o * x).sum() for o, x in zip(fused, w, strict=True)), (mean, cov))
    with monkeypatch.context() as mp:
        mp.setattr(_fused, "kernel", lambda: None)
        ref = squash_moments_gain(mean, cov, low, high)
        g_ref = torch.autograd.grad(sum((o * x).sum() for o, x in zip(ref, w, strict=True)), (mean, cov))
    for a, b in zip(fused, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(g_fused[0], g_ref[0], rtol=1e-12, atol=1e-13)
    sym = lambda t: 0.5 * (t + t.mT)  # noqa: E731 - the C path spreads d/dcov over both triangles
    torch.testing.assert_close(sym(g_fused[1]), sym(g_ref[1]), rtol=1e-12, atol=1e-13)
    assert torch.autograd.gradcheck(lambda m, c: squash_moments_gain(m, c, low, high), (mean, cov))


@pytest.mark.parametrize("kind", ["rbf", "rbf_linear", "linear"])
def test_policy_inputs_leave_the_ignored_entries_out(kind: str) -> None:
    """``inputs`` (pilco's poli): the command does not depend on the left-out entry, the moments stay exact
    (Monte Carlo), its cross-covariance with the command is only what it shares with the inputs, and the
    policy round-trips through to_dict (an older save without the key sees every entry)."""
    from transfer.pilco import BasePolicy

    inputs = ("roll_rate", "depth")  # the angle left out
    if kind == "linear":
        pol = LinearPolicy.random(STATE, CMD, seed=4, scale=1.0, inputs=inputs)
    else:
        family = RBFPolicy if kind == "rbf" else RBFLinearPolicy
        pol = family.random(STATE, CMD, 6, seed=4, init_state_std=[0.5, 0.5, 0.5], inputs=inputs)
    assert pol.inputs == inputs and pol.feature_dim == 2
    x = torch.tensor([[0.2, 0.0, 0.1], [0.2, 2.5, 0.1]], dtype=D64)
    with torch.no_grad():
        u = pol.command(x)
    torch.testing.assert_close(u[0], u[1], rtol=0, atol=0)
    m = torch.tensor([0.1, 0.3, -0.2], dtype=D64)
    s = torch.tensor([[0.04, 0.0, 0.01], [0.0, 0.3, 0.0], [0.01, 0.0, 0.02]], dtype=D64)  # roll independent
    with torch.no_grad():
        M, S, C = pol.moments(m, s)
        xs = _samples(m, s, 21)
        Mm, Sm, Cm = _mc(xs, pol.command(xs))
    _close(M, Mm, 1e-2)
    _close(S, Sm, 1e-2)
    _close(C, Cm, 5e-3)
    assert float(C[1].abs().max()) == 0.0  # Cov[roll, u]: roll is independent of what the policy sees
    data = pol.to_dict()
    assert data["inputs"] == list(inputs)
    again = BasePolicy.from_dict(data)
    assert again.inputs == inputs and np.array_equal(again.get_params(), pol.get_params())
    full = RBFPolicy.random(STATE, CMD, 3, seed=0)
    assert "inputs" not in full.to_dict() and BasePolicy.from_dict(full.to_dict()).inputs == STATE.names
    with pytest.raises(ConfigError, match="unknown"):
        RBFPolicy.random(STATE, CMD, 3, seed=0, inputs=("pitch",))
    with pytest.raises(ConfigError, match="at least one"):
        LinearPolicy(STATE, CMD, inputs=())
