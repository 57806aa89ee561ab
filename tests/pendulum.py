"""A torque-limited pendulum swing-up robot for learner tests (no MuJoCo).

The pendulum of pilcoV0.9's ``pendulum`` scenario: a uniform rod of mass ``m`` and length ``l`` on a
frictional hinge, driven by a bounded torque held for each control period. The learner state is
``(angular_velocity rad/s, angle rad)`` with the angle at index 1, ``0`` hanging down and ``pi`` upright.
The torque limit (2.5 N·m) is about half the rod's peak gravity torque ``m g l / 2`` (4.9 N·m), so it
must swing up by pumping: a bang-bang swing takes about 2 s. The default control period of 0.15 s (pilco
uses 0.1 s) lets a 20-period (3 s) episode hold swing-up and balance while keeping tests fast.
"""

from __future__ import annotations

import numpy as np

from sim.interface import CommandSpace, Robot, StateSpace

PENDULUM_STATE = StateSpace(names=("angular_velocity", "angle"), units=("rad/s", "rad"), angle_indices=(1,))


class PendulumRobot(Robot):
    """Torque-limited rod pendulum integrated with RK4.

    Args:
        control_period: seconds each torque is held (default 0.15).
        max_torque: torque bound in N·m (commands lie in ``[-max_torque, max_torque]``).
        mass: rod mass in kg.
        length: rod length in m.
        friction: hinge viscous friction in N·m·s/rad.
        gravity: in m/s².
        init_std: standard deviation of the initial state (both entries; rad/s and rad).
        noise_std: standard deviation of per-period Gaussian process noise added to the state.
        substeps: RK4 steps per control period.
    """

    name = "pendulum"

    def __init__(
        self,
        *,
        control_period: float = 0.15,
        max_torque: float = 2.5,
        mass: float = 1.0,
        length: float = 1.0,
        friction: float = 0.01,
        gravity: float = 9.82,
        init_std: float = 0.05,
        noise_std: float = 0.0,
        substeps: int = 10,
    ) -> None:
        self.state_space = PENDULUM_STATE
        self.command_space = CommandSpace(
            names=("torque",), low=np.array([-max_torque]), high=np.array([max_torque])
        )
        self.control_period = control_period
        self.mass, self.length, self.friction, self.gravity = mass, length, friction, gravity
        self.init_std, self.noise_std, self.substeps = init_std, noise_std, substeps
        self._rng = np.random.default_rng(0)
        self._x = np.zeros(2)

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean `2` and covariance `2 x 2` of :meth:`reset`'s state."""
        return np.zeros(2), np.eye(2) * self.init_std**2

    def _deriv(self, x: np.ndarray, u: float) -> np.ndarray:
        w, th = x
        m, l = self.mass, self.length
        dw = (u - self.friction * w - m * self.gravity * l * np.sin(th) / 2.0) / (m * l**2 / 3.0)
        return np.array([dw, w])

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Draw the initial state from ``N(0, init_std² I)``; ``seed`` fixes it and the noise."""
        self._rng = np.random.default_rng(seed)
        self._x = self._rng.normal(0.0, self.init_std, size=2)
        return self._x.copy()

    def step(self, command: np.ndarray) -> np.ndarray:
        """Hold torque ``command[0]`` (N·m) for one control period; return the new state."""
        u = float(np.clip(command[0], self.command_space.low[0], self.command_space.high[0]))
        h = self.control_period / self.substeps
        x = self._x
        for _ in range(self.substeps):
            k1 = self._deriv(x, u)
            k2 = self._deriv(x + 0.5 * h * k1, u)
            k3 = self._deriv(x + 0.5 * h * k2, u)
            k4 = self._deriv(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if self.noise_std > 0:
            x = x + self._rng.normal(0.0, self.noise_std, size=2)
        self._x = x
        return x.copy()

    def metadata(self) -> dict:
        """Robot facts for episode logs."""
        return {**super().metadata(), "max_torque": float(self.command_space.high[0])}


class SwingUpTask:
    """Loss specification for the swing-up: angle ``pi``, tip-distance width 0.5 (as pilcoV0.9)."""

    number = 0
    name = "swing_up"
    width = 0.5

    def loss_target(self, state_space: StateSpace) -> np.ndarray:
        """`S` target: upright angle, any angular velocity."""
        z = np.zeros(state_space.dim)
        z[state_space.index("angle")] = np.pi
        return z

    def loss_weights(self, state_space: StateSpace) -> np.ndarray:
        """`S` weights: only the angle counts (through its sin/cos, i.e. the rod tip position)."""
        w = np.zeros(state_space.dim)
        w[state_space.index("angle")] = 1.0
        return w
