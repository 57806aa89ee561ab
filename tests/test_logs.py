"""Episode logs: schema, Parquet round trip, schema errors and atomic writes."""

from __future__ import annotations

import math
import os

import numpy as np
import pandas as pd
import pytest

from sim.errors import ConfigError, LogSchemaError
from sim.interface import CommandSpace, Episode, Robot, StateSpace, random_policy, run_episode
from sim.logs import (
    check_log_frame,
    episode_to_frame,
    frame_to_episode,
    read_episodes,
    read_log,
    write_log,
)
from sim.tasks import get_task

STATE = ("roll", "yaw", "depth")
COMMANDS = ("back_left.amplitude", "back_left.frequency", "back_right.amplitude", "back_right.frequency")


def make_episode(t_len: int = 4, seed: int | None = 7, **meta) -> Episode:
    rng = np.random.default_rng(0 if seed is None else seed)
    sensors = [{"enc.back_left": float(rng.normal()), "enc.back_right": float(rng.normal())}
               for _ in range(t_len + 1)]
    sensors[0].pop("enc.back_right")  # a reading missing at one step comes back missing
    metadata = {
        "robot": "aqua_sim", "task": "u_turn", "seed": seed, "control_period": 1.0, "horizon": t_len,
        "iteration": 3, "policy": "random", "on_robot": False, "gain": 0.25,
        "state_names": STATE, "command_names": COMMANDS, **meta,
    }
    return Episode(rng.normal(size=(t_len + 1, 3)), rng.uniform(size=(t_len, 4)), metadata, sensors)


def assert_same_episode(a: Episode, b: Episode) -> None:
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.commands, b.commands)
    assert a.metadata == b.metadata
    assert a.sensors == b.sensors


def test_frame_layout_and_dtypes():
    ep = make_episode(t_len=4)
    df = episode_to_frame(ep, 2, control_period=0.5)
    assert len(df) == 5
    assert list(df.columns) == [
        "episode", "step", "time", "robot", "task", "seed",
        *(f"cmd.{c}" for c in COMMANDS), *(f"obs.{s}" for s in STATE),
        "sensor.enc.back_left", "sensor.enc.back_right",
        "meta.control_period", "meta.horizon", "meta.iteration", "meta.policy", "meta.on_robot", "meta.gain",
    ]
    assert df["episode"].dtype == np.int64 and (df["episode"] == 2).all()
    assert df["step"].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(df["time"], [0.0, 0.5, 1.0, 1.5, 2.0])
    assert df["seed"].dtype == "Int64" and df["robot"].iloc[0] == "aqua_sim"
    assert df["meta.control_period"].iloc[0] == 0.5  # the explicit period wins and is recorded
    np.testing.assert_array_equal(df[[f"cmd.{c}" for c in COMMANDS]].to_numpy()[:-1], ep.commands)
    assert df[[f"cmd.{c}" for c in COMMANDS]].iloc[-1].isna().all()  # nothing is held from t = T
    np.testing.assert_array_equal(df[[f"obs.{s}" for s in STATE]].to_numpy(), ep.states)
    assert math.isnan(df["sensor.enc.back_right"].iloc[0])
    check_log_frame(df)


def test_round_trip_write_read_identical(tmp_path):
    episodes = [
        make_episode(4, seed=1), make_episode(6, seed=None, task=get_task(4)), make_episode(1, seed=3),
    ]
    frames = [episode_to_frame(ep, i) for i, ep in enumerate(episodes)]
    path = write_log(tmp_path / "sub" / "log.parquet", frames)
    df = read_log(path)
    pd.testing.assert_frame_equal(df, pd.concat(frames, ignore_index=True), check_exact=True)
    back = read_episodes(path)
    assert len(back) == 3
    episodes[1].metadata["task"] = "fast_corkscrew"  # a Task is stored by its name
    for original, restored in zip(episodes, back, strict=True):
        assert_same_episode(original, restored)
    assert back[1].metadata["seed"] is None
    assert isinstance(back[0].metadata["iteration"], int) and back[0].metadata["on_robot"] is False
    assert_same_episode(frame_to_episode(df[df.episode == 2]), episodes[2])
    assert [p.name for p in path.parent.iterdir()] == ["log.parquet"]  # no temp files left


def test_round_trip_from_run_episode_with_spaces(tmp_path):
    robot = _Drifter()
    ep = run_episode(robot, random_policy(robot.command_space, np.random.default_rng(0)), 5, seed=11,
                     metadata={"task": "belly_up"})
    df = episode_to_frame(ep, 0, state_names=robot.state_space, command_names=robot.command_space)
    assert [c for c in df.columns if c.startswith("obs.")] == ["obs.roll", "obs.roll_rate"]
    write_log(tmp_path / "a.parquet", df)
    (back,) = read_episodes(tmp_path / "a.parquet")
    np.testing.assert_array_equal(back.states, ep.states)
    np.testing.assert_array_equal(back.commands, ep.commands)
    names = {"state_names": ("roll", "roll_rate"), "command_names": ("torque",)}
    assert back.metadata == {**ep.metadata, **names}
    assert back.sensors == ep.sensors


def test_placeholder_names_and_empty_sensors():
    ep = Episode(np.zeros((3, 2)), np.ones((2, 1)), {"control_period": 0.1}, [{}, {}, {}])
    df = episode_to_frame(ep, 0)
    assert {"obs.state_0", "obs.state_1", "cmd.command_0"} <= set(df.columns)
    assert not any(c.startswith("sensor.") for c in df.columns)
    back = frame_to_episode(df)
    assert back.sensors is None
    assert back.metadata == {"robot": None, "task": None, "seed": None, "control_period": 0.1,
                             "state_names": ("state_0", "state_1"), "command_names": ("command_0",)}


def test_episode_to_frame_input_errors():
    ep = make_episode()
    del ep.metadata["control_period"]
    with pytest.raises(ConfigError, match="control_period="):
        episode_to_frame(ep, 0)
    with pytest.raises(ConfigError, match=r"2 state names .* for 3 state entries"):
        episode_to_frame(ep, 0, 1.0, state_names=("a", "b"))
    with pytest.raises(ConfigError, match="episode_index must be an int >= 0"):
        episode_to_frame(ep, -1, 1.0)
    ep.metadata["params"] = {"mass": 1.0}
    with pytest.warns(UserWarning, match=r"\['params'\] are not scalars"):
        df = episode_to_frame(ep, 0, 1.0)
    assert "meta.params" not in df.columns


def _write_raw(path, df):
    df.to_parquet(path, index=False)  # bypasses write_log's validation, like a foreign writer
    return path


def test_missing_columns_named(tmp_path):
    df = episode_to_frame(make_episode(), 0)
    path = _write_raw(tmp_path / "bad.parquet", df.drop(columns=["seed", "time"]))
    with pytest.raises(LogSchemaError) as err:
        read_log(path)
    msg = str(err.value)
    assert str(path) in msg and "missing required columns ['time', 'seed']" in msg
    no_obs = df.drop(columns=[c for c in df.columns if c.startswith("obs.")])
    with pytest.raises(LogSchemaError, match=r"obs\.<state name> \(at least one\)"):
        read_log(_write_raw(tmp_path / "no_obs.parquet", no_obs))


def test_wrong_dtypes_named(tmp_path):
    df = episode_to_frame(make_episode(), 0)
    df["time"] = df["time"].astype(str)
    df["obs.roll"] = np.arange(len(df))  # int64, not float64
    df["step"] = df["step"].astype(float)
    path = _write_raw(tmp_path / "bad.parquet", df)
    with pytest.raises(LogSchemaError) as err:
        read_log(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "'time' is" in msg and "expected float64 (seconds)" in msg
    assert "'obs.roll' is int64, expected float64" in msg
    assert "'step' is float64, expected int64" in msg


def test_unexpected_columns_and_non_parquet(tmp_path):
    df = episode_to_frame(make_episode(), 0)
    df["reward"] = 0.0
    with pytest.raises(LogSchemaError, match=r"unexpected columns \['reward'\]"):
        check_log_frame(df)
    junk = tmp_path / "junk.parquet"
    junk.write_text("not parquet")
    with pytest.raises(LogSchemaError, match="cannot be read as Parquet"):
        read_log(junk)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_log(tmp_path / "absent.parquet")


def test_failed_write_overwrites_nothing(tmp_path):
    path = tmp_path / "log.parquet"
    good = episode_to_frame(make_episode(), 0)
    write_log(path, good)
    before = path.read_bytes()

    with pytest.raises(LogSchemaError, match=r"not written.*'seed'"):
        write_log(path, good.drop(columns=["seed"]))  # schema error: rejected before writing
    mixed = good.copy()
    mixed["meta.note"] = ["a", 1, "b", 2, "c"]  # Parquet cannot store a str/int column
    with pytest.raises(LogSchemaError, match="cannot be stored in Parquet"):
        write_log(path, mixed)
    with pytest.raises(LogSchemaError, match="repeat an \\(episode, step\\) pair"):
        write_log(path, [good, good])
    with pytest.raises(ConfigError, match="no frames given"):
        write_log(path, [])

    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["log.parquet"]  # no temp files left
    pd.testing.assert_frame_equal(read_log(path), good)


def test_frame_to_episode_rejects_several_episodes_and_gaps():
    a, b = episode_to_frame(make_episode(), 0), episode_to_frame(make_episode(), 1)
    with pytest.raises(LogSchemaError, match=r"episodes \[0, 1\]"):
        frame_to_episode(pd.concat([a, b], ignore_index=True))
    with pytest.raises(LogSchemaError, match="steps must run 0..T"):
        frame_to_episode(a.drop(index=2))
    assert_same_episode(frame_to_episode(a.iloc[::-1]), frame_to_episode(a))  # row order does not matter


class _Drifter(Robot):
    """A one-torque roll integrator with a sensor, for run_episode."""

    state_space = StateSpace(("roll", "roll_rate"), ("rad", "rad/s"), angle_indices=(0,))
    command_space = CommandSpace(("torque",), np.array([-1.0]), np.array([1.0]))
    control_period = 0.25
    name = "drifter"

    def reset(self, seed=None):
        self.x = np.random.default_rng(seed).normal(size=2) * 0.1
        return self.x.copy()

    def step(self, command):
        self.x = self.x + self.control_period * np.array([self.x[1], command[0]])
        return self.x.copy()

    def sensors(self):
        return {"encoder": float(self.x[0])}


def test_random_policy_holds_each_command_for_hold_periods():
    robot = _Drifter()
    space = robot.command_space
    ep = run_episode(robot, random_policy(space, np.random.default_rng(3), hold=3), 7, seed=1)
    c = ep.commands[:, 0]
    assert c[0] == c[1] == c[2] != c[3] == c[4] == c[5] != c[6]
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(c[[0, 3, 6]], [space.sample(rng)[0] for _ in range(3)])
    white = run_episode(robot, random_policy(space, np.random.default_rng(3)), 3, seed=1).commands[:, 0]
    np.testing.assert_array_equal(white, c[[0, 3, 6]])  # hold 1: a fresh draw every period, same stream
    with pytest.raises(ValueError, match="hold must be a positive int"):
        random_policy(space, np.random.default_rng(0), hold=0)


def test_binary_random_commands_sit_at_the_bounds_and_uniform_ones_are_unchanged():
    space = CommandSpace(("a", "b", "c"), np.array([-1.0, 0.0, 2.0]), np.array([1.0, 5.0, 3.0]))
    draws = np.array([space.sample(np.random.default_rng(k), "binary") for k in range(200)])
    at_low, at_high = draws == space.low, draws == space.high
    assert np.all(at_low | at_high)  # every entry at one of its bounds
    assert np.all(at_low.mean(0) > 0.35) and np.all(at_high.mean(0) > 0.35)  # both bounds, about evenly
    assert len({tuple(row) for row in draws}) == 8  # every corner of the box
    rng, ref = np.random.default_rng(4), np.random.default_rng(4)
    np.testing.assert_array_equal(space.sample(rng), ref.uniform(space.low, space.high))  # the default
    held = run_episode(_Drifter(), random_policy(_Drifter().command_space, np.random.default_rng(2), hold=2,
                                                 distribution="binary"), 6, seed=1).commands[:, 0]
    box = _Drifter().command_space
    assert np.all(np.isin(held, [box.low[0], box.high[0]])) and held[0] == held[1] and held[2] == held[3]
    with pytest.raises(ValueError, match="valid: uniform, binary, grouped_binary"):
        random_policy(space, np.random.default_rng(0), distribution="gaussian")
    with pytest.raises(ValueError, match="valid: uniform, binary, grouped_binary"):
        space.sample(np.random.default_rng(0), "gaussian")


def test_grouped_binary_commands_set_each_group_together():
    names = ("a", "b", "c", "d")
    low, high = np.array([-1.0, 0.0, 2.0, 0.0]), np.array([1.0, 5.0, 3.0, 1.0])
    space = CommandSpace(names, low, high, binary_groups=(("a", "c"),))
    rng = np.random.default_rng(0)
    draws = np.array([space.sample(rng, "grouped_binary") for _ in range(300)])
    at_high = draws == space.high
    assert np.all(at_high | (draws == space.low))
    assert np.array_equal(at_high[:, 0], at_high[:, 2])  # the group moves together
    assert len({tuple(row) for row in at_high}) == 8  # 2 x 2 x 2: the group and the two loose entries
    assert np.all(np.abs(at_high.mean(0) - 0.5) < 0.12)  # 4 sd of 300 draws
    plain = CommandSpace(names, low, high)  # no groups: the same as binary, draw for draw
    for k in range(5):
        np.testing.assert_array_equal(plain.sample(np.random.default_rng(k), "grouped_binary"),
                                      plain.sample(np.random.default_rng(k), "binary"))
    with pytest.raises(ValueError, match=r"unknown entries \['e'\]; valid: a, b, c, d"):
        CommandSpace(names, low, high, binary_groups=(("a", "e"),))
    with pytest.raises(ValueError, match=r"\['a'\] are listed twice"):
        CommandSpace(names, low, high, binary_groups=(("a", "b"), ("c", "a")))
