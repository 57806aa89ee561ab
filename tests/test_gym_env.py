"""SwimmerEnv on a small double-integrator robot with the swimmer's state layout (no MuJoCo needed)."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim.errors import CommandError, ConfigError, SimulationDivergedError
from sim.gym_env import SwimmerEnv
from sim.interface import CommandSpace, Robot, StateSpace, run_episode
from sim.logs import episode_to_frame, frame_to_episode
from sim.tasks import START_DEPTH, get_task

NAMES = ("roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "yaw", "depth")


class DoubleIntegrator(Robot):
    """Roll and yaw double integrators driven by two torques; pitch stays 0, depth drifts with noise.

    State as the swimmer's: rates (rad/s), angles (rad), depth (m). Seeded noise on the initial state and
    on every step, so seeds matter.
    """

    state_space = StateSpace(NAMES, ("rad/s",) * 3 + ("rad",) * 3 + ("m",), angle_indices=(3, 4, 5))
    command_space = CommandSpace(("roll_torque", "yaw_torque"), np.array([-2.0, -0.5]), np.array([2.0, 1.5]))
    control_period = 0.5
    name = "double_integrator"

    def __init__(self, blow_up_at: int | None = None) -> None:
        self.blow_up_at = blow_up_at
        self.closed = 0

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.x = np.zeros(7)
        self.x[6] = START_DEPTH
        self.x += self.rng.normal(scale=0.05, size=7) * np.array([1, 0, 1, 1, 0, 1, 1])
        return self.x.copy()

    def step(self, command):
        dt = self.control_period
        u = np.array([command[0], 0.0, command[1]])
        self.x[0:3] += dt * u
        self.x[3:6] += dt * self.x[0:3]
        self.x[6] += self.rng.normal(scale=0.01)
        self.t += 1
        if self.t == self.blow_up_at:
            self.x[0] = np.nan
        return self.x.copy()

    def sensors(self):
        return {"encoder.roll": float(self.x[3]), "t": float(self.t)}

    def close(self):
        self.closed += 1


def reference_loss(task, x):
    """Independent saturating loss: angles embedded as (sin, cos), weight on both coordinates."""
    space = DoubleIntegrator.state_space
    z, w = task.loss_target(space), task.loss_weights(space)
    quad = 0.0
    for i in range(7):
        if i in space.angle_indices:
            quad += w[i] * ((math.sin(x[i]) - math.sin(z[i])) ** 2 + (math.cos(x[i]) - math.cos(z[i])) ** 2)
        else:
            quad += w[i] * (x[i] - z[i]) ** 2
    return 1 - math.exp(-0.5 * quad / task.width**2)


@pytest.mark.parametrize("normalize", [False, True])
def test_check_env_passes(normalize):
    env = SwimmerEnv(DoubleIntegrator(), "u_turn", horizon=5, normalize_actions=normalize)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    messages = [str(w.message) for w in caught]
    # Expected: the state is unbounded (unwrapped angles), and raw command bounds are not [-1, 1].
    allowed = ["observation space minimum value is -infinity", "observation space maximum value is infinity"]
    if not normalize:
        allowed.append("symmetric and normalized")
    unexpected = [m for m in messages if not any(a in m for a in allowed)]
    assert not unexpected, unexpected
    assert any("normalized" in m for m in messages) is (not normalize)


def test_spaces_match_robot():
    env = SwimmerEnv(DoubleIntegrator(), 1, horizon=3)
    assert env.observation_space.shape == (7,) and env.observation_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.low, [-2.0, -0.5])
    np.testing.assert_array_equal(env.action_space.high, [2.0, 1.5])
    assert env.task is get_task("u_turn")


@pytest.mark.parametrize("task", [1, 4, "slow_corkscrew", "u_turn_belly_up"])
def test_reward_is_minus_saturating_loss_and_truncates_at_horizon(task):
    env = SwimmerEnv(DoubleIntegrator(), task, horizon=4)
    obs, info = env.reset(seed=0)
    assert info["t"] == 0 and info["loss"] == pytest.approx(reference_loss(env.task, obs), rel=1e-12)
    for t in range(1, 5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float) and -1.0 <= reward <= 0.0
        assert reward == pytest.approx(-reference_loss(env.task, obs), rel=1e-12)
        assert terminated is False and truncated is (t == 4)
        assert info["t"] == t and info["time"] == pytest.approx(0.5 * t)
        assert info["sensors"]["t"] == t
    with pytest.raises(gym.error.ResetNeeded, match="after the episode was truncated"):
        env.step(np.zeros(2))


def test_u_turn_reward_best_at_either_half_turn():
    env = SwimmerEnv(DoubleIntegrator(), "u_turn", horizon=1)
    x = np.array([0, 0, 0, 0, 0, math.pi, START_DEPTH])
    assert env.loss(x) == 0.0
    x[5] = -math.pi
    assert env.loss(x) == pytest.approx(0.0, abs=1e-30)
    x[5] = 0.0
    assert env.loss(x) == pytest.approx(1 - math.exp(-2.0))


def test_seeding_matches_run_episode_and_replays():
    env = SwimmerEnv(DoubleIntegrator(), "belly_up", horizon=3)
    obs, info = env.reset(seed=42)
    assert info["robot_seed"] == 42
    ep = run_episode(DoubleIntegrator(), lambda x, t: np.array([1.0, 0.5]), 3, seed=42)
    np.testing.assert_array_equal(obs, ep.states[0])
    for t in range(3):
        obs, *_ = env.step(np.array([1.0, 0.5]))
        np.testing.assert_array_equal(obs, ep.states[t + 1])
    first = [env.reset()[0] for _ in range(3)]
    env.reset(seed=42)
    again = [env.reset()[0] for _ in range(3)]
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], first[1])  # unseeded resets still vary


def test_action_checks_clip_and_normalize():
    env = SwimmerEnv(DoubleIntegrator(), "u_turn", horizon=5)
    with pytest.raises(gym.error.ResetNeeded, match="before reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(CommandError, match=r"'roll_torque' = 3 is outside its bounds \[-2, 2\]"):
        env.step(np.array([3.0, 0.0]))
    with pytest.raises(CommandError, match=r"shape \(3,\); expected \(2,\)"):
        env.step(np.zeros(3))
    with pytest.raises(CommandError, match=r"\['yaw_torque'\] are not finite"):
        env.step(np.array([0.0, np.nan]))

    clipped = SwimmerEnv(DoubleIntegrator(), "u_turn", horizon=5, clip_actions=True)
    clipped.reset(seed=0)
    *_, info = clipped.step(np.array([3.0, -9.0]))
    np.testing.assert_array_equal(info["command"], [2.0, -0.5])

    norm = SwimmerEnv(DoubleIntegrator(), "u_turn", horizon=5, normalize_actions=True)
    norm.reset(seed=0)
    np.testing.assert_array_equal(norm.step(np.array([-1.0, 1.0]))[-1]["command"], [-2.0, 1.5])
    np.testing.assert_allclose(norm.step(np.array([0.0, 0.0]))[-1]["command"], [0.0, 0.5])
    with pytest.raises(CommandError, match=r"\['roll_torque'\] are outside \[-1, 1\]"):
        norm.step(np.array([1.5, 0.0]))


def test_constructor_errors():
    space = StateSpace(("roll", "pitch", "yaw"), ("rad",) * 3, angle_indices=(0, 1, 2))

    class NoDepth(DoubleIntegrator):
        state_space = space

    with pytest.raises(ConfigError, match=r"lacks; it has \['roll', 'pitch', 'yaw'\]"):
        SwimmerEnv(NoDepth(), "u_turn", horizon=3)
    with pytest.raises(ConfigError, match="unknown task 'spin'"):
        SwimmerEnv(DoubleIntegrator(), "spin", horizon=3)
    with pytest.raises(ConfigError, match="horizon must be a positive int"):
        SwimmerEnv(DoubleIntegrator(), 1, horizon=0)
    with pytest.raises(ConfigError, match="render_mode 'human' is not supported"):
        SwimmerEnv(DoubleIntegrator(), 1, horizon=3, render_mode="human")
    with pytest.raises(ConfigError, match=r"unknown options \['x'\]"):
        SwimmerEnv(DoubleIntegrator(), 1, horizon=3).reset(options={"x": 1})


def test_divergence_raises_and_close_once():
    robot = DoubleIntegrator(blow_up_at=2)
    env = SwimmerEnv(robot, "knife_edge", horizon=5)
    env.reset(seed=0)
    env.step(np.zeros(2))
    with pytest.raises(SimulationDivergedError, match=r"non-finite state entries \['roll_rate'\] at step 2"):
        env.step(np.zeros(2))
    env.close()
    env.close()
    assert robot.closed == 1


def test_rollout_exports_as_logged_episode():
    env = SwimmerEnv(DoubleIntegrator(), "fast_corkscrew", horizon=3)
    env.reset(seed=5)
    for _ in range(3):
        env.step(np.array([1.0, 0.0]))
    ep = env.episode()
    assert ep.states.shape == (4, 7) and ep.commands.shape == (3, 2)
    assert ep.metadata["task"] == "fast_corkscrew" and ep.metadata["seed"] == 5
    back = frame_to_episode(episode_to_frame(ep, 0))
    np.testing.assert_array_equal(back.states, ep.states)
    np.testing.assert_array_equal(back.commands, ep.commands)
    assert back.metadata["state_names"] == NAMES
    assert back.metadata["command_names"] == ("roll_torque", "yaw_torque")
    assert back.sensors == ep.sensors
