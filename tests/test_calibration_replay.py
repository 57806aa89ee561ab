"""Replaying logged episodes (sim.replay) and scoring them (sim.discrepancy)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim.discrepancy import default_noise, discrepancy, logged_array
from sim.hydro import HydroParams
from sim.interface import random_policy, run_episode
from sim.replay import NOISE_FREE, load_logged_episodes, replay
from sim.robots import make_target_robot
from sim.swimmer import SwimmerRobot
from transfer.calibration import collect_logs

WEIGHTS = dict.fromkeys(("rates", "angles", "depth", "encoders"), 1.0)


@pytest.fixture(scope="module")
def parametric_logs(tmp_path_factory: pytest.TempPathFactory) -> list:
    folder = tmp_path_factory.mktemp("parametric")
    collect_logs("parametric", 3, folder, length=8, seed=3)
    return load_logged_episodes([folder / "episodes.parquet"])


def test_set_observed_state_puts_the_measured_state_back_exactly() -> None:
    target = make_target_robot("mild")
    ep = run_episode(target, random_policy(target.command_space, np.random.default_rng(1)), 4, seed=2)
    sim = SwimmerRobot(HydroParams(), NOISE_FREE)
    for t in (0, 4):
        x = ep.states[t].copy()
        x[5] += 2 * np.pi  # an unwrapped yaw a turn further on stays unwrapped
        obs = sim.set_observed_state(x, hidden="rest" if t == 0 else "keep")
        assert obs == pytest.approx(x, abs=1e-9)
        assert sim.true_state() == pytest.approx(x[:7], abs=1e-9)
    with pytest.raises(ValueError, match=r"state has shape \(3,\); expected \(11,\)"):
        sim.set_observed_state(np.zeros(3))
    with pytest.raises(ValueError, match=r"state entries \['depth'\] are not finite"):
        sim.set_observed_state(np.r_[np.zeros(6), np.nan, np.zeros(4)])


def test_the_true_parameters_replay_a_log_to_its_noise_level(parametric_logs: list) -> None:
    truth = HydroParams().replace(**parametric_logs[0].truth)
    pred = replay([HydroParams(), truth], parametric_logs)
    d = discrepancy(
        pred,
        logged_array([e.states for e in parametric_logs]),
        n_flippers=2,
        weights=WEIGHTS,
        noise=default_noise(),
    )
    # at the truth every signal is within 2.5x its sensor noise (the attitude estimator's slow errors and the
    # yaw drift add to the white noise); the source's replay is several times further off
    assert np.all(d.per_signal[1] < 2.5), d.per_signal
    assert d.objective[0] > 4 * d.objective[1]
    assert np.sum(d.residuals**2, axis=1) == pytest.approx(d.objective)


def test_a_batched_replay_equals_one_setting_at_a_time(parametric_logs: list) -> None:
    a, b = HydroParams(), HydroParams().replace(thrust_gain=0.5, servo_gain=20.0)
    both = replay([a, b], parametric_logs[:2], shooting_horizon=3)
    assert np.array_equal(both[0], replay([a], parametric_logs[:2], shooting_horizon=3)[0])
    assert np.array_equal(both[1], replay([b], parametric_logs[:2], shooting_horizon=3)[0])


def test_multiple_shooting_restarts_from_the_log(parametric_logs: list) -> None:
    ep = parametric_logs[0]
    single = replay([HydroParams()], [ep])[0, 0]
    shots = replay([HydroParams()], [ep], shooting_horizon=2)[0, 0]
    assert np.array_equal(single[:3], shots[:3])  # the first segment is the same shot
    assert not np.array_equal(single[3:], shots[3:])
    # a replay that restarts every period from the log is a one-step prediction: no drift to accumulate
    every = replay([HydroParams()], [ep], shooting_horizon=1)[0, 0]
    err = lambda p: np.abs(p[1:, :7] - ep.states[1:, :7]).mean()  # noqa: E731
    assert err(every) < err(single)


def test_angles_are_compared_on_the_circle() -> None:
    logged = np.zeros((1, 3, 11))
    logged[0, :, 5] = [0.0, np.pi - 0.01, -np.pi + 0.01]
    pred = logged[None].copy()
    pred[0, 0, 1, 5] = -np.pi + 0.01  # 0.02 rad away across the wrap
    pred[0, 0, 2, 5] += 4 * np.pi  # two turns away: the same angle
    d = discrepancy(pred, logged, n_flippers=2, weights={"angles": 1.0}, noise=default_noise())
    expected = (0.02 / 0.01) ** 2 / 6  # one of six compared angles (2 steps x 3) is 2 sigma off
    assert d.objective[0] == pytest.approx(expected, rel=1e-6)


def test_a_diverged_replay_scores_inf() -> None:
    logged = np.zeros((1, 2, 11))
    pred = np.zeros((2, 1, 2, 11))
    pred[1, 0, 1, 0] = np.nan
    d = discrepancy(pred, logged, n_flippers=2, weights=WEIGHTS, noise=default_noise())
    assert d.objective[0] == 0.0 and d.objective[1] == np.inf


def test_replay_refuses_a_mismatched_swimmer(parametric_logs: list, tmp_path: Path) -> None:
    from sim.swimmer import SwimmerConfig

    with pytest.raises(ValueError, match=r"the swimmer has flippers \['back_right'\]"):
        replay([HydroParams()], parametric_logs, config=SwimmerConfig(active_flippers=("back_right",)))
    with pytest.raises(ValueError, match=r"shooting_horizon = 0"):
        replay([HydroParams()], parametric_logs, shooting_horizon=0)
