"""Tests of ``GPDynamicsModel(linear_outputs=...)``: state entries whose difference is a known linear map of
the state and command (a PLC oscillator phase), predicted exactly instead of by the GP."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynamics_models import GPDynamicsModel
from sim.errors import ConfigError, DataError
from sim.interface import Episode, StateSpace
from transfer.pilco import RBFPolicy, SaturatingLoss, rollout

DT = torch.float64
PERIOD = 0.5
PHASED = StateSpace(("rate", "angle", "phase"), ("rad/s", "rad", "rad"), angle_indices=(1, 2))
"""A pendulum driven through a periodic torque whose oscillator phase is the third state entry; commands
``u = (torque amplitude, frequency)``."""
ADVANCE = [2, [0.0, 0.0, 0.0, 0.0, 2 * math.pi * PERIOD]]  # Delta phase = 2 pi T f


def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    w, th, psi = x
    dpsi = 2 * math.pi * PERIOD * u[1]
    dw = 0.6 * u[0] * math.sin(psi + 0.5 * dpsi) - 0.8 * math.sin(th) - 0.1 * w
    return np.array([dw, 0.1 * w + 0.05 * dw, dpsi])


def episodes(n_eps: int = 6, T: int = 15, seed: int = 0, noise: float = 0.01) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_eps):
        x = np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), 0.0])
        xs, us = [x], []
        for _ in range(T):
            u = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.2, 1.5)])
            x = x + step(x, u) + np.r_[rng.normal(0, noise, 2), 0.0]
            xs.append(x)
            us.append(u)
        out.append(Episode(np.array(xs), np.array(us), {"seed": seed}))
    return out


@pytest.fixture(scope="module")
def model() -> GPDynamicsModel:
    return GPDynamicsModel(PHASED, 2, seed=0, linear_outputs=[ADVANCE]).fit(episodes())


def gaussian() -> tuple[torch.Tensor, torch.Tensor]:
    mean = torch.tensor([0.2, -0.3, 1.1, 0.4, 0.9], dtype=DT)
    A = torch.tensor([[0.3, 0.0, 0.0, 0.0, 0.0], [0.1, 0.25, 0.0, 0.0, 0.0], [0.0, 0.05, 0.2, 0.0, 0.0],
                      [0.0, 0.0, 0.05, 0.3, 0.0], [0.02, 0.0, 0.0, 0.1, 0.2]], dtype=DT)
    return mean, A @ A.T


def test_the_gp_models_only_the_other_entries(model):
    assert model.outputs == [0, 1]
    assert model.train_targets.shape == (90, 2) and model.hyperparameters()["noise_var"].shape == (2,)
    noise = model.noise_variances()
    assert noise.shape == (3,) and float(noise[2]) == 0.0 and bool((noise[:2] > 0).all())
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.5, (50, 3))
    u = rng.uniform(0.2, 1.5, (50, 2))
    mu, var = model.predict(x, u, include_noise=True)
    exact = torch.as_tensor(2 * math.pi * PERIOD * u[:, 1])
    torch.testing.assert_close(mu[:, 2], exact, rtol=1e-12, atol=1e-12)
    assert float(var[:, 2].abs().max()) == 0.0
    truth = np.array([step(xi, ui) for xi, ui in zip(x, u, strict=True)])
    rmse = np.sqrt(((mu.numpy()[:, :2] - truth[:, :2]) ** 2).mean(0))
    assert (rmse < 0.5 * np.sqrt((truth[:, :2] ** 2).mean(0))).all(), rmse  # it learned them


def assert_moments_match_monte_carlo(model: GPDynamicsModel, mean: torch.Tensor, cov: torch.Tensor) -> None:
    """``model.predict_moments(mean, cov)`` against Monte Carlo over ``(x, u)`` of the model's own point
    predictions (latent variance added on the diagonal): mean and covariance within 5 standard errors
    (exact moment matching), the cross-covariance within 0.02 (sin/cos chained through pilco's linear
    approximation), ``C = cov V``, a symmetric PSD covariance."""
    M, S, C, V = model.predict_moments(mean, cov, return_v=True)
    torch.testing.assert_close(C, cov @ V)
    torch.testing.assert_close(S, S.T, rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(S)[0]) > -1e-12
    g = torch.Generator().manual_seed(0)
    n = 200_000
    xu = mean + torch.randn(n, 5, generator=g, dtype=DT) @ torch.linalg.cholesky(cov).T
    mu, var = model.predict(xu[:, :3], xu[:, 3:])
    d = mu - mu.mean(0)
    prod = d[:, :, None] * d[:, None, :]
    cx = (xu - xu.mean(0))[:, :, None] * d[:, None, :]
    se = n**-0.5
    # sin/cos chained through pilco's linear approximation: the GP rows' cross-covariance is approximate
    # (as without linear outputs); mean and covariance are exact moment matching
    assert bool(((M - mu.mean(0)).abs() <= 5 * d.std(0) * se + 1e-9).all())
    target = prod.mean(0) + torch.diag(var.mean(0))
    assert bool(((S - target).abs() <= 5 * (prod.std(0) + torch.diag(var.std(0))) * se + 1e-9).all()), (
        S - target)
    assert float((C - cx.mean(0)).abs().max()) < 0.02


def test_moments_are_exact_for_the_linear_entries_and_match_monte_carlo(model):
    mean, cov = gaussian()
    M, S, C, V = model.predict_moments(mean, cov, return_v=True)
    a = torch.tensor(ADVANCE[1], dtype=DT)
    torch.testing.assert_close(M[2], a @ mean, rtol=1e-14, atol=0)
    torch.testing.assert_close(S[2, 2], a @ cov @ a, rtol=1e-14, atol=0)
    torch.testing.assert_close(C[:, 2], cov @ a, rtol=1e-14, atol=0)
    assert_moments_match_monte_carlo(model, mean, cov)


def test_same_as_an_unconstrained_model_on_the_other_entries():
    """The GP rows do not depend on whether the phase is modelled: a model of the same data without
    linear_outputs predicts the same moments for rate and angle."""
    eps = episodes()
    full = GPDynamicsModel(PHASED, 2, seed=0).fit(eps)
    part = GPDynamicsModel(PHASED, 2, seed=0, linear_outputs=[ADVANCE]).fit(eps)
    for key, value in part.hyperparameters().items():
        torch.testing.assert_close(value, full.hyperparameters()[key][:2], msg=key)
    mean, cov = gaussian()
    Mf, Sf, Cf = full.predict_moments(mean, cov)
    Mp, Sp, Cp = part.predict_moments(mean, cov)
    torch.testing.assert_close(Mp[:2], Mf[:2])
    torch.testing.assert_close(Sp[:2, :2], Sf[:2, :2])
    torch.testing.assert_close(Cp[:, :2], Cf[:, :2])


def assert_moment_gradients(model: GPDynamicsModel) -> None:
    """``model.predict_moments``'s gradients at :func:`gaussian` match finite differences."""
    mean, cov = gaussian()
    root = torch.linalg.cholesky(cov)

    def fn(m, r):
        return model.predict_moments(m, r @ r.T + 1e-3 * torch.eye(5, dtype=DT))

    args = (mean.clone().requires_grad_(True), root.clone().requires_grad_(True))
    # the exponentials and solves inside make the moments noisy at ~1e-12: differences over 1e-4
    assert torch.autograd.gradcheck(fn, args, eps=1e-4, atol=1e-6, rtol=1e-5)


def assert_round_trip(model: GPDynamicsModel) -> GPDynamicsModel:
    """``model`` saved and restored predicts the same moments, bit for bit; returns the restored one."""
    again = GPDynamicsModel.from_dict(model.to_dict())
    mean, cov = gaussian()
    for a, b in zip(model.predict_moments(mean, cov), again.predict_moments(mean, cov), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    return again


def test_gradients_match_finite_differences(model):
    assert_moment_gradients(model)


def test_rollout_gradient_matches_finite_differences(model):
    loss = SaturatingLoss(PHASED, target=[0.0, 0.5, 0.0], weights=[0.0, 1.0, 0.0], width=1.0)
    policy = RBFPolicy.random(PHASED, _commands(), 4, seed=0, init_state_std=[0.5, 0.5, 0.5])
    m0 = torch.tensor([0.0, 0.0, 0.0], dtype=DT)
    s0 = torch.diag(torch.tensor([0.01, 0.01, 0.0], dtype=DT))  # the phase starts exactly at 0
    sn2 = model.noise_variances()  # and the policy sees it without noise
    params = policy.get_params()

    def objective(flat):
        policy.set_params(flat)
        return rollout(policy, model, loss, m0, s0, 5, 0.5 * sn2, sn2).objective

    policy.zero_grad()
    objective(params).backward()
    grad = torch.cat([p.grad.reshape(-1) for p in policy.parameters()]).numpy()
    direction = np.random.default_rng(1).normal(size=params.shape)
    h = 1e-4
    with torch.no_grad():
        fd = float(objective(params + h * direction) - objective(params - h * direction)) / (2 * h)
    assert abs(grad @ direction - fd) <= 1e-5 * abs(fd) + 1e-7, (grad @ direction, fd)


def _commands():
    from sim.interface import CommandSpace

    return CommandSpace(("torque", "frequency"), np.array([-1.5, 0.2]), np.array([1.5, 1.5]))


def test_fit_names_the_episode_and_step_where_the_map_fails():
    eps = episodes(3)
    wrong = [2, [0.0, 0.0, 0.0, 0.0, 2 * math.pi * 0.4]]
    with pytest.raises(DataError, match=r"episode 0, step 0: phase changed by .* linear_outputs map gives"):
        GPDynamicsModel(PHASED, 2, linear_outputs=[wrong]).fit(eps)
    bad = [Episode(e.states.copy(), e.commands, e.metadata) for e in eps]
    bad[2].states[8:, 2] += 0.1  # one jump, at episode 2's step 7
    with pytest.raises(DataError, match=r"episode 2, step 7: phase"):
        GPDynamicsModel(PHASED, 2, linear_outputs=[ADVANCE]).fit(bad)


@pytest.mark.parametrize("spec, message", [
    ([[3, [0.0] * 5]], "distinct one of 0..2"),
    ([[2, [0.0] * 4]], "5 coefficients"),
    ([ADVANCE, ADVANCE], "distinct"),
    ([[2, [0.0, 0.0, 0.0, 0.0, float("nan")]]], "finite"),
    ([[0, [0.0] * 5], [1, [0.0] * 5], ADVANCE], "every state entry"),
    ([2], "each is"),
])
def test_invalid_linear_outputs_are_config_errors(spec, message):
    with pytest.raises(ConfigError, match=message):
        GPDynamicsModel(PHASED, 2, linear_outputs=spec)


def test_round_trip_and_warm_start(model):
    assert assert_round_trip(model).outputs == [0, 1]
    warm = GPDynamicsModel(PHASED, 2, seed=0, linear_outputs=[ADVANCE]).fit(episodes(7), init=model)
    assert warm.hyperparameters()["lengthscales"].shape == (2, model.gp_input_dim)
    with pytest.raises(ConfigError, match="lengthscales has shape"):
        GPDynamicsModel(PHASED, 2, seed=0).fit(episodes(7), init=model.warm_start_state())


def test_a_gp_prior_mean_needs_the_same_linear_outputs(model):
    with pytest.raises(ConfigError, match="other linear_outputs"):
        GPDynamicsModel(PHASED, 2, prior_mean=model)
    residual = GPDynamicsModel(PHASED, 2, prior_mean=model, linear_outputs=[ADVANCE]).fit(episodes(4, seed=9))
    mean, cov = gaussian()
    M, S, _ = residual.predict_moments(mean, cov)
    torch.testing.assert_close(M[2], torch.tensor(ADVANCE[1], dtype=DT) @ mean)
    x, u = mean[None, :3], mean[None, 3:]
    torch.testing.assert_close(residual.predict(x, u)[0][0, 2], M[2])


def test_the_swimmer_phases_advance_exactly_as_the_map_says():
    """``sim.plc.plc_phase_advances`` holds on the MuJoCo swimmer's own episodes (the fit checks it)."""
    from sim.interface import random_policy, run_episode
    from sim.plc import plc_command_phases, plc_phase_advances
    from sim.robots import make_source_robot

    robot = make_source_robot()
    rng = np.random.default_rng(0)
    eps = [run_episode(robot, random_policy(robot.command_space, rng), 6, seed=k) for k in range(3)]
    linear = plc_phase_advances(robot.state_space, robot.command_space, robot.control_period)
    assert [robot.state_space.names[j] for j, _ in linear] == ["back_left_phase", "back_right_phase"]
    model = GPDynamicsModel(robot.state_space, robot.command_space.dim, linear_outputs=linear,
                            command_phases=plc_command_phases(robot.command_space, robot.control_period))
    model.fit(eps)
    assert len(model.outputs) == robot.state_space.dim - 2


class _PhasedRobot:
    """The module's phased pendulum (``step``) behind the robot interface, with a little noise on the
    rate and angle (not on the phase, which is the controller's own clock)."""

    name = "phased pendulum"
    state_space = PHASED
    control_period = PERIOD

    def __init__(self) -> None:
        self.command_space = _commands()
        self._rng = np.random.default_rng(0)
        self._x = np.zeros(3)

    def initial_state_distribution(self):
        return np.zeros(3), np.diag([0.01, 0.01, 0.0])

    def reset(self, seed=None):
        self._rng = np.random.default_rng(seed)
        self._x = np.r_[self._rng.normal(0.0, 0.1, 2), 0.0]
        return self._x.copy()

    def step(self, command):
        u = np.clip(command, self.command_space.low, self.command_space.high)
        self._x = self._x + step(self._x, u) + np.r_[self._rng.normal(0.0, 0.01, 2), 0.0]
        return self._x.copy()

    def sensors(self):
        return {}

    def metadata(self):
        return {"robot": self.name}

    def safe_command(self):
        return np.zeros(2)

    def close(self):
        pass


def test_a_learner_with_exact_phases_iterates_and_resumes(tmp_path):
    """The whole learner path: the phase starts exactly at 0 and its noise is 0 (policy input, process
    noise, held-out record), and a saved learner continues exactly as one that was not."""
    from transfer.pilco import LearnerConfig, PILCOLearner

    robot = _PhasedRobot()
    loss = SaturatingLoss(PHASED, target=[0.0, 1.0, 0.0], weights=[0.0, 1.0, 0.0], width=1.0)
    config = LearnerConfig(horizon=6, n_bootstrap=2, n_basis=3, max_iterations=4, process_noise=True,
                           held_out_process_noise=True,
                           gp_options={"max_iter": 50, "linear_outputs": [ADVANCE]})
    learner = PILCOLearner(robot, loss, config=config, seed=0)
    learner.bootstrap()
    learner.iterate()
    policy_noise, process = learner._noises()
    assert float(policy_noise[2]) == 0.0 and float(process[2]) < 1e-20  # held-out residual: round-off
    path = learner.save(tmp_path / "learner.json")
    twin = PILCOLearner.load(path, robot)
    a, b = learner.iterate(), twin.iterate()
    assert a.episode_loss == b.episode_loss and a.predicted_loss == b.predicted_loss
    assert learner.model.outputs == [0, 1]
    assert float(learner.held_out_excess()[2]) < 1e-20
