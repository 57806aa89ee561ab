"""The paper's seven tasks: lookup, array layouts, validation and the point loss."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from sim.errors import ConfigError
from sim.interface import StateSpace
from sim.tasks import DEPTH_WEIGHT, START_DEPTH, TASKS, Task, get_task

# The body part of the swimmer's learner state (sim.sensors.BODY_STATE), spelt out independently.
NAMES = ("roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "yaw", "depth")
SPACE = StateSpace(NAMES, ("rad/s",) * 3 + ("rad",) * 3 + ("m",), angle_indices=(3, 4, 5))
EXPECTED_NAMES = (
    "u_turn", "knife_edge", "belly_up", "fast_corkscrew", "slow_corkscrew", "u_turn_knife_edge",
    "u_turn_belly_up",
)
PI = math.pi


def test_seven_tasks_in_paper_order():
    assert [t.number for t in TASKS] == list(range(1, 8))
    assert tuple(t.name for t in TASKS) == EXPECTED_NAMES
    assert [t.kind for t in TASKS] == ["angle"] * 3 + ["rate"] * 2 + ["angle"] * 2


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.name)
def test_every_task_loads_by_number_and_name(task):
    assert get_task(task.number) is task
    assert get_task(str(task.number)) is task
    assert get_task(f" {task.number} ") is task
    assert get_task(task.name) is task
    assert get_task(task.name.upper()) is task
    assert get_task(task.name.replace("_", "-").title()) is task
    assert get_task(task) is task


@pytest.mark.parametrize("bad", [0, 8, -1, "0", "9", "corkscrew", "", True, 2.5, None])
def test_unknown_task_lists_valid_numbers_and_names(bad):
    with pytest.raises(ConfigError) as err:
        get_task(bad)
    msg = str(err.value)
    assert repr(bad) in msg
    for t in TASKS:
        assert f"{t.number} ({t.name})" in msg


# target (S,) and weights (S,) over NAMES, written out by hand from the module docstring
EXPECTED = {
    1: ([0, 0, 0, 0, 0, PI, 2], [0, 0, 0, 1, 1, 1, 0.1]),
    2: ([0, 0, 0, PI / 2, 0, 0, 2], [0, 0, 0, 1, 1, 1, 0.1]),
    3: ([0, 0, 0, PI, 0, 0, 2], [0, 0, 0, 1, 1, 1, 0.1]),
    4: ([0.5, 0, 0, 0, 0, 0, 2], [2 / 0.5**2, 0, 0, 0, 1, 1, 0.1]),
    5: ([-0.2, 0, 0, 0, 0, 0, 2], [2 / 0.2**2, 0, 0, 0, 1, 1, 0.1]),
    6: ([0, 0, 0, PI / 2, 0, PI, 2], [0, 0, 0, 1, 1, 1, 0.1]),
    7: ([0, 0, 0, PI, 0, PI, 2], [0, 0, 0, 1, 1, 1, 0.1]),
}


@pytest.mark.parametrize("number", range(1, 8))
def test_target_and_weight_arrays(number):
    task = get_task(number)
    target, weights = task.loss_target(SPACE), task.loss_weights(SPACE)
    assert target.shape == weights.shape == (7,)
    assert target.dtype == weights.dtype == np.float64
    np.testing.assert_allclose(target, EXPECTED[number][0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(weights, EXPECTED[number][1], rtol=1e-12)
    # a bare name sequence gives the same arrays; another order permutes them
    np.testing.assert_array_equal(task.loss_target(NAMES), target)
    perm = NAMES[::-1]
    np.testing.assert_array_equal(task.loss_weights(perm), weights[::-1])


def test_every_task_holds_start_depth_weakly_and_angles_dominate():
    assert START_DEPTH == 2.0
    for t in TASKS:
        assert t.target["depth"] == START_DEPTH
        assert t.weights["depth"] == DEPTH_WEIGHT
        others = [w for n, w in t.weights.items() if n != "depth"]
        assert min(others) > 5 * DEPTH_WEIGHT
        assert t.width == 1.0


def test_corkscrew_signs_clockwise_positive():
    fast, slow = get_task("fast_corkscrew"), get_task("slow_corkscrew")
    assert fast.target["roll_rate"] > 0 > slow.target["roll_rate"]
    assert abs(fast.target["roll_rate"]) > abs(slow.target["roll_rate"])
    for t in (fast, slow):
        assert "roll" not in t.weights  # the roll angle grows without bound in a corkscrew
        assert t.weights["roll_rate"] * t.target["roll_rate"] ** 2 == pytest.approx(2.0)


def test_missing_state_entries_are_named():
    space = StateSpace(("roll", "pitch", "yaw"), ("rad",) * 3, angle_indices=(0, 1, 2))
    with pytest.raises(ConfigError, match=r"'depth'") as err:
        get_task(1).loss_weights(space)
    assert "u_turn" in str(err.value) and "['roll', 'pitch', 'yaw']" in str(err.value)
    with pytest.raises(ConfigError, match=r"\['roll_rate', 'depth'\]"):
        get_task(4).loss_target(space)


def test_point_loss_matches_independent_formula():
    task = get_task("u_turn_knife_edge")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3, 7)) * 2
    z = np.array([0, 0, 0, PI / 2, 0, PI, START_DEPTH])
    w = np.array([0, 0, 0, 1, 1, 1, DEPTH_WEIGHT])
    quad = np.zeros(x.shape[:-1])
    for i in range(7):
        if i in (3, 4, 5):  # (sin, cos) embedding, weight on both coordinates
            quad += w[i] * ((np.sin(x[..., i]) - np.sin(z[i])) ** 2 + (np.cos(x[..., i]) - np.cos(z[i])) ** 2)
        else:
            quad += w[i] * (x[..., i] - z[i]) ** 2
    expected = 1 - np.exp(-0.5 * quad)
    got = task.loss(x, SPACE)
    assert got.shape == (5, 3)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)


def test_point_loss_zero_at_target_either_way_round_and_bounded():
    u_turn = get_task("u_turn")
    at = u_turn.loss_target(SPACE)
    assert u_turn.loss(at, SPACE) == 0.0
    other_way = at.copy()
    other_way[5] = -PI  # turning the other way is just as good
    assert u_turn.loss(other_way, SPACE) == pytest.approx(0.0, abs=1e-30)
    assert u_turn.loss(at + np.array([0, 0, 0, 0, 0, 2 * PI, 0]), SPACE) == pytest.approx(0.0, abs=1e-30)
    start = np.array([0, 0, 0, 0, 0, 0, START_DEPTH])
    assert u_turn.loss(start, SPACE) == pytest.approx(1 - math.exp(-2.0))  # chord 2, weight 1
    assert 0 < u_turn.loss(start + 3.0, SPACE) < 1
    assert u_turn.loss(start + 1e3, SPACE) <= 1  # saturates (to 1.0 in floating point)
    wide = dataclasses.replace(u_turn, width=2.0)
    assert wide.loss(start, SPACE) == pytest.approx(1 - math.exp(-0.5))
    mixture = dataclasses.replace(u_turn, width=[2.0, 1.0])  # scale mixture: the mean of the two losses
    assert mixture.width == (2.0, 1.0)
    assert mixture.loss(start, SPACE) == pytest.approx(0.5 * (2 - math.exp(-0.5) - math.exp(-2.0)))
    states = np.stack([start, at, start + 0.3])
    assert mixture.loss(states, SPACE) == pytest.approx(0.5 * (wide.loss(states, SPACE)
                                                               + u_turn.loss(states, SPACE)))
    with pytest.raises(ConfigError, match=r"shape \(6,\)"):
        u_turn.loss(np.zeros(6), SPACE)


def test_tasks_are_frozen_and_picklable():
    task = get_task(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        task.width = 2.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        task.target["roll"] = 0.0  # type: ignore[index]
    clone = pickle.loads(pickle.dumps(task))
    assert clone == task and hash(clone) == hash(task)
    assert dict(clone.weights) == dict(task.weights)
    long = get_task(7)
    assert long.episode_length == 30 and pickle.loads(pickle.dumps(long)).episode_length == 30


def test_episode_lengths_are_20_s_except_the_u_turn_belly_up():
    assert {t.number: t.episode_length for t in TASKS} == {1: 20, 2: 20, 3: 20, 4: 20, 5: 20, 6: 20, 7: 30}


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "speed"}, "kind must be one of"),
        ({"name": "U Turn"}, "slug"),
        ({"number": 0}, "positive int"),
        ({"width": 0.0}, "width must be"),
        ({"width": []}, "width must be a finite number > 0 or a non-empty list"),
        ({"width": [1.0, -1.0]}, "width must be"),
        ({"width": "wide"}, "width must be"),
        ({"weights": {"yaw": 1.0}}, "only in target: \\['depth'\\]"),
        ({"weights": {"yaw": -1.0, "depth": 0.1}}, "weights must be >= 0"),
        ({"weights": {"yaw": 0.0, "depth": 0.0}}, "at least one weight"),
        ({"target": {"yaw": "pi", "depth": 2.0}}, "target\\['yaw'\\] must be a number"),
        ({"target": {"yaw": float("nan"), "depth": 2.0}}, "must be finite"),
        ({"episode_length": 0}, "episode_length must be a positive int"),
        ({"episode_length": 2.5}, "episode_length must be a positive int"),
        ({"episode_length": True}, "episode_length must be a positive int"),
    ],
)
def test_invalid_task_fields_raise(kwargs, match):
    base = dict(number=9, name="custom", description="", kind="angle", target={"yaw": 1.0, "depth": 2.0},
                weights={"yaw": 1.0, "depth": 0.1})
    with pytest.raises(ConfigError, match=match):
        Task(**{**base, **kwargs})


def test_success_criteria_on_constructed_episodes() -> None:
    space = SPACE
    n = len(space.names)

    def episode(**values):
        x = np.zeros((21, n))
        for name, v in values.items():
            x[:, space.names.index(name)] = v
        return x

    u_turn = get_task(1)
    assert u_turn.success(episode(yaw=math.pi - math.radians(19)), space)
    assert u_turn.success(episode(yaw=-math.pi + math.radians(5)), space)  # the other way round
    assert not u_turn.success(episode(yaw=math.pi - math.radians(21)), space)
    early = episode(yaw=math.pi)
    early[-2, space.names.index("yaw")] = 0.0  # lost it within the last 3 s
    assert not u_turn.success(early, space)
    fast = get_task(4)
    assert fast.success(episode(roll_rate=0.5 * 1.29), space)
    assert not fast.success(episode(roll_rate=0.5 * 1.31), space)
    assert fast.success_margins(episode(roll_rate=0.5), space) == {"roll_rate": 0.0}
    with pytest.raises(ConfigError, match="success needs"):
        u_turn.success(np.zeros(n), space)
