"""Hand-written feedback controllers for the paper's seven tasks on the swimmer with two back flippers.

They show that each task is physically reachable with the two back flippers (``test_tasks_reachable``):
small PD laws on the learner's state, no learning. Both flippers flap at full amplitude; the body turns
about its three axes with three ways of using them: opposite offsets tilt the left flipper's thrust up and
the right one's down (roll), a common offset tilts both (pitch: thrust up at the tail turns the nose
down), and flapping one flipper harder than the other turns the nose away from it (yaw). An attitude task
feeds back the rotation from the body to the target attitude (axis times angle, body frame); a rate task
feeds back the roll rate (with a feedforward of the damping and the righting moment) and holds pitch and
yaw the same way. Tasks that combine a U-turn with a roll do the U-turn first, flat; for the belly-up the
roll starts before the U-turn ends (the yaw rate carries on), at full roll authority until the roll is
nearly done.
"""

from __future__ import annotations

import math

import numpy as np

from sim.interface import StateSpace
from sim.tasks import Task

FREQUENCY = 3.5  # Hz: the fastest flapping, the most authority


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-world rotation of ZYX Euler angles."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def attitude_error(state: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation from the body's attitude to ``target`` (3x3), as axis times angle in the body frame."""
    rel = rotation(*state[3:6]).T @ target
    angle = math.acos(max(-1.0, min(1.0, (np.trace(rel) - 1) / 2)))
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # no rotation, or half a turn: pick the roll axis for the latter
        return np.array([angle, 0.0, 0.0])
    return angle * axis / norm


def body_command(torque: np.ndarray) -> np.ndarray:
    """Flipper command for a wished body torque direction ``(roll, pitch, yaw)`` (each about +-1)."""
    roll, pitch, yaw = (float(np.clip(t, -1.0, 1.0)) for t in torque)
    tilt, lift = roll * math.pi / 2, pitch * math.pi / 2
    left_b = float(np.clip(lift + tilt, -math.pi / 2, math.pi / 2))
    right_b = float(np.clip(lift - tilt, -math.pi / 2, math.pi / 2))
    left_a, right_a = 1.0 - max(yaw, 0.0), 1.0 - max(-yaw, 0.0)  # yaw up: the right flipper harder
    return np.array([left_a, FREQUENCY, 0.0, left_b, right_a, FREQUENCY, 0.0, right_b])


def attitude_controller(target: np.ndarray, righting: bool = False):
    """PD on the body-frame attitude error to ``target``: ``policy(state, t) -> command``; with
    ``righting``, plus a feedforward of the righting moment at the current roll (so that a held roll away
    from level has no steady-state error)."""
    def policy(x: np.ndarray, t: int) -> np.ndarray:
        e = attitude_error(x, target)
        torque = [1.3 * e[0] - 1.0 * x[0], 1.3 * e[1] - 1.0 * x[1], 1.5 * e[2] - 1.5 * x[2]]
        if righting:
            hold = RIGHTING * math.sin(x[3]) / ROLL_AUTHORITY
            torque[0] += math.asin(float(np.clip(hold, -1.0, 1.0))) / (math.pi / 2)
        return body_command(np.array(torque))
    return policy


ROLL_AUTHORITY = 0.39
"""Roll torque of both flippers at full flapping with opposite offsets of pi/2, N m (about 2 x 1.16 N x
0.162 m, see sim.steady)."""
RIGHTING = 16.79 * 9.81 * 0.0015
"""The source's righting moment per unit sin(roll), N m (weight times buoyancy height)."""
ROLL_DAMPING = 0.3
"""The source's linear roll damping, N m s/rad."""


RIGHTING_FEEDFORWARD = True


def yaw_controller(target: float):
    """Turn toward yaw ``target`` by flapping one flipper only (the other still), PD."""
    def policy(x: np.ndarray, t: int) -> np.ndarray:
        error = math.remainder(target - x[5], 2 * math.pi)
        turn = float(np.clip(1.5 * error - 1.5 * x[2], -1.0, 1.0))  # > 0: increase yaw
        return np.array([max(-turn, 0.0), FREQUENCY, 0.0, 0.0, max(turn, 0.0), FREQUENCY, 0.0, 0.0])
    return policy


def rate_controller(rate: float):
    """Hold the roll rate ``rate`` (rad/s): feedforward of the damping and the righting moment, feedback
    of the rate error; pitch and yaw held near 0 (world) by PD laws."""
    def policy(x: np.ndarray, t: int) -> np.ndarray:
        torque = ROLL_DAMPING * rate + RIGHTING * math.sin(x[3]) + 0.25 * (rate - x[0])
        roll = math.asin(float(np.clip(torque / ROLL_AUTHORITY, -1.0, 1.0))) / (math.pi / 2)
        e = attitude_error(x, rotation(x[3], 0.0, 0.0))  # pitch and yaw errors, in the body frame
        return body_command(np.array([roll, 1.0 * e[1] - 0.8 * x[1], 1.0 * e[2] - 1.0 * x[2]]))
    return policy


def controller(task: Task, state_space: StateSpace):
    """The hand-written policy for ``task``: ``policy(state, t) -> command``."""
    target = task.target
    if task.kind == "rate":
        return rate_controller(target["roll_rate"])
    roll, yaw = target.get("roll", 0.0), target.get("yaw", 0.0)
    final = attitude_controller(rotation(roll, target.get("pitch", 0.0), yaw), righting=RIGHTING_FEEDFORWARD)
    if yaw == 0.0:
        return final
    turn = yaw_controller(yaw)
    if roll == 0.0:
        return turn

    if abs(roll) < math.pi / 2 + 0.1:
        def sequence(x: np.ndarray, t: int) -> np.ndarray:  # the U-turn flat first, then the roll
            done = abs(math.remainder(yaw - x[5], 2 * math.pi)) < 0.35 or abs(x[3]) > 0.5
            return final(x, t) if done else turn(x, t)

        return sequence

    upside_down = attitude_controller(rotation(roll, target.get("pitch", 0.0), yaw))  # no feedforward:
    # near a roll of pi the righting moment is small, and the feedforward's lag costs more than it gives

    def half_roll(x: np.ndarray, t: int) -> np.ndarray:
        # the U-turn until the yaw is within 1.2 rad (its rate carries it on), then full roll torque while
        # the roll is more than 0.8 rad away, then the attitude PD law
        turning = abs(math.remainder(yaw - x[5], 2 * math.pi)) > 1.2 and abs(x[3]) < 0.5
        if turning:
            return turn(x, t)
        if abs(math.remainder(roll - x[3], 2 * math.pi)) > 0.8:
            direction = math.copysign(1.0, math.remainder(roll - x[3], 2 * math.pi))
            return body_command(np.array([direction, 0.0, 0.0]))
        return upside_down(x, t)

    return half_roll
