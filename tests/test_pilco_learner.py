"""PILCOLearner: records, seeded reproducibility, save/resume, bad input; optimiser guards."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
from pendulum import PendulumRobot, SwingUpTask

from sim.errors import ConfigError, DataError
from sim.interface import Episode
from transfer.pilco import (
    LearnerConfig,
    LinearPolicy,
    PILCOLearner,
    RBFLinearPolicy,
    RBFPolicy,
    SaturatingLoss,
    optimise_policy,
)

TINY = LearnerConfig(horizon=6, n_bootstrap=1, n_basis=3, max_iterations=4, gp_options={"max_iter": 50})


def _learner(seed: int = 0, **kw) -> PILCOLearner:
    robot = PendulumRobot()
    return PILCOLearner(robot, SaturatingLoss.from_task(SwingUpTask(), robot.state_space),
                        config=kw.pop("config", TINY), seed=seed, **kw)


def _numbers(learner: PILCOLearner) -> list:
    return [
        (r.iteration, r.episode_loss, r.predicted_loss, r.n_data, r.policy_params, r.episode.states.tolist())
        for r in learner.records
    ]


def test_iterations_record_and_resume_reproduces(tmp_path) -> None:
    a = _learner(seed=3)
    a.bootstrap()
    r0 = a.run_initial_policy()
    a.iterate()
    a.iterate()
    assert [r.iteration for r in a.records] == [0, 1, 2]
    assert r0.predicted_loss is None and r0.n_data == 0
    assert [r.n_data for r in a.records[1:]] == [12, 18]  # bootstrap + iteration-0 episodes, then + 1
    assert len(a.experience) == 4 and a.experience[-1] is a.records[-1].episode
    for r in a.records:
        assert math.isfinite(r.episode_loss) and 0 <= r.episode_loss <= TINY.horizon
        assert r.episode_loss == pytest.approx(a.loss.episode_cost(r.episode.states))
        assert np.all(np.isfinite(r.policy_params))
    assert all(r.predicted_loss is not None and 0 <= r.predicted_loss <= TINY.horizon for r in a.records[1:])

    b = _learner(seed=3)
    b.bootstrap()
    b.run_initial_policy()
    b.iterate()
    path = b.save(tmp_path / "run.json")
    c = PILCOLearner.load(path, PendulumRobot())
    assert _numbers(c) == _numbers(b)
    c.iterate()
    assert _numbers(c) == _numbers(a)
    assert np.array_equal(c.policy.get_params(), a.policy.get_params())

    # the learner's own model and policy: the predicted state covariances stay symmetric PSD
    pred = c.predict()
    assert torch.equal(pred.covs, pred.covs.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(pred.covs)
    assert float(eig.min()) > -1e-10 * float(eig.max())

    other = _learner(seed=4)
    other.bootstrap()
    assert not np.array_equal(other.experience[0].commands, a.experience[0].commands)


def test_initial_state_estimated_when_robot_has_none() -> None:
    class NoDist(PendulumRobot):
        def initial_state_distribution(self):  # type: ignore[override]
            return None

    robot = NoDist()
    learner = PILCOLearner(robot, SaturatingLoss.from_task(SwingUpTask(), robot.state_space), config=TINY)
    with pytest.raises(ConfigError, match="bootstrap"):
        learner.initial_state_distribution()
    learner.bootstrap(3)
    mean, cov = learner.initial_state_distribution()
    x0 = np.stack([ep.states[0] for ep in learner.experience])
    assert np.allclose(mean, x0.mean(0))
    assert np.all(np.linalg.eigvalsh(cov) >= TINY.init_var_floor * (1 - 1e-9))


def test_bad_experience_and_mismatched_inputs() -> None:
    rng = np.random.default_rng(0)
    good = Episode(rng.normal(size=(5, 2)), rng.normal(size=(4, 1)))
    bad = Episode(rng.normal(size=(5, 2)), rng.normal(size=(4, 1)))
    bad.states[3, 1] = np.nan
    with pytest.raises(DataError, match=r"episode 1, step 3"):
        _learner(initial_experience=[good, bad])
    wide = Episode(rng.normal(size=(5, 3)), rng.normal(size=(4, 1)))
    with pytest.raises(DataError, match=r"\(5, 3\).*\(T\+1, 2\)"):
        _learner(initial_experience=[wide])
    robot = PendulumRobot()
    other = SaturatingLoss(
        type(robot.state_space)(("a", "b", "c"), ("m", "m", "m")), [0, 0, 0], [1, 1, 1], 1.0)
    with pytest.raises(ConfigError, match="3-entry state"):
        PILCOLearner(robot, other)
    from sim.interface import CommandSpace, StateSpace

    s3 = StateSpace(("a", "b", "c"), ("m", "m", "m"))
    pol = LinearPolicy(s3, CommandSpace(("u",), np.array([-1.0]), np.array([1.0])))
    with pytest.raises(ConfigError, match="3 states"):
        _learner(initial_policy=pol)
    with pytest.raises(ConfigError, match="bootstrap"):
        _learner().iterate()
    with pytest.raises(ValueError, match="seed"):
        LearnerConfig(gp_options={"seed": 1})
    with pytest.raises(ValueError, match="extra"):
        LearnerConfig(horizn=5)  # type: ignore[call-arg]


def test_prior_mean_is_passed_to_the_model() -> None:
    """A GP fitted elsewhere (e.g. on simulator data) becomes the dynamics model's prior mean."""
    from dynamics_models import GPDynamicsModel

    source = _learner(seed=1)
    source.bootstrap(2)
    prior = GPDynamicsModel(source.robot.state_space, 1, max_iter=50).fit(source.experience)
    learner = _learner(seed=2, prior_mean=prior)
    learner.bootstrap()
    rec = learner.iterate()
    assert learner.model.prior_mean is prior and rec.predicted_loss is not None


def test_process_noise_on_named_entries() -> None:
    """``process_noise`` names the state entries whose GP noise is process noise; the others get none."""
    learner = _learner(config=TINY.model_copy(update={"process_noise": ("angular_velocity",)}))
    learner.bootstrap()
    learner.fit_model()
    sn2 = learner.model.hyperparameters()["noise_var"]
    policy_noise, process = learner._noises()
    torch.testing.assert_close(policy_noise, 0.5 * sn2)
    torch.testing.assert_close(process, torch.stack([sn2[0], torch.zeros((), dtype=sn2.dtype)]))
    # the named entry's predicted spread grows by the added variance, step after step
    narrow = _learner(config=TINY)
    narrow.experience, narrow.model = learner.experience, learner.model
    wide, base = learner.predict(), narrow.predict()
    assert bool((wide.covs[2:, 0, 0] > base.covs[2:, 0, 0] + 0.5 * float(sn2[0])).all())
    every = _learner(config=TINY.model_copy(update={"process_noise": True}))
    every.model = learner.model
    torch.testing.assert_close(every._noises()[1], sn2)
    with pytest.raises(ConfigError, match=r"process_noise names \['speed'\].*angular_velocity, angle"):
        _learner(config=TINY.model_copy(update={"process_noise": ("speed",)}))


def test_disturbance_std_adds_its_variance_to_the_named_entries() -> None:
    """disturbance_std adds std**2 to the process noise of the named entries (on top of process_noise)."""
    config = TINY.model_copy(update={"process_noise": ("angular_velocity",),
                                     "disturbance_std": {"angle": 0.05}})
    learner = _learner(config=config)
    learner.bootstrap()
    learner.fit_model()
    sn2 = learner.model.hyperparameters()["noise_var"]
    torch.testing.assert_close(learner._noises()[1], torch.stack([sn2[0], torch.tensor(0.05**2).to(sn2)]))
    alone = _learner(config=TINY.model_copy(update={"disturbance_std": {"angle": 0.05}}))
    alone.experience, alone.model = learner.experience, learner.model
    torch.testing.assert_close(alone._noises()[1], torch.tensor([0.0, 0.05**2]).to(sn2))
    plain = _learner(config=TINY)
    plain.experience, plain.model = learner.experience, learner.model
    a, b = plain.predict(), alone.predict()
    # the angle's predicted variance grows by at least the added variance per step, beyond the first
    assert bool((b.covs[1:, 1, 1] >= a.covs[1:, 1, 1] + 0.99 * 0.05**2).all())
    assert float(b.covs[-1, 1, 1] - a.covs[-1, 1, 1]) > 2 * 0.05**2
    with pytest.raises(ConfigError, match=r"disturbance_std names \['speed'\].*angular_velocity, angle"):
        _learner(config=TINY.model_copy(update={"disturbance_std": {"speed": 0.1}}))
    with pytest.raises(ValueError, match="finite and >= 0"):
        LearnerConfig(disturbance_std={"angle": -1.0})


def test_held_out_process_noise_measures_each_new_episode_against_the_model_that_chose_it(tmp_path) -> None:
    """held_out_process_noise: each policy episode's one-step residuals under the model fitted before it
    (which did not see it) give the variance that model missed: process noise from then on, saved, resumed."""
    config = TINY.model_copy(update={"held_out_process_noise": True})
    learner = _learner(seed=2, config=config)
    learner.bootstrap()
    assert learner.held_out_excess() is None  # nothing compared yet: no extra noise
    learner.iterate()
    model_1, episode_1 = learner.model, learner.records[-1].episode
    learner.iterate()
    model_2, episode_2 = learner.model, learner.records[-1].episode
    # by hand: mean over both episodes' steps of (residual^2 - predicted variance incl. noise), clipped at 0
    parts = []
    for model, ep in ((model_1, episode_1), (model_2, episode_2)):
        x, u = torch.as_tensor(ep.states[:-1]), torch.as_tensor(ep.commands)
        mean, var = model.predict(x, u, include_noise=True)
        parts.append((torch.as_tensor(ep.states[1:]) - x - mean) ** 2 - var)
    want = torch.cat(parts).mean(0).clamp_min(0.0)
    torch.testing.assert_close(learner.held_out_excess(), want)
    assert learner.held_out_excess().shape == (2,)
    # it is process noise on top of the configured one, in the predictions the search uses
    plain = _learner(config=TINY)
    plain.experience, plain.model = learner.experience, learner.model
    base = plain._noises()[1]
    torch.testing.assert_close(learner._noises()[1], want if base is None else base + want)
    assert float(want.max()) > 0  # this seed's GP under-predicts the velocity's one-step spread
    i = int(want.argmax())
    assert bool((learner.predict().covs[2:, i, i] > plain.predict().covs[2:, i, i]).all())
    # saved and resumed: the same excess, and the next iteration as without the interruption
    _assert_resumes_the_same(learner, tmp_path, PILCOLearner.held_out_excess)
    # off (the default): nothing is recorded and the noises are pilcoV0.9's
    off = _one_default_iteration()
    assert off.held_out_excess() is None and off._held_out == []


def _assert_resumes_the_same(learner: PILCOLearner, tmp_path, measure: Callable) -> None:
    """Saved and loaded, ``learner`` gives the same ``measure(learner)`` and then the same next iteration."""
    again = PILCOLearner.load(learner.save(tmp_path / "run.json"), PendulumRobot())
    torch.testing.assert_close(measure(again), measure(learner))
    learner.iterate()
    again.iterate()
    assert _numbers(again) == _numbers(learner)


def _one_default_iteration() -> PILCOLearner:
    """The learner of those tests with the default config, after its bootstrap and one iteration."""
    off = _learner(seed=2, config=TINY)
    off.bootstrap()
    off.iterate()
    return off


def test_recalibrate_widens_the_predictions_by_the_z_scores_of_the_episodes_they_predicted(tmp_path) -> None:
    """recalibrate: each policy episode is scored against the search's prediction for it; the mean z^2 per
    entry (at least 1) scales every later predicted marginal's variance, in the search and the records;
    saved and resumed exactly."""
    config = TINY.model_copy(update={"recalibrate": True})
    learner = _learner(seed=2, config=config)
    learner.bootstrap()
    assert learner.marginal_scale() is None  # nothing predicted and run yet
    learner.iterate()
    first = learner.search_predictions[1]
    learner.iterate()
    second = learner.search_predictions[2]
    scale_1 = learner.marginal_scale()  # from iteration 1's episode only, when the second search ran
    # by hand: z^2 of each episode's states against the unrecalibrated prediction made for it
    parts = []
    for k, prediction in ((1, first), (2, second)):
        ep = learner.records[k - 1].episode
        var = torch.diagonal(prediction.covs, dim1=-2, dim2=-1)[1:]
        parts.append(((torch.as_tensor(ep.states[1:]) - prediction.means[1:]) ** 2 / var).numpy())
    z2_1 = parts[0].mean(0)
    # the second prediction was recalibrated by iteration 1's factors: undo them for its own z^2
    parts[1] = parts[1] * np.maximum(z2_1, 1.0)
    want = np.maximum(np.concatenate(parts).mean(0), 1.0)
    np.testing.assert_allclose(learner.marginal_scale().numpy(), want, rtol=1e-10)
    assert float(scale_1.max()) > 1.0  # this seed's model is over-confident on what its policy did
    # the recalibrated prediction is the model's rollout with each variance times the factor
    plain = _learner(config=TINY)
    plain.experience, plain.model, plain._policy = learner.experience, learner.model, learner.policy
    d = torch.diag(learner.marginal_scale().sqrt())
    torch.testing.assert_close(learner.predict().covs[1:], d @ plain.predict().covs[1:] @ d)
    # saved and resumed: the same factors, and the next iteration as without the interruption
    _assert_resumes_the_same(learner, tmp_path, PILCOLearner.marginal_scale)
    # off (the default): nothing is recorded, the predictions are the model's
    off = _one_default_iteration()
    assert off.marginal_scale() is None and off._recal == []


def test_restarts_follow_the_given_policy_family() -> None:
    """Restarts draw random policies shaped like the current one (here 2 basis functions, config says 3)."""
    robot = PendulumRobot()
    given = RBFPolicy.random(robot.state_space, robot.command_space, 2, seed=0)
    config = TINY.model_copy(update={"restarts": 1, "max_iterations": 2, "plateau_restarts": 0})
    learner = _learner(config=config, initial_policy=given)
    learner.bootstrap()
    rec = learner.iterate()
    assert learner.policy is given and len(rec.policy_params) == len(given.get_params())
    assert len(learner.last_optimisation.start_objectives) == 2


def test_rbf_linear_policy_family_and_resume(tmp_path) -> None:
    """``policy="rbf_linear"``: the random policy is an RBF network plus a zero linear part, restarts draw the
    same family, and a save resumes with it (the gradients of the linear part: test_pilco_propagate)."""
    config = TINY.model_copy(update={"policy": "rbf_linear", "restarts": 1, "plateau_restarts": 0})
    learner = _learner(config=config)
    learner.bootstrap()
    assert isinstance(learner.policy, RBFLinearPolicy) and not learner.policy.weight.detach().any()
    assert isinstance(learner._random_policy(like=learner.policy), RBFLinearPolicy)
    learner.iterate()
    assert len(learner.last_optimisation.start_objectives) == 2
    again = PILCOLearner.load(learner.save(tmp_path / "run.json"), PendulumRobot())
    assert isinstance(again.policy, RBFLinearPolicy)
    assert np.array_equal(again.policy.get_params(), learner.policy.get_params())


def test_plateau_restarts_only_while_the_prediction_is_saturated() -> None:
    """Fresh starts follow while the best predicted J is at or above plateau_level * T, and not otherwise."""
    always = TINY.model_copy(update={"plateau_level": 1e-6, "plateau_restarts": 2})
    learner = _learner(config=always)
    learner.bootstrap()
    rec = learner.iterate()
    starts = learner.last_optimisation.start_objectives
    assert len(starts) == 3 and rec.optimiser["start_objectives"] == starts
    assert rec.predicted_loss == min(starts)
    never = TINY.model_copy(update={"plateau_level": 1.0, "plateau_restarts": 2})
    learner = _learner(config=never)
    learner.bootstrap()
    learner.iterate()
    assert len(learner.last_optimisation.start_objectives) == 1
    with pytest.raises(ValueError, match="plateau_level"):
        LearnerConfig(plateau_level=1.5)


def test_screen_starts_start_the_search_from_the_best_predicted_policy() -> None:
    """screen_starts: the search starts from the lowest predicted J among the current policy and that many
    fresh random ones (drawn from the policy stream); the current one stays when nothing beats it."""
    import copy

    config = TINY.model_copy(update={"screen_starts": 6, "plateau_restarts": 0})
    learner = _learner(seed=1, config=config)
    learner.bootstrap()
    learner.fit_model()
    policy = learner.policy
    current = float(learner.predict(policy).objective)
    stream = copy.deepcopy(learner._rng["policy"].bit_generator.state)
    candidates = [learner._random_policy(like=policy) for _ in range(6)]
    values = [float(learner.predict(c).objective) for c in candidates]
    learner._rng["policy"].bit_generator.state = stream  # the same draws again, inside the screen
    start = policy.get_params()

    def objective():
        return learner.predict(policy).objective

    learner._screen_starts(policy, objective)
    best = int(np.argmin(values))
    if values[best] < current:
        assert np.array_equal(policy.get_params(), candidates[best].get_params())
    else:
        assert np.array_equal(policy.get_params(), start)
    assert float(learner.predict(policy).objective) == pytest.approx(min(current, *values), rel=1e-12)
    # the current policy is kept when it is the best: a screen of candidates all worse than it
    learner._rng["policy"].bit_generator.state = stream
    policy.set_params(candidates[best].get_params())
    learner._screen_starts(policy, objective)
    assert np.array_equal(policy.get_params(), candidates[best].get_params())
    # iterate() screens before each search when screen_starts > 0, and not otherwise
    calls = []
    for lr in (learner, _learner(seed=1)):
        screen, n = lr._screen_starts, lr.config.screen_starts
        lr._screen_starts = lambda p, o, screen=screen, n=n: (calls.append(n), screen(p, o))
        if not lr.experience:
            lr.bootstrap()
        lr.iterate()
    assert calls == [6]
    with pytest.raises(ValueError, match="screen_starts"):
        LearnerConfig(screen_starts=-1)


def test_policy_ignored_states_reach_the_random_policy_and_its_restarts(tmp_path) -> None:
    config = TINY.model_copy(update={"policy_ignored_states": ("angle",), "restarts": 1,
                                     "plateau_restarts": 0})
    learner = _learner(config=config)
    assert learner.policy.inputs == ("angular_velocity",)
    assert learner._random_policy(like=learner.policy).inputs == ("angular_velocity",)
    learner.bootstrap()
    learner.iterate()
    again = PILCOLearner.load(learner.save(tmp_path / "run.json"), PendulumRobot())
    assert again.policy.inputs == ("angular_velocity",)
    with pytest.raises(ConfigError, match="not state entries"):
        _learner(config=TINY.model_copy(update={"policy_ignored_states": ("roll",)}))
    with pytest.raises(ConfigError, match="at least one"):
        _learner(config=TINY.model_copy(update={"policy_ignored_states": ("angle", "angular_velocity")}))


def test_policy_bias_scale_draws_random_offsets_for_the_linear_part() -> None:
    plain = _learner(config=TINY.model_copy(update={"policy": "rbf_linear"}))
    assert not plain.policy.bias.detach().any()
    config = TINY.model_copy(update={"policy": "rbf_linear", "policy_bias_scale": 1.5})
    learner = _learner(config=config)
    bias = learner.policy.bias.detach()
    assert bias.abs().max() <= 1.5 and bias.abs().min() > 0
    again = learner._random_policy(like=learner.policy)
    assert isinstance(again, RBFLinearPolicy) and not torch.equal(again.bias.detach(), bias)
    linear = _learner(config=TINY.model_copy(update={"policy": "linear", "policy_bias_scale": 0.2}))
    assert linear.policy.bias.detach().abs().max() <= 0.2
    rbf = _learner(config=TINY.model_copy(update={"policy_bias_scale": 1.5}))  # no linear part: unchanged
    assert isinstance(rbf.policy, RBFPolicy) and not hasattr(rbf.policy, "bias")
    with pytest.raises(ValueError, match="policy_bias_scale"):
        LearnerConfig(policy_bias_scale=-1.0)


def test_search_start_std_widens_only_the_predictions_start() -> None:
    """search_start_std adds std**2 to the start covariance the search propagates; the robot is untouched."""
    plain = _learner(seed=2)
    plain.bootstrap()
    plain.fit_model()
    wide = _learner(seed=2, config=TINY.model_copy(update={"search_start_std": 0.3}))
    wide.bootstrap()
    wide.fit_model()
    assert np.array_equal(wide.experience[0].states, plain.experience[0].states)
    a, b = plain.predict(), wide.predict()
    torch.testing.assert_close(b.covs[0] - a.covs[0], 0.09 * torch.eye(a.covs.shape[-1], dtype=a.covs.dtype))
    torch.testing.assert_close(b.means[0], a.means[0])
    assert float(b.covs[-1].trace()) > float(a.covs[-1].trace())


def test_run_initial_policy_only_first() -> None:
    learner = _learner(initial_policy=LinearPolicy.random(PendulumRobot().state_space,
                                                          PendulumRobot().command_space, seed=0))
    learner.run_initial_policy()
    learner.iterate()
    with pytest.raises(ConfigError, match="iteration 0"):
        learner.run_initial_policy()


# --------------------------------------------------------------------------------------------------
def _toy_policy() -> LinearPolicy:
    robot = PendulumRobot()
    return LinearPolicy(robot.state_space, robot.command_space)


def _saturating_toy() -> tuple[LinearPolicy, Callable[[], torch.Tensor], torch.Tensor]:
    """A toy policy and a saturating objective of its parameters: 1 - exp(-|theta - t|^2 / (2 0.3^2)) with
    t (returned) evenly spaced in [-1, 1]: a narrow basin on a flat plateau at 1."""
    policy = _toy_policy()
    target = torch.linspace(-1, 1, len(policy.get_params()), dtype=torch.float64)

    def objective() -> torch.Tensor:
        theta = torch.cat([p.reshape(-1) for p in policy.parameters()])
        return 1.0 - torch.exp(-0.5 * ((theta - target) ** 2).sum() / 0.3**2)

    return policy, objective, target


def test_optimiser_never_returns_nan_params() -> None:
    """The objective is NaN beyond 2, its unconstrained minimum at 3: the best finite point is kept."""
    policy = _toy_policy()

    def objective() -> torch.Tensor:
        theta = torch.cat([p.reshape(-1) for p in policy.parameters()])
        value = ((theta - 3.0) ** 2).sum()
        return value if bool((theta <= 2.0).all()) else value * float("nan")

    res = optimise_policy(policy, objective, max_iterations=30)
    params = policy.get_params()
    assert np.all(np.isfinite(params)) and np.all(params <= 2.0)
    assert res.objective == pytest.approx(float(((params - 3.0) ** 2).sum()))
    # bad trial points make the line search back off rather than end the search: it reaches the edge
    assert res.n_bad_trials > 0 and res.objective < 4.0 * 1.01


def test_optimiser_restarts_keep_best_and_clock_stops() -> None:
    policy = _toy_policy()
    target = torch.linspace(-1, 1, len(policy.get_params()), dtype=torch.float64)

    def objective() -> torch.Tensor:
        theta = torch.cat([p.reshape(-1) for p in policy.parameters()])
        return ((theta - target) ** 2).sum() + 1.0

    starts = []

    def restart(k: int) -> np.ndarray:
        starts.append(k)
        return np.full(len(target), 10.0 * k)

    res = optimise_policy(policy, objective, max_iterations=1, restarts=2, restart_params=restart)
    assert starts == [1, 2] and len(res.start_objectives) == 3 and res.best_start == 0
    assert res.objective == min(res.start_objectives)
    res = optimise_policy(policy, objective, max_iterations=50, restarts=3, restart_params=restart,
                          max_seconds=0.0)
    assert res.stopped_by_clock and np.all(np.isfinite(policy.get_params()))


def test_the_search_budget_in_evaluations_and_the_clock_warning(caplog) -> None:
    """pilco's opt.length < 0 counts function evaluations: max_evaluations caps them per start; a clock that
    ends a search says that the result now depends on the machine."""
    policy = _toy_policy()
    target = torch.linspace(-1, 1, len(policy.get_params()), dtype=torch.float64)

    def objective() -> torch.Tensor:
        theta = torch.cat([p.reshape(-1) for p in policy.parameters()])
        return ((theta - target) ** 4).sum() + 1.0  # not quadratic: L-BFGS needs many evaluations

    for cap in (3, 7):
        policy.set_params(np.full(len(target), 3.0))
        res = optimise_policy(policy, objective, max_iterations=100, max_evaluations=cap)
        assert res.n_evaluations <= cap and not res.stopped_by_clock
    policy.set_params(np.full(len(target), 3.0))
    free = optimise_policy(policy, objective, max_iterations=100)
    assert free.n_evaluations > 7
    with caplog.at_level("WARNING"):
        optimise_policy(policy, objective, max_iterations=100, max_seconds=0.0)
    assert "depends on this machine's speed and load" in caplog.text


def test_optimiser_leaves_a_flat_plateau_by_fresh_starts() -> None:
    """A saturating objective whose start lies on its flat plateau: L-BFGS stops at once there, and only the
    plateau starts reach the basin; they stop at the first start below the plateau level."""
    policy, objective, target = _saturating_toy()
    n = len(policy.get_params())

    far = np.full(n, 40.0)
    starts = []

    def restart(k: int) -> np.ndarray:
        starts.append(k)
        return far if k < 3 else target.numpy() + 0.2

    policy.set_params(far)
    stuck = optimise_policy(policy, objective, max_iterations=50)
    assert stuck.objective == pytest.approx(1.0) and stuck.n_evaluations <= 2
    policy.set_params(far)
    res = optimise_policy(policy, objective, max_iterations=50, restart_params=restart, plateau=0.9,
                          plateau_restarts=5)
    assert starts == [1, 2, 3] and res.best_start == 3 and len(res.start_objectives) == 4
    assert res.objective < 1e-8
    np.testing.assert_allclose(policy.get_params(), target.numpy(), atol=1e-3)
    with pytest.raises(ValueError, match="restart_params"):
        optimise_policy(policy, objective, plateau_restarts=1)


def test_policy_roundtrip_and_protocol() -> None:
    robot = PendulumRobot()
    pol = RBFPolicy.random(robot.state_space, robot.command_space, 4, seed=1)
    again = RBFPolicy.from_dict(pol.to_dict())
    assert isinstance(again, RBFPolicy) and np.array_equal(again.get_params(), pol.get_params())
    x = np.array([0.3, 2.0])
    u = pol(x, 0)
    assert u.shape == (1,) and u.dtype == np.float64 and np.array_equal(u, again(x, 5))
    assert robot.command_space.low[0] <= u[0] <= robot.command_space.high[0]
    with pytest.raises(ConfigError, match="shape"):
        pol(np.zeros(3), 0)
    with pytest.raises(ConfigError, match="parameters"):
        pol.set_params(np.zeros(3))
    with pytest.raises(ConfigError, match="finite"):
        pol.set_params(np.full(len(pol.get_params()), np.nan))
    lin = LinearPolicy.random(robot.state_space, robot.command_space, seed=2)
    assert np.array_equal(LinearPolicy.from_dict(lin.to_dict()).get_params(), lin.get_params())


def test_bootstrap_hold_keeps_each_random_command_for_that_many_periods() -> None:
    white = _learner(seed=5)
    held = _learner(seed=5, config=TINY.model_copy(update={"bootstrap_hold": 2}))
    (w,), (h,) = white.bootstrap(), held.bootstrap()
    assert np.all(h.commands[0::2] == h.commands[1::2])  # 6 periods: pairs of equal commands
    assert not np.all(w.commands[0::2] == w.commands[1::2])
    np.testing.assert_array_equal(h.commands[0::2], w.commands[:3])  # same stream, one draw per hold


def test_binary_bootstrap_commands_sit_at_the_command_bounds() -> None:
    binary = _learner(seed=5, config=TINY.model_copy(update={"bootstrap_commands": "binary"}))
    (ep,) = binary.bootstrap()
    space = binary.robot.command_space
    assert np.all((ep.commands == space.low) | (ep.commands == space.high))
    (uniform,) = _learner(seed=5).bootstrap()
    assert not np.any((uniform.commands == space.low) | (uniform.commands == space.high))


def test_a_list_of_bootstrap_draws_cycles_over_the_episodes() -> None:
    from transfer.pilco import LearnerConfig

    mixed = _learner(seed=5, config=TINY.model_copy(update={"bootstrap_commands": ("uniform", "binary")}))
    episodes = mixed.bootstrap(3)
    space = mixed.robot.command_space
    at_bound = [np.mean((e.commands == space.low) | (e.commands == space.high)) for e in episodes]
    assert at_bound[1] == 1.0 and at_bound[0] == 0.0 and at_bound[2] == 0.0  # uniform, binary, uniform
    assert [mixed.config.bootstrap_draw(i) for i in range(3)] == ["uniform", "binary", "uniform"]
    with pytest.raises(ValueError, match="at least 1 item"):
        LearnerConfig(bootstrap_commands=())
    with pytest.raises(ValueError, match="'uniform', 'binary' or 'grouped_binary'"):
        LearnerConfig(bootstrap_commands=("uniform", "gaussian"))


def test_exploration_changes_the_search_but_records_the_expected_loss() -> None:
    explored = _learner(seed=4, config=TINY.model_copy(update={"exploration": -1.0}))
    explored.bootstrap()
    rec = explored.iterate()
    prediction = explored.search_predictions[rec.iteration]
    assert rec.predicted_loss == pytest.approx(float(prediction.losses.sum()), rel=0, abs=1e-12)
    assert rec.predicted_loss > explored.last_optimisation.objective  # the objective held the bonus
    plain = _learner(seed=4)
    plain.bootstrap()
    assert plain.iterate().policy_params != rec.policy_params


def test_explore_above_explores_until_an_episode_comes_near_the_target() -> None:
    def run(explore_above: float | None) -> PILCOLearner:
        config = TINY.model_copy(update={"exploration": -1.0, "explore_above": explore_above})
        learner = _learner(seed=4, config=config)
        learner.bootstrap()
        assert learner.search_exploration() == -1.0  # the first search always explores
        learner.iterate()
        learner.iterate()
        return learner

    always, never_near, at_once = run(None), run(1e-9), run(1e6)
    assert _numbers(never_near) == _numbers(always)  # no episode that close: it explores throughout
    assert [r.optimiser["explored"] for r in never_near.records] == [True, True]
    assert "explored" not in always.records[0].optimiser
    assert at_once.records[0].policy_params == always.records[0].policy_params  # the first search explored
    second = at_once.records[1]
    assert second.optimiser["explored"] is False and second.policy_params != always.records[1].policy_params
    # without the bonus the search's objective is the expected J the record keeps
    assert at_once.last_optimisation.objective == pytest.approx(second.predicted_loss, rel=1e-9)
    reference = at_once.reference_loss()
    assert at_once.search_exploration() == (0.0 if second.episode_loss <= 1e6 * reference else -1.0)


def test_policy_centres_from_experience_put_restart_centres_on_visited_states() -> None:
    learner = _learner(seed=6, config=TINY.model_copy(update={"policy_centres": "experience", "n_basis": 4}))
    learner.bootstrap()
    visited = torch.as_tensor(np.concatenate([ep.states for ep in learner.experience]))
    feats = learner.policy.features.point(visited)  # the policy's features of every visited state
    restart = learner._random_policy(like=learner.policy)
    centres = restart.centres.detach()
    gaps = torch.cdist(centres, feats).min(dim=1).values
    assert float(gaps.max()) < 1e-12  # each centre is the features of a state the robot visited
    first = _learner(seed=6, config=TINY.model_copy(update={"n_basis": 4}))
    first.bootstrap()
    far = torch.cdist(first._random_policy(like=first.policy).centres.detach(), feats).min(dim=1).values
    assert float(far.min()) > 1e-6  # the default draws around the start


def test_refined_loss_is_searched_only_while_the_last_episode_is_near_the_target(tmp_path) -> None:
    robot = PendulumRobot()
    space = robot.state_space
    loss = SaturatingLoss.from_task(SwingUpTask(), space)
    weights = loss.weights.copy()
    weights[space.index("angular_velocity")] = 1.0  # the refined loss also asks the swing to stop there
    refined = SaturatingLoss(space, loss.target, weights, 0.5)
    with pytest.raises(ConfigError, match="go together"):
        PILCOLearner(robot, loss, config=TINY, refined_loss=refined)
    with pytest.raises(ConfigError, match="go together"):
        PILCOLearner(robot, loss, config=TINY.model_copy(update={"refine_below": 0.5}))

    def run(refine_below: float | None) -> PILCOLearner:
        config = TINY.model_copy(update={"refine_below": refine_below})
        learner = PILCOLearner(robot, loss, config=config, seed=5,
                               refined_loss=None if refine_below is None else refined)
        learner.bootstrap(2)
        reference = float(np.mean([loss.episode_cost(ep.states) for ep in learner.experience]))
        assert learner.reference_loss() == pytest.approx(reference, rel=1e-15)
        assert learner.search_loss() is loss  # no episode of its own yet
        learner.iterate()
        learner.iterate()
        assert learner.reference_loss() == pytest.approx(reference, rel=1e-15)  # its own episodes stay out
        return learner

    plain, never, always = run(None), run(1e-9), run(1e6)
    assert _numbers(never) == _numbers(plain)  # no episode is that close: the plain run exactly
    assert never.records[-1].optimiser["refined"] is False
    assert always.records[0].policy_params == plain.records[0].policy_params  # the first search: the loss
    rec = always.records[-1]
    assert rec.optimiser["refined"] is True and rec.policy_params != plain.records[-1].policy_params
    # the record is in the loss (the search's J was in the refined one, which also weighs the velocity)
    assert rec.predicted_loss == pytest.approx(float(always.search_predictions[2].losses.sum()), abs=1e-12)
    assert rec.episode_loss == pytest.approx(loss.episode_cost(rec.episode.states), abs=1e-12)
    assert always.last_optimisation.objective != pytest.approx(rec.predicted_loss, abs=1e-9)

    loaded = PILCOLearner.load(always.save(tmp_path / "run.json"), PendulumRobot())
    assert loaded.refined_loss.to_dict() == refined.to_dict()
    assert _numbers(loaded) == _numbers(always) and loaded.search_loss() is loaded.refined_loss


def test_refined_searches_skip_the_restarts_when_told() -> None:
    robot = PendulumRobot()
    loss = SaturatingLoss.from_task(SwingUpTask(), robot.state_space)
    refined = SaturatingLoss(robot.state_space, loss.target, loss.weights * 2.0, 0.5)

    def run(refined_restarts: bool) -> PILCOLearner:
        config = TINY.model_copy(update={"refine_below": 1e6, "restarts": 2, "plateau_restarts": 1,
                                         "refined_restarts": refined_restarts})
        learner = PILCOLearner(robot, loss, config=config, seed=3, refined_loss=refined)
        learner.bootstrap(2)
        starts = []
        for _ in range(3):
            learner.iterate()
            starts.append(len(learner.last_optimisation.start_objectives))
        return learner, starts

    (every, every_starts), (single, single_starts) = run(True), run(False)
    assert [r.optimiser["refined"] for r in single.records] == [False, True, True]
    assert every_starts[0] == single_starts[0] >= 3  # the first search is of the task's loss: restarts run
    assert min(every_starts[1:]) >= 3 and single_starts[1:] == [1, 1]
    assert single.records[0].policy_params == every.records[0].policy_params
    assert [r.optimiser["best_start"] for r in single.records[1:]] == [0, 0]


def test_restarts_skipped_once_the_first_start_is_below_the_restart_level() -> None:
    policy, objective, target = _saturating_toy()

    drawn = []

    def restart(k: int) -> np.ndarray:
        drawn.append(k)
        return target.numpy() + 0.5

    for above, expected in ((0.5, []), (-np.inf, [1, 2])):
        drawn.clear()
        policy.set_params(target.numpy() + 0.05)  # the first start lands in the basin, below 0.5
        res = optimise_policy(policy, objective, max_iterations=20, restarts=2, restart_params=restart,
                              restart_above=above)
        assert drawn == expected and len(res.start_objectives) == 1 + len(expected)
        assert res.objective < 1e-8
    drawn.clear()
    policy.set_params(target.numpy() + 3.0)  # on the plateau: the first start stays above 0.5, so restart 1
    res = optimise_policy(policy, objective, max_iterations=20, restarts=2, restart_params=restart,
                          restart_above=0.5)
    assert drawn == [1] and res.best_start == 1  # ... which reaches the basin, so restart 2 is skipped

    skipping = TINY.model_copy(update={"restarts": 2, "restart_level": 1.0, "plateau_restarts": 0})  # J < T
    learner = _learner(config=skipping)
    learner.bootstrap()
    learner.iterate()
    assert len(learner.last_optimisation.start_objectives) == 1
    running = TINY.model_copy(update={"restarts": 2, "restart_level": 1e-9, "plateau_restarts": 0})
    learner = _learner(config=running)
    learner.bootstrap()
    learner.iterate()
    assert len(learner.last_optimisation.start_objectives) == 3
    with pytest.raises(ValueError, match="restart_level"):
        LearnerConfig(restart_level=1.5)
