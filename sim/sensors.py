"""The swimmer's sensors and the learner's state vector (defined here, once).

Sensors (as on Aqua): an IMU giving orientation (roll, pitch, yaw) and body-frame angular rates, a
pressure sensor giving depth, and flipper encoders. Optionally (not on Aqua, common on other underwater
robots) a Doppler velocity log giving the body-frame linear velocity. Each reading gets Gaussian noise and
the whole observation a latency, both configurable in :class:`SensorConfig`.

The learner's state (:func:`swimmer_state_space`) is the body state :data:`BODY_STATE`, then one encoder
angle per active flipper, as in the paper ("an IMU, a pressure sensor ... and motor encoders to determine leg
positions. The data from these sensors forms the state-space"):

====  ============  ======  ==========================================================
 idx  name          unit    meaning
====  ============  ======  ==========================================================
 0    roll_rate     rad/s   gyro, body x (forward)
 1    pitch_rate    rad/s   gyro, body y (left)
 2    yaw_rate      rad/s   gyro, body z (up)
 3    roll          rad     angle, ZYX Euler, unwrapped over the episode
 4    pitch         rad     angle, ZYX Euler
 5    yaw           rad     angle, ZYX Euler, unwrapped, 0 at reset
 6    depth         m       below the surface, from pressure
 7..  <f>_encoder   rad     flipper f's hinge angle, one per active flipper, model order
 ..   <f>_phase     rad     flipper f's PLC oscillator phase (an angle, unwrapped), one per active flipper
 ..   surge_velocity m/s    velocity log, body x (only with ``velocity=True``)
 ..   sway_velocity  m/s    velocity log, body y
 ..   heave_velocity m/s    velocity log, body z
====  ============  ======  ==========================================================

Entries 3, 4, 5 are angles (a learner feeds them to its models as sin/cos). Roll and yaw are unwrapped
using every physics step of the period, so a 180 degree target is not split by a wrap-around and a
corkscrew's roll grows continuously.

The encoders matter to the dynamics: each command's sinusoid starts afresh (``sim.plc``), so the servo
first swings each flipper from where the previous period left it, and that swing's reaction turns the body.
Without the encoders that is hidden state: on random-command episodes a GP fitted to 300 transitions
without them leaves about twice the held-out error in the rate and angle changes (RMSE 0.31-0.77 of each
rate difference's spread against 0.17-0.31 with them, 0.57-0.71 against 0.36-0.50 for the angles;
``python bench/model_error.py``). ``SwimmerConfig(encoders_in_state=False)`` gives the body state only.

The body's linear velocity is hidden state too: it builds up over seconds of flapping and changes how the
flippers turn the body, so a GP on the paper's state misses part of the yaw dynamics once the swimmer
gathers speed (on the U-turn's hold, a one-step bias of about 1 degree/s per second that the rollouts
never see). ``SwimmerConfig(velocity_in_state=True)`` appends the velocity log's three readings.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.errors import ConfigError
from sim.interface import StateSpace

BODY_STATE = StateSpace(
    names=("roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "yaw", "depth"),
    units=("rad/s", "rad/s", "rad/s", "rad", "rad", "rad", "m"),
    angle_indices=(3, 4, 5),
)
"""The body part of the swimmer's learner state, entries 0-6 (see the module docstring)."""

BODY_RATES: tuple[str, ...] = BODY_STATE.names[:3]
"""The body's angular rates (rad/s, body frame): ``roll_rate, pitch_rate, yaw_rate``."""


VELOCITY_NAMES: tuple[str, ...] = ("surge_velocity", "sway_velocity", "heave_velocity")
"""State and sensor entry names of the velocity log's readings (body x, y, z; m/s)."""


def encoder_name(flipper: str) -> str:
    """State and sensor entry name of a flipper's encoder angle (``"back_left_encoder"``)."""
    return f"{flipper}_encoder"


def phase_name(flipper: str) -> str:
    """State entry name of a flipper's PLC oscillator phase (``"back_left_phase"``)."""
    return f"{flipper}_phase"


def swimmer_state_space(
    flippers: Sequence[str], *, encoders: bool = True, phases: bool = True, velocity: bool = False
) -> StateSpace:
    """The learner's state of a swimmer whose commands drive ``flippers`` (in model order).

    Args:
        flippers: the active flippers, in model order.
        encoders: append one encoder angle per active flipper (rad, not an angle entry: a hinge angle
            within ±(pi/2 + 1) never wraps); False: no encoders.
        phases: then append one PLC oscillator phase per active flipper (rad, an angle entry, unwrapped:
            the command's oscillation continues from it, ``sim.plc``); False: none (the state is then not
            Markov in the flippers' motion).
        velocity: then append the velocity log's :data:`VELOCITY_NAMES` (m/s).

    Returns:
        ``BODY_STATE`` (7 entries), then ``<flipper>_encoder`` for each flipper when ``encoders``, then
        ``<flipper>_phase`` when ``phases``, then the three velocities when ``velocity``.
    """
    if not encoders and not phases and not velocity:
        return BODY_STATE
    enc = tuple(encoder_name(f) for f in flippers) if encoders else ()
    pha = tuple(phase_name(f) for f in flippers) if phases else ()
    vel = VELOCITY_NAMES if velocity else ()
    first_phase = BODY_STATE.dim + len(enc)
    return StateSpace(
        names=BODY_STATE.names + enc + pha + vel,
        units=BODY_STATE.units + ("rad",) * (len(enc) + len(pha)) + ("m/s",) * len(vel),
        angle_indices=BODY_STATE.angle_indices + tuple(range(first_phase, first_phase + len(pha))),
    )


def kinematic_means(
    state_space: StateSpace, command_dim: int, period: float
) -> tuple[list[tuple[int, list[float]]], list[tuple[int, int, int, str, float]]]:
    """The attitude angles' prior mean over a control period ``T`` from the rigid body's kinematics at zero
    pitch, as the options ``dynamics_models.GPDynamicsModel(linear_mean=..., product_mean=...)``:
    ``roll`` by ``T p``, ``pitch`` by ``T (q cos(roll) - r sin(roll))``, ``yaw`` by ``T (q sin(roll) +
    r cos(roll))`` (``p, q, r`` the body rates at the start of the period). Upside down (roll 180 deg) a
    body yaw rate turns the heading the other way and a body pitch rate pitches the nose the other way.

    Args:
        state_space: the learner's state (:func:`swimmer_state_space`: the body rates and the angles).
        command_dim: the number of command entries ``F``.
        period: the control period ``T``, seconds.

    Returns:
        ``(linear_mean, product_mean)``: roll's linear term, and pitch's and yaw's product terms.
    """
    names = list(state_space.names)
    need = [n for n in (*BODY_RATES, "roll", "pitch", "yaw") if n not in names]
    if need:
        raise ConfigError(f"kinematic_means: the state has no {need} ({names})")
    p, q, r, roll = (names.index(n) for n in (*BODY_RATES, "roll"))
    T = float(period)
    a = [0.0] * (len(names) + int(command_dim))
    a[p] = T
    pitch, yaw = names.index("pitch"), names.index("yaw")
    products = [(pitch, q, roll, "cos", T), (pitch, r, roll, "sin", -T),
                (yaw, q, roll, "sin", T), (yaw, r, roll, "cos", T)]
    return [(names.index("roll"), a)], products


def angle_rate_means(
    state_space: StateSpace, command_dim: int, angles: Sequence[str], period: float
) -> list[tuple[int, list[float]]]:
    """A linear prior mean for attitude angles, as the option
    ``dynamics_models.GPDynamicsModel(linear_mean=...)``: over a control period ``T`` the angle changes by
    about ``T`` times its own body rate (``roll`` by ``T roll_rate``; exact for roll at zero pitch, for
    pitch and yaw near level flight: the Euler-angle rates mix the body rates with the attitude).

    Args:
        state_space: the learner's state (:func:`swimmer_state_space`).
        command_dim: the number of command entries ``F``.
        angles: some of ``roll``, ``pitch``, ``yaw``.
        period: the control period ``T``, seconds.

    Returns:
        ``(angle state index, S + F coefficients over (x, u))`` per angle: ``T`` on its rate, 0 elsewhere.
    """
    names = list(state_space.names)
    out = []
    for angle in angles:
        rate = f"{angle}_rate"
        if angle not in names or rate not in names:
            raise ConfigError(f"angle_rate_means: {angle!r} needs {angle!r} and {rate!r} in {names}")
        a = [0.0] * (len(names) + int(command_dim))
        a[names.index(rate)] = float(period)
        out.append((names.index(angle), a))
    return out


@dataclass(frozen=True)
class SensorConfig:
    """Noise, slow errors and latency of the swimmer's sensors.

    Each reading is the true value, plus white noise (``*_noise``), plus a slowly varying error that is
    the same from period to period (:class:`SensorErrors`): a gyro bias, drawn per episode and drifting as a
    random walk, and the attitude estimator's error (roll and pitch: a Gauss-Markov error, as an estimator
    that levels on gravity has; yaw: a random walk, as an estimator without a heading reference has). These
    slow errors are hidden state for a learner (they are not in the state vector). The whole observation is
    ``latency`` old.

    Args:
        orientation_noise: standard deviation of roll, pitch and yaw, radians.
        gyro_noise: standard deviation of each angular rate, rad/s.
        depth_noise: standard deviation of depth, metres.
        encoder_noise: standard deviation of each flipper encoder, radians.
        latency: age of every reading when it is returned, seconds (at most one control period).
        velocity_noise: standard deviation of each velocity-log reading, m/s.
        gyro_bias_std: standard deviation of each gyro axis's bias at the start of an episode, rad/s.
        gyro_bias_walk: random walk of the gyro bias, rad/s per square-root second.
        attitude_error_std: stationary standard deviation of the roll and pitch estimates' error, radians.
        attitude_error_time: correlation time of that error, seconds.
        yaw_drift: random walk of the yaw estimate's error, radians per square-root second.
    """

    orientation_noise: float = 0.01
    gyro_noise: float = 0.01
    depth_noise: float = 0.01
    encoder_noise: float = 0.002
    latency: float = 0.0
    velocity_noise: float = 0.01
    gyro_bias_std: float = 0.002
    gyro_bias_walk: float = 0.0002
    attitude_error_std: float = 0.005
    attitude_error_time: float = 10.0
    yaw_drift: float = 0.001

    def __post_init__(self) -> None:
        for name in ("orientation_noise", "gyro_noise", "depth_noise", "encoder_noise", "latency",
                     "velocity_noise", "gyro_bias_std", "gyro_bias_walk", "attitude_error_std", "yaw_drift"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"SensorConfig.{name} = {value!r}; it must be finite and >= 0")
        if not np.isfinite(self.attitude_error_time) or self.attitude_error_time <= 0:
            raise ConfigError(
                f"SensorConfig.attitude_error_time = {self.attitude_error_time!r}; it must be finite and "
                "> 0 s"
            )

    def state_noise(self, n_encoders: int = 0, velocity: bool = False, n_phases: int = 0) -> np.ndarray:
        """Per-entry white-noise standard deviation of the learner's state, shape
        `7 + n_encoders + n_phases (+ 3)`.

        Args:
            n_encoders: encoder entries after :data:`BODY_STATE` (0: the body state alone).
            velocity: the three velocity-log entries follow.
            n_phases: oscillator-phase entries after the encoders (the controller's own, noise-free).
        """
        g, o = self.gyro_noise, self.orientation_noise
        vel = [self.velocity_noise] * len(VELOCITY_NAMES) if velocity else []
        return np.array(
            [g, g, g, o, o, o, self.depth_noise]
            + [self.encoder_noise] * int(n_encoders)
            + [0.0] * int(n_phases)
            + vel
        )

    def initial_error_std(self) -> np.ndarray:
        """Standard deviation of the slow errors of the body state at reset, shape `7`."""
        b, a = self.gyro_bias_std, self.attitude_error_std
        return np.array([b, b, b, a, a, 0.0, 0.0])


class SensorErrors:
    """The slow errors of one episode's body-state readings (:class:`SensorConfig`), shape `7`.

    Args:
        config: their sizes.
    """

    def __init__(self, config: SensorConfig) -> None:
        self.config = config
        self.value = np.zeros(BODY_STATE.dim)
        self._rng = np.random.default_rng()

    def reset(self, rng: np.random.Generator) -> None:
        """Draw the errors at the start of an episode (the gyro bias and the attitude error)."""
        self._rng = rng
        self.value = self.config.initial_error_std() * rng.normal(size=BODY_STATE.dim)

    def advance(self, seconds: float) -> np.ndarray:
        """Let the errors evolve for ``seconds``; returns them (gyro bias rad/s x3, roll, pitch, yaw
        errors rad, depth 0)."""
        c = self.config
        xi = self._rng.normal(size=6)
        root = np.sqrt(seconds)
        self.value[0:3] += c.gyro_bias_walk * root * xi[0:3]
        keep = np.exp(-seconds / c.attitude_error_time)
        self.value[3:5] = self.value[3:5] * keep + c.attitude_error_std * np.sqrt(1 - keep**2) * xi[3:5]
        self.value[5] += c.yaw_drift * root * xi[5]
        return self.value


def quat_to_euler(quat: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw) of unit quaternions.

    Args:
        quat: `... x 4` quaternions ``(w, x, y, z)``, body-to-world.

    Returns:
        `... x 3` angles, radians: roll and yaw in ``(-pi, pi]``, pitch in ``[-pi/2, pi/2]``.
    """
    w, x, y, z = np.moveaxis(quat, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of ZYX Euler angles in radians (inverse of :func:`quat_to_euler`)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def unwrap_continuing(angles: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """Unwrap a sequence of angles so it continues from ``previous`` without 2 pi jumps.

    Args:
        angles: `n x k` wrapped angles, radians, in time order.
        previous: `k` unwrapped angles just before ``angles[0]`` (None: start fresh).

    Returns:
        `n x k` unwrapped angles.
    """
    if previous is None:
        return np.unwrap(angles, axis=0)
    joined = np.concatenate([previous[None, :], angles], axis=0)
    # Unwrap the differences only, anchored at the (already unwrapped) previous value.
    steps = np.diff(joined, axis=0)
    steps = (steps + np.pi) % (2 * np.pi) - np.pi
    return previous[None, :] + np.cumsum(steps, axis=0)
