"""Held command entries: ``CommandSpace.without``, the ``sim.interface.HeldCommands`` robot, the affine phase
advance of a held PLC frequency (``sim.plc.plc_phase_advances`` into the GP's ``linear_outputs``), the
replay of a held-command log, and ``learning.held_commands`` in a study."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dynamics_models import GPDynamicsModel
from sim.errors import CommandError, ConfigError
from sim.interface import HeldCommands, random_policy, run_episode
from sim.plc import plc_command_phases, plc_command_space, plc_phase_advances
from sim.robots import make_source_robot

SMOKE = str(Path(__file__).resolve().parents[1] / "studies" / "smoke.yaml")
HELD = {"back_left.frequency": 3.5, "back_left.phase": 0.0,
        "back_right.frequency": 3.5, "back_right.phase": 0.0}
"""Both back flippers at the fastest flapping, in phase: the learner commands amplitude and offset."""


def test_a_space_without_entries_keeps_the_others_bounds_and_groups():
    space = plc_command_space(["back_left", "back_right"])
    free = space.without(list(HELD))
    assert free.names == ("back_left.amplitude", "back_left.offset",
                          "back_right.amplitude", "back_right.offset")
    np.testing.assert_array_equal(free.low, [0.0, -math.pi / 2, 0.0, -math.pi / 2])
    np.testing.assert_array_equal(free.high, [1.0, math.pi / 2, 1.0, math.pi / 2])
    # each flipper's (amplitude, frequency) group keeps its amplitude
    assert free.binary_groups == (("back_left.amplitude",), ("back_right.amplitude",))
    with pytest.raises(CommandError, match=r"unknown command entries \['back_left.speed'\]; valid: back_"):
        space.without(["back_left.speed"])
    with pytest.raises(CommandError, match="nothing left to command"):
        space.without(list(space.names))


def test_a_held_robot_steps_the_robot_with_the_full_command():
    """Bit for bit the swimmer stepped with the full command; metadata records the held values."""
    plain, held = make_source_robot(), HeldCommands(make_source_robot(), HELD)
    assert held.command_space.dim == 4 and held.state_space == plain.state_space
    rng = np.random.default_rng(0)
    a, b = plain.reset(seed=3), held.reset(seed=3)
    np.testing.assert_array_equal(a, b)
    for _ in range(3):
        u = held.command_space.sample(rng)
        full = held.full_command(u)
        assert full.tolist() == [u[0], 3.5, 0.0, u[1], u[2], 3.5, 0.0, u[3]]
        np.testing.assert_array_equal(plain.step(full), held.step(u))
    meta = held.metadata()
    assert {k: meta[k] for k in meta if k.startswith("held.")} == {f"held.{k}": v for k, v in HELD.items()}
    assert held.safe_command().tolist() == [0.0, 0.0, 0.0, 0.0]
    assert held.hydro is held.robot.hydro  # a simulator's extras pass through
    with pytest.raises(CommandError, match="expected \\(4,\\)"):
        held.step(np.zeros(8))


@pytest.mark.parametrize("held, message", [
    ({"back_left.frequency": 4.0}, r"outside its bounds \[0, 3.5\]"),
    ({"back_left.phase": float("nan")}, "outside its bounds"),
    ({"front_left.frequency": 1.0}, "unknown command entries"),
])
def test_invalid_held_values_are_command_errors(held, message):
    with pytest.raises(CommandError, match=message):
        HeldCommands(make_source_robot(), held)


def test_a_held_frequency_advances_the_phase_by_a_constant_the_model_predicts_exactly():
    """On the swimmer's own episodes the affine map holds (the fit checks it to 1e-6), the phase's moments
    are the map's exactly, and the command-phase features are gone with the commanded frequency."""
    robot = HeldCommands(make_source_robot(), HELD)
    linear = plc_phase_advances(robot.state_space, robot.command_space, robot.control_period, robot.held)
    names = robot.state_space.names
    assert [(names[e[0]], e[2]) for e in linear] == [("back_left_phase", 7 * math.pi),
                                                    ("back_right_phase", 7 * math.pi)]
    assert not any(linear[0][1])
    assert plc_command_phases(robot.command_space, robot.control_period) == []
    rng = np.random.default_rng(0)
    eps = [run_episode(robot, random_policy(robot.command_space, rng), 5, seed=k) for k in range(3)]
    model = GPDynamicsModel(robot.state_space, robot.command_space.dim, linear_outputs=linear, max_iter=30)
    model.fit(eps)
    S, F = robot.state_space.dim, robot.command_space.dim
    mean = torch.as_tensor(np.r_[eps[0].states[2], eps[0].commands[2]])
    cov = torch.diag(torch.full((S + F,), 0.01, dtype=torch.float64))
    M, Sd, C = model.predict_moments(mean, cov)
    for j, _, c in linear:
        assert float(M[j]) == pytest.approx(c, rel=1e-15)
        assert float(Sd[j, j]) == 0.0 and float(C[:, j].abs().max()) == 0.0
    mu, var = model.predict(mean[None, :S], mean[None, S:])
    assert float(mu[0, linear[0][0]]) == pytest.approx(7 * math.pi, rel=1e-15)


def test_an_affine_map_that_does_not_hold_names_the_step():
    from sim.errors import DataError

    robot = HeldCommands(make_source_robot(), HELD)
    linear = plc_phase_advances(robot.state_space, robot.command_space, robot.control_period,
                                {**robot.held, "back_left.frequency": 3.0})
    eps = [run_episode(robot, random_policy(robot.command_space, np.random.default_rng(0)), 3, seed=0)]
    with pytest.raises(DataError, match="episode 0, step 0: back_left_phase changed by 21.99"):
        GPDynamicsModel(robot.state_space, robot.command_space.dim, linear_outputs=linear).fit(eps)
    with pytest.raises(ConfigError, match="optionally a constant"):
        GPDynamicsModel(robot.state_space, 4, linear_outputs=[[linear[0][0], linear[0][1], 1.0, 2.0]])
    with pytest.raises(ConfigError, match=r"each is \(state index, \d+ coefficients over \(x, u\)\)"):
        GPDynamicsModel(robot.state_space, 4, linear_mean=[[0, [0.0] * (robot.state_space.dim + 4), 1.0]])


def test_a_held_command_log_replays_as_the_full_command_log(tmp_path):
    """The log keeps the learner's commands (amplitude, offset) and meta.held.*; a replay (what calibration
    runs) fills the held entries in and reproduces the episode as the full command log does."""
    from sim.logs import episode_to_frame, read_log, write_log
    from sim.replay import load_logged_episodes, replay
    from sim.swimmer import HydroParams

    robot = HeldCommands(make_source_robot(), HELD)
    ep = run_episode(robot, random_policy(robot.command_space, np.random.default_rng(1)), 4, seed=2)
    def frame(episode, bot):
        return episode_to_frame(episode, 0, state_names=bot.state_space, command_names=bot.command_space)

    path = write_log(tmp_path / "held.parquet", [frame(ep, robot)])
    cols = read_log(path).columns
    assert "cmd.back_left.frequency" not in cols and "meta.held.back_left.frequency" in cols
    full = ep.commands.copy()
    full = np.stack([robot.full_command(u) for u in full])
    (logged,) = load_logged_episodes([path])
    np.testing.assert_array_equal(logged.commands, full)
    plain = make_source_robot()
    twin = run_episode(plain, lambda x, t: full[t], 4, seed=2)
    other = write_log(tmp_path / "full.parquet", [frame(twin, plain)])
    (logged_full,) = load_logged_episodes([other])
    a = replay([HydroParams()], [logged])
    b = replay([HydroParams()], [logged_full])
    np.testing.assert_array_equal(a, b)


def test_study_held_commands_resolve_per_flipper_and_keep_other_hashes():
    from transfer.study import load_study
    from transfer.study._worker import learner_config

    plain = load_study(SMOKE)
    held = load_study(SMOKE, overrides={"learning.held_commands": {"frequency": 3.5, "phase": 0}})
    assert held.learning.held_entries(held.robot.active_flippers) == HELD
    assert held.hash() != plain.hash()
    again = load_study(SMOKE, overrides={"learning.held_commands": {}})
    assert again.hash() == plain.hash()
    config = learner_config(
        load_study(SMOKE, overrides={"learning.held_commands": {"frequency": 3.5, "phase": 0},
                                                    "learning.exact_phases": True}), 1)
    assert [e[2] for e in config.gp_options["linear_outputs"]] == [7 * math.pi, 7 * math.pi]
    assert config.gp_options["command_phases"] == []


@pytest.mark.parametrize("held, message", [
    ({"frequency": 5.0}, r"learning.held_commands: back_left.frequency = 5 is outside its bounds \[0, 3.5\]"),
    ({"speed": 1.0}, "'speed' is neither a PLC field .* nor a command entry of the active flippers"),
    ({"frequency": 3.5, "back_left.frequency": 3.0}, "back_left.frequency is held twice"),
    ({"phase": 0.0}, "back_left.phase is held while its frequency is commanded"),
    ({"amplitude": 1, "frequency": 3, "phase": 0, "offset": 0}, "nothing left to command"),
])
def test_invalid_study_held_commands_name_the_field(held, message):
    from transfer.study import load_study

    with pytest.raises(ConfigError, match=message):
        load_study(SMOKE, overrides={"learning.held_commands": held})


def test_a_task_can_hold_its_own_commands():
    from transfer.study import load_study

    study = load_study(SMOKE, overrides={
        "tasks": [1, 2], "task_learning": {2: {"held_commands": {"frequency": 3.5, "phase": 0}}}})
    assert study.learning_for(1).held_entries(study.robot.active_flippers) == {}
    assert study.learning_for(2).held_entries(study.robot.active_flippers) == HELD
    with pytest.raises(ConfigError, match=r"task_learning.2.held_commands: back_left.frequency = 9"):
        load_study(SMOKE, overrides={
            "tasks": [1, 2], "task_learning": {2: {"held_commands": {"frequency": 9}}}})

