"""The fast GP hyperparameter fit: objective equals gpytorch's, fit quality vs botorch, warm starting."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_gp_model import FLAT, PEND, episodes, flat_step, pend_step

from dynamics_models import GPDynamicsModel
from dynamics_models.gp import _curbed_mll_class, curbed_exact_nlml
from sim.errors import ConfigError

DT = torch.float64


def test_objective_and_gradient_match_gpytorch_and_autograd():
    import gpytorch
    from botorch.models import SingleTaskGP
    from gpytorch.kernels import RBFKernel, ScaleKernel
    from gpytorch.likelihoods import GaussianLikelihood
    from gpytorch.means import ZeroMean

    g = torch.Generator().manual_seed(0)
    n, D, B = 30, 4, 3
    zs = torch.randn(n, D, generator=g, dtype=DT)
    y = torch.randn(B, n, generator=g, dtype=DT)
    # lengthscales and snr partly outside the penalty's box, so the penalty's gradient matters
    log_ell = torch.tensor([[0.1, -0.5, 5.0, 0.3], [1.0, 0.0, -0.2, -5.0], [0.0, 0.5, 0.5, 0.5]], dtype=DT)
    log_sf2 = torch.tensor([0.2, -0.3, 8.0], dtype=DT)
    log_sn2 = torch.tensor([-3.0, -6.0, -8.0], dtype=DT)
    loss, grad = curbed_exact_nlml(zs, y, log_ell, log_sf2, log_sn2)

    lik = GaussianLikelihood(batch_shape=torch.Size([B]))
    kern = ScaleKernel(RBFKernel(ard_num_dims=D, batch_shape=torch.Size([B])), batch_shape=torch.Size([B]))
    model = SingleTaskGP(zs, y.T, likelihood=lik, covar_module=kern,
                         mean_module=ZeroMean(batch_shape=torch.Size([B])), outcome_transform=None).to(DT)
    kern.base_kernel.lengthscale = log_ell.exp()[:, None, :]
    kern.outputscale = log_sf2.exp()
    lik.noise = log_sn2.exp()[:, None]
    mll = _curbed_mll_class()(lik, model, 100.0, 1000.0)
    model.train()
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
        ref = -mll(model(*model.train_inputs), model.train_targets)
    torch.testing.assert_close(loss, ref, rtol=1e-10, atol=1e-12)

    theta = torch.cat([log_ell, log_sf2[:, None], log_sn2[:, None]], -1).requires_grad_(True)
    auto = curbed_exact_nlml(zs, y, theta[:, :D], theta[:, D], theta[:, D + 1], grad=False)[0]
    auto.sum().backward()
    torch.testing.assert_close(grad, theta.grad, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("space, step", [(PEND, pend_step), (FLAT, flat_step)])
def test_direct_fit_is_at_least_as_good_as_botorch(space, step):
    eps = episodes(step, 4)
    direct = GPDynamicsModel(space, 1, seed=0).fit(eps)
    ref = GPDynamicsModel(space, 1, seed=0, fitter="botorch").fit(eps)
    loss = [float(s.split("loss/point ")[1].split()[0]) for s in (direct.fit_log[-1], ref.fit_log[-1])]
    assert loss[0] <= loss[1] + 1e-3 * abs(loss[1]) + 1e-4, loss
    hyp = direct.hyperparameters()
    assert bool((hyp["noise_var"] >= 1e-4 * direct.target_scale**2 * (1 - 1e-9)).all())


def test_warm_start_is_faster_reproducible_and_optional():
    eps = episodes(pend_step, 8)
    prev = GPDynamicsModel(PEND, 1, seed=1).fit(eps[:-1])
    cold = GPDynamicsModel(PEND, 1, seed=0).fit(eps)
    warm = GPDynamicsModel(PEND, 1, seed=0).fit(eps, init=prev)
    assert "hyperparameter attempt 1" in warm.fit_log[0]

    def evals(m):
        return int(m.fit_log[0].split("(")[1].split()[0])

    def loss(m):
        return float(m.fit_log[0].split("loss/point ")[1].split()[0])

    assert evals(warm) < evals(cold), (warm.fit_log, cold.fit_log)
    assert loss(warm) <= loss(cold) + 0.02 * abs(loss(cold)) + 1e-3, (warm.fit_log, cold.fit_log)
    # init as a hyperparameter dict (e.g. restored from JSON lists) gives identical numbers
    as_lists = {k: v.tolist() for k, v in prev.hyperparameters().items()}
    again = GPDynamicsModel(PEND, 1, seed=0).fit(eps, init=as_lists)
    for k, v in warm.hyperparameters().items():
        assert torch.equal(v, again.hyperparameters()[k]), k
    # warm_start=False ignores init: the cold fit
    off = GPDynamicsModel(PEND, 1, seed=0, warm_start=False).fit(eps, init=prev)
    for k, v in cold.hyperparameters().items():
        assert torch.equal(v, off.hyperparameters()[k]), k
    # options survive persistence
    assert GPDynamicsModel.from_dict(off.to_dict()).options["warm_start"] is False
    with pytest.raises(ConfigError, match="init lengthscales has shape"):
        GPDynamicsModel(PEND, 1).fit(eps, init={**as_lists, "lengthscales": [[1.0, 1.0]]})
    with pytest.raises(ConfigError, match="different state/command layout"):
        GPDynamicsModel(FLAT, 1).fit(episodes(flat_step, 2), init=prev)
    with pytest.raises(ConfigError, match="fitter"):
        GPDynamicsModel(PEND, 1, fitter="adam")


def test_learner_saves_the_warm_start(tmp_path):
    import json

    from pendulum import PendulumRobot, SwingUpTask

    from transfer.pilco import LearnerConfig, PILCOLearner, SaturatingLoss

    robot = PendulumRobot()
    cfg = LearnerConfig(horizon=6, n_bootstrap=2, n_basis=3, max_iterations=2, gp_options={"max_iter": 50})
    learner = PILCOLearner(robot, SaturatingLoss.from_task(SwingUpTask(), robot.state_space), config=cfg,
                           seed=2)
    learner.bootstrap()
    assert json.loads(json.dumps(learner.state_dict()))["model_hyperparameters"] is None
    learner.iterate()
    path = learner.save(tmp_path / "run.json")
    saved = json.loads(path.read_text())["model_hyperparameters"]
    for k, v in learner.model.hyperparameters().items():
        assert np.array_equal(np.array(saved[k]), v.numpy()), k
    resumed = PILCOLearner.load(path, PendulumRobot())
    learner.iterate()
    resumed.iterate()
    for k, v in learner.model.hyperparameters().items():
        assert torch.equal(v, resumed.model.hyperparameters()[k]), k


def test_direct_fit_does_not_depend_on_the_thread_count_and_restores_it():
    """The outputs are fitted side by side, each on one torch thread: the same hyperparameters from one
    thread or several, and the caller's thread setting is back afterwards."""
    eps = episodes(flat_step, 4)
    before = torch.get_num_threads()
    fits = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            fits.append(GPDynamicsModel(FLAT, 1, seed=0).fit(eps).hyperparameters())
            assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)
    for other in fits[1:]:
        for k, v in fits[0].items():
            assert torch.equal(v, other[k]), k


# ---------------------------------------------------------------------------------------------------------
# the FITC pseudo-input fit: analytic gradient, warm start from the previous fit's pseudo-inputs
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n, m, D, E, near", [(25, 7, 3, 2, False), (60, 20, 5, 3, True)])
def test_fitc_gradient_matches_autograd_and_finite_differences(n, m, D, E, near):
    from dynamics_models.gp import fitc_nlml, fitc_nlml_grad

    g = torch.Generator().manual_seed(n)
    X = torch.randn(n, D, generator=g, dtype=DT)
    Y = torch.randn(n, E, generator=g, dtype=DT) + X[:, :1]
    # near: pseudo-inputs on top of training inputs (K_nn - Q_nn close to 0 there)
    Z = X[:m] + (1e-4 if near else 0.3) * torch.randn(m, D, generator=g, dtype=DT)
    ell = 0.5 + 2 * torch.rand(E, D, generator=g, dtype=DT)
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=DT)
    sn2 = 0.01 + 0.05 * torch.rand(E, generator=g, dtype=DT)
    value, grad = fitc_nlml_grad(X, Y, Z, ell, sf2, sn2)
    torch.testing.assert_close(value, fitc_nlml(X, Y, Z, ell, sf2, sn2), rtol=1e-12, atol=1e-12)
    Zg = Z.clone().requires_grad_(True)
    fitc_nlml(X, Y, Zg, ell, sf2, sn2).sum().backward()
    torch.testing.assert_close(grad, Zg.grad, rtol=1e-7, atol=1e-8 * float(Zg.grad.abs().max()))
    h = 1e-6
    for i, d in [(0, 0), (m - 1, D - 1), (m // 2, 1)]:
        Zp, Zm = Z.clone(), Z.clone()
        Zp[i, d] += h
        Zm[i, d] -= h
        fd = (fitc_nlml(X, Y, Zp, ell, sf2, sn2).sum() - fitc_nlml(X, Y, Zm, ell, sf2, sn2).sum()) / (2 * h)
        assert abs(float(fd - grad[i, d])) <= 1e-5 * (1 + abs(float(fd))), (i, d, float(fd), grad[i, d])


def test_sparse_refit_continues_from_the_previous_pseudo_inputs():
    from dynamics_models.gp import fitc_nlml

    eps = episodes(pend_step, 6, T=15)  # 90 transitions, sparse past 40
    kw = {"max_exact_points": 40, "n_inducing": 12, "inducing_iter": 40, "inducing_iter_warm": 5,
          "max_iter": 200}
    prev = GPDynamicsModel(PEND, 1, seed=1, **kw).fit(eps[:-1])
    assert prev.sparse and "(40 iterations)" in prev.fit_log[-1]
    state = prev.warm_start_state()
    torch.testing.assert_close(state["inducing"], prev.inducing, rtol=0, atol=0)
    warm = GPDynamicsModel(PEND, 1, seed=0, **kw).fit(eps, init=prev)
    assert "(5 iterations)" in warm.fit_log[-1], warm.fit_log
    # the optimisation started at the previous pseudo-inputs: its logged start is their FITC NLML on this
    # fit's (standardised) data and hyperparameters
    z = warm.train_inputs
    mu, sd = z.mean(0), z.std(0)
    hyp, scale = warm.hyperparameters(), warm.target_scale
    start = float(fitc_nlml((z - mu) / sd, warm.train_targets / scale, (prev.inducing - mu) / sd,
                            hyp["lengthscales"] / sd, hyp["signal_var"] / scale**2,
                            hyp["noise_var"] / scale**2).sum())
    logged = float(warm.fit_log[-1].split("FITC NLML ")[1].split()[0])
    assert abs(logged - start) <= 1e-5 * abs(start), (logged, start)
    # the same from the saved state (JSON lists); a cold fit of the same data runs the full budget
    again = GPDynamicsModel(PEND, 1, seed=0, **kw).fit(eps, init={k: v.tolist() for k, v in state.items()})
    assert torch.equal(again.inducing, warm.inducing)
    cold = GPDynamicsModel(PEND, 1, seed=0, **kw).fit(eps, init=prev.hyperparameters())
    assert "(40 iterations)" in cold.fit_log[-1]
    other_m = GPDynamicsModel(PEND, 1, seed=0, **{**kw, "n_inducing": 10}).fit(eps, init=prev)
    assert "(40 iterations)" in other_m.fit_log[-1]  # 12 pseudo-inputs cannot start a fit of 10
    with pytest.raises(ConfigError, match="init inducing has shape"):
        GPDynamicsModel(PEND, 1, **kw).fit(eps, init={**state, "inducing": [[1.0, 2.0]]})
    assert GPDynamicsModel(PEND, 1, inducing_iter=30).options["inducing_iter_warm"] == 10  # a third
    with pytest.raises(ConfigError, match="inducing_iter_warm"):
        GPDynamicsModel(PEND, 1, inducing_iter_warm=0)
