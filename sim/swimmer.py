"""The MuJoCo swimmer: model building from :class:`HydroParams`, and the simulated robot.

Physics, task and observation are separate: this module holds the physics (model, one control period of
simulation) and the :class:`SwimmerRobot` that exposes it through :class:`sim.interface.Robot`; sensors
are in :mod:`sim.sensors`, tasks in :mod:`sim.tasks`.

How the hydrodynamics enter the model (everything runs natively inside MuJoCo; Python only prepares one
control period's controls and reads the result):

- **Quadratic drag** (body): MuJoCo's inertia-box fluid model. It applies ``-2 rho r_j r_k |v_i| v_i``
  per body axis for the box ``2r`` equivalent to the body's inertia, i.e. drag coefficient 1 on that box.
  The hull's inertia is set so that its equivalent box has, on each face, ``2 rho r_j r_k =
  0.5 rho Cd_i A_i`` with ``A_i`` the real face area (0.64 x 0.21 x 0.12 m). Rotational quadratic drag
  follows from the same box (about 0.03 / 1.3 / 0.65 N m s^2 at the defaults).
- **Mass and inertia**: the hull carries as much of the 16.4 kg as its drag box allows; the rest sits in
  the buoyancy body. Whatever rigid inertia the drag box does not give, plus the added inertia, is
  free-joint armature about the body axes (part of the mass matrix: no explicit added-mass instability).
- **Added mass** (translational): free-joint armature. MuJoCo's free-joint translation is in world
  axes, so the body-frame added-mass tensor ``R diag(m_a) R^T`` is projected on its diagonal and refreshed
  at every control period (exact when the body axes are aligned with the world's; off-diagonal terms
  are dropped).
- **Linear damping**: surge/sway/heave by site actuators with force ``d (v_current - v)`` in body axes;
  roll/pitch/yaw by free-joint damping (implicit in MuJoCo's integrators).
- **Buoyancy**: ``gravcomp`` on a small body at the centre of buoyancy, lifting weight + net buoyancy;
  its height above the centre of gravity gives the righting moment.
- **Flippers**: hinge joints tracked by position servos (gain, damping, torque limit) at the 1 ms physics
  step; plate drag by the inertia-box fluid model on each flipper; **thrust** by the average-thrust model
  of REFERENCE section 2, ``T = gain_i * thrust_gain * A^ea * f^ef`` along the flipper's mean direction
  ``(cos b, 0, sin b)`` at the hip, through actuators with first-order dynamics (the thrust lag). MuJoCo's
  fluid model is not the thrust source (it predicts no or backward net thrust for oscillating fins).
- **Current**: MuJoCo's ``wind`` (fluid velocity seen by the drag model) and the damping actuators'
  reference velocity (projected into body axes once per period).

Inactive flippers have no joint and no body: they are plates welded to the hull at their hold angle (their
mass joins the hull's; their drag is part of the hull's drag coefficients).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # headless offscreen rendering (sim.render); must precede the import
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

from sim.errors import ConfigError, SimulationDivergedError
from sim.hydro import FLIPPERS, HydroParams
from sim.interface import CommandSpace, Robot, StateSpace
from sim.plc import check_command, plc_command_space, servo_targets, validate_flippers
from sim.sensors import (
    BODY_STATE,
    VELOCITY_NAMES,
    SensorConfig,
    encoder_name,
    euler_to_quat,
    quat_to_euler,
    swimmer_state_space,
    unwrap_continuing,
)
from sim.tasks import START_DEPTH

MODEL_DIR = Path(__file__).parent / "models" / "aqua"
SCENE_XML = MODEL_DIR / "scene.xml"

GRAVITY = 9.81
HULL_SIZE = (0.64, 0.21, 0.12)
"""Hull box, metres (length x width x height)."""
HULL_MASS = 16.4
"""Shell plus hips, kg (flippers, 0.065 kg each, are their own bodies)."""
HULL_RIGID_INERTIA = (0.080, 0.579, 0.620)
"""Rigid inertia of the hull about its centre of gravity, kg m^2 (uniform 16.4 kg box, REFERENCE 1)."""
FLIPPER_MASS = 0.065
FLIPPER_PLATE = (0.16, 0.05, 0.003)
"""Flipper plate, metres (length x chord x thickness); its centre is 0.088 m behind the hinge."""
BUOYANCY_BODY_MIN_MASS = 0.05

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def control_steps(control_period: float, timestep: float) -> int:
    """Number of physics steps in one control period; raises unless it is a whole number.

    Args:
        control_period: seconds between commands.
        timestep: physics step, seconds.
    """
    if control_period <= 0 or timestep <= 0:
        raise ConfigError(f"control period ({control_period} s) and timestep ({timestep} s) must be positive")
    n = round(control_period / timestep)
    if n < 1 or abs(n * timestep - control_period) > 1e-9 * max(1.0, control_period):
        raise ConfigError(
            f"control period {control_period} s is not a whole number of physics steps of {timestep} s "
            f"(it is {control_period / timestep:.4f} steps); choose a period that is a multiple of the step"
        )
    return n


@dataclass(frozen=True)
class SwimmerConfig:
    """What is configuration (not physics) about a swimmer.

    Args:
        active_flippers: flippers the commands drive (default: the two back ones, as in the paper).
        inactive_angle: hold angle of the other flippers, radians (0 = pointing straight back).
        control_period: seconds each command holds (paper: 1 s).
        timestep: physics step, seconds (1 ms: the servo loop runs at 1 kHz).
        integrator: MuJoCo integrator. ``"euler"`` is the default: added mass is in the mass matrix and
            damping is implicit, so it is stable, and it is about 1.7x faster than ``"implicitfast"``
            (which also differentiates the fluid forces).
        start_depth: depth of every episode's start, metres.
        initial_attitude_std: standard deviation of the initial roll and pitch, radians (yaw starts at 0).
        initial_rate_std: standard deviation of the initial angular rates, rad/s.
        encoders_in_state: the learner's state ends with the active flippers' encoder angles (the paper's
            state, ``sim.sensors.swimmer_state_space``); False: roll/pitch/yaw rates, angles and depth only.
        velocity_in_state: the learner's state then ends with the body-frame surge, sway and heave velocity
            of a velocity log (``sim.sensors.VELOCITY_NAMES``, m/s; not on Aqua, so not the paper's state).
    """

    active_flippers: tuple[str, ...] = ("back_left", "back_right")
    inactive_angle: float = 0.0
    control_period: float = 1.0
    timestep: float = 0.001
    integrator: Literal["euler", "implicitfast"] = "euler"
    start_depth: float = START_DEPTH
    initial_attitude_std: float = 0.02
    initial_rate_std: float = 0.02
    encoders_in_state: bool = True
    velocity_in_state: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "active_flippers", validate_flippers(self.active_flippers))
        if self.integrator not in ("euler", "implicitfast"):
            raise ConfigError(f"integrator {self.integrator!r}; valid: 'euler', 'implicitfast'")
        control_steps(self.control_period, self.timestep)
        if not -np.pi <= self.inactive_angle <= np.pi:
            raise ConfigError(f"inactive_angle {self.inactive_angle} rad outside [-pi, pi]")
        if self.start_depth <= 0.5:
            raise ConfigError(f"start_depth {self.start_depth} m: must be deeper than 0.5 m")

    @property
    def steps_per_period(self) -> int:
        """Physics steps per control period."""
        return control_steps(self.control_period, self.timestep)


def _drag_box_half_sizes(hydro: HydroParams) -> np.ndarray:
    """Half-sizes ``r`` of the box whose MuJoCo inertia-box drag matches the hull's drag coefficients."""
    rho = hydro.water_density
    length, width, height = HULL_SIZE
    coef = np.array([hydro.drag_coef_surge, hydro.drag_coef_sway, hydro.drag_coef_heave])
    area = np.array([width * height, length * height, length * width])
    p = 0.5 * rho * coef * area / (2 * rho)  # p_i = r_j * r_k
    rx = np.sqrt(p[1] * p[2] / p[0])
    return np.array([rx, p[2] / rx, p[1] / rx])


def _box_inertia(mass: float, half: np.ndarray) -> np.ndarray:
    a2 = (2 * half) ** 2
    return mass / 12.0 * np.array([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])


@dataclass
class MassLayout:
    """How the robot's mass and inertia are split between bodies and armature (for inspection/tests)."""

    hull_mass: float
    hull_inertia: np.ndarray
    hull_com: np.ndarray
    drag_half_sizes: np.ndarray
    buoyancy_mass: float
    buoyancy_pos: np.ndarray
    angular_armature: np.ndarray
    total_mass: float
    buoyancy_force: float


HIP_POSITIONS: dict[str, tuple[float, float, float]] = {
    "front_left": (0.254, 0.162, 0.0),
    "front_right": (0.254, -0.162, 0.0),
    "middle_left": (0.0, 0.212, 0.0),
    "middle_right": (0.0, -0.212, 0.0),
    "back_left": (-0.254, 0.162, 0.0),
    "back_right": (-0.254, -0.162, 0.0),
}
"""Hinge positions in the hull frame, metres (REFERENCE section 1)."""


def _plate_centre(flipper: str, angle: float) -> np.ndarray:
    """Centre of a flipper plate at hinge ``angle`` (rad, tip down positive), hull frame, metres."""
    hip = np.array(HIP_POSITIONS[flipper])
    return hip + 0.088 * np.array([-np.cos(angle), 0.0, -np.sin(angle)])


def mass_layout(hydro: HydroParams, config: SwimmerConfig | None = None) -> MassLayout:
    """Compute the mass split described in the module docstring.

    Active flippers are bodies of their own (counted at angle 0 for the centre of gravity); inactive
    flippers are welded plates whose mass joins the hull.
    """
    config = config or SwimmerConfig()
    inactive = [f for f in FLIPPERS if f not in config.active_flippers]
    half = _drag_box_half_sizes(hydro)
    unit = _box_inertia(1.0, half)
    plates = np.array([_plate_centre(f, config.inactive_angle) for f in inactive]).reshape(-1, 3)
    plate_inertia = FLIPPER_MASS * np.array(
        [
            np.sum(plates[:, 1] ** 2 + plates[:, 2] ** 2),
            np.sum(plates[:, 0] ** 2 + plates[:, 2] ** 2),
            np.sum(plates[:, 0] ** 2 + plates[:, 1] ** 2),
        ]
    )
    needed = (
        np.array(HULL_RIGID_INERTIA)
        + plate_inertia
        + np.array([hydro.added_inertia_roll, hydro.added_inertia_pitch, hydro.added_inertia_yaw])
    )
    drag_mass = float(min(HULL_MASS - BUOYANCY_BODY_MIN_MASS, np.min(needed / unit)))
    hull_inertia = _box_inertia(drag_mass, half)
    buoy_mass = HULL_MASS - drag_mass
    hull_mass = drag_mass + len(inactive) * FLIPPER_MASS
    total = HULL_MASS + len(FLIPPERS) * FLIPPER_MASS
    active_plates = np.array([_plate_centre(f, 0.0) for f in config.active_flippers])
    first_moment = FLIPPER_MASS * (plates.sum(axis=0) + active_plates.sum(axis=0))
    cg = first_moment / total  # hull's own drag-box mass sits at the origin
    h = hydro.buoyancy_height
    buoy_pos = np.array([cg[0], 0.0, cg[2] + h])
    # Hull centre of mass: drag-box mass at the origin, welded plates at theirs, then shifted so the
    # whole robot's centre of gravity sits directly below the buoyancy body by h.
    hull_com = (FLIPPER_MASS * plates.sum(axis=0)) / hull_mass if inactive else np.zeros(3)
    hull_com = hull_com - np.array([0.0, 0.0, buoy_mass * h / hull_mass])
    return MassLayout(
        hull_mass=hull_mass,
        hull_inertia=hull_inertia,
        hull_com=hull_com,
        drag_half_sizes=half,
        buoyancy_mass=buoy_mass,
        buoyancy_pos=buoy_pos,
        angular_armature=np.maximum(needed - hull_inertia, 0.0),
        total_mass=total,
        buoyancy_force=total * GRAVITY + hydro.net_buoyancy,
    )


def _flipper_quat(angle: float) -> list[float]:
    """Quaternion of a rotation by ``angle`` about -y (the flipper hinge axis)."""
    return [float(np.cos(angle / 2)), 0.0, float(-np.sin(angle / 2)), 0.0]


def build_model(hydro: HydroParams, config: SwimmerConfig) -> mujoco.MjModel:
    """Compile the swimmer's MuJoCo model for ``hydro`` and ``config``."""
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    active = set(config.active_flippers)
    hull = spec.body("aqua")
    for f in FLIPPERS:
        if f in active:
            continue
        # Inactive: no joint, no servo, no body: a welded plate on the hull (its mass is in the hull's).
        spec.delete(spec.actuator(f))
        spec.delete(spec.actuator(f"{f}_thrust_x"))
        spec.delete(spec.actuator(f"{f}_thrust_z"))
        spec.delete(spec.sensor(f"{f}_encoder"))
        spec.delete(spec.body(f"{f}_flipper"))
        hull.add_geom(
            name=f"{f}_plate",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[FLIPPER_PLATE[0] / 2, FLIPPER_PLATE[1] / 2, FLIPPER_PLATE[2] / 2],
            pos=_plate_centre(f, config.inactive_angle).tolist(),
            quat=_flipper_quat(config.inactive_angle),
            material="flipper",
            group=2,
            contype=0,
            conaffinity=0,
        )
    for key in list(spec.keys):
        spec.delete(key)

    layout = mass_layout(hydro, config)
    hull.explicitinertial = True
    hull.mass = layout.hull_mass
    hull.inertia = layout.hull_inertia.tolist()
    hull.ipos = layout.hull_com.tolist()
    buoy = spec.body("buoyancy")
    buoy.pos = layout.buoyancy_pos.tolist()
    buoy.explicitinertial = True
    buoy.mass = layout.buoyancy_mass
    buoy.gravcomp = layout.buoyancy_force / (layout.buoyancy_mass * GRAVITY)

    length, chord, thick = FLIPPER_PLATE
    half = np.array([length / 2, chord / 2 * hydro.flipper_drag_coef, thick / 2])
    for f in config.active_flippers:
        body = spec.body(f"{f}_flipper")
        body.explicitinertial = True
        body.mass = FLIPPER_MASS
        body.ipos = [-0.088, 0.0, 0.0]
        body.inertia = _box_inertia(FLIPPER_MASS, half).tolist()
    for f in config.active_flippers:
        act = spec.actuator(f)
        act.gainprm[0] = hydro.servo_gain
        act.biasprm[1] = -hydro.servo_gain
        act.biasprm[2] = -hydro.servo_damping
        act.forcerange = [-hydro.servo_torque_limit, hydro.servo_torque_limit]
    for f in config.active_flippers:
        for axis in ("x", "z"):
            spec.actuator(f"{f}_thrust_{axis}").dynprm[0] = hydro.thrust_lag
    for axis, d in zip(
        "xyz",
        (hydro.linear_damping_surge, hydro.linear_damping_sway, hydro.linear_damping_heave),
        strict=True,
    ):
        act = spec.actuator(f"damping_{axis}")
        act.gainprm[0] = d
        act.biasprm[2] = -d

    spec.option.density = hydro.water_density
    spec.option.wind = list(hydro.current)
    spec.option.timestep = config.timestep
    spec.option.integrator = (
        mujoco.mjtIntegrator.mjINT_EULER
        if config.integrator == "euler"
        else mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    )
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    model = spec.compile()
    root = model.joint("root").dofadr[0]
    model.dof_armature[root + 3 : root + 6] = layout.angular_armature
    model.dof_damping[root + 3 : root + 6] = [
        hydro.rot_damping_roll,
        hydro.rot_damping_pitch,
        hydro.rot_damping_yaw,
    ]
    model.dof_armature[root : root + 3] = [
        hydro.added_mass_surge,
        hydro.added_mass_sway,
        hydro.added_mass_heave,
    ]
    return model


@dataclass
class _Indices:
    root_qpos: int
    root_dof: int
    servo: np.ndarray
    thrust_x: np.ndarray
    thrust_z: np.ndarray
    damping: np.ndarray
    flipper_qpos: np.ndarray
    sensor_quat: slice
    sensor_gyro: slice
    sensor_pos: slice
    sensor_encoders: slice
    sensor_velocity: slice


def _indices(model: mujoco.MjModel, flippers: Sequence[str]) -> _Indices:
    def sens(name: str, n: int) -> slice:
        adr = model.sensor(name).adr[0]
        return slice(adr, adr + n)

    enc0 = model.sensor(f"{flippers[0]}_encoder").adr[0]
    return _Indices(
        root_qpos=model.joint("root").qposadr[0],
        root_dof=model.joint("root").dofadr[0],
        servo=np.array([model.actuator(f).id for f in flippers]),
        thrust_x=np.array([model.actuator(f"{f}_thrust_x").id for f in flippers]),
        thrust_z=np.array([model.actuator(f"{f}_thrust_z").id for f in flippers]),
        damping=np.array([model.actuator(f"damping_{a}").id for a in "xyz"]),
        flipper_qpos=np.array([model.joint(f).qposadr[0] for f in flippers]),
        sensor_quat=sens("orientation", 4),
        sensor_gyro=sens("angular_rate", 3),
        sensor_pos=sens("position", 3),
        sensor_encoders=slice(enc0, enc0 + len(flippers)),
        sensor_velocity=sens("velocity", 3),
    )


def thrust_magnitude(hydro: HydroParams, flippers: Sequence[str], command: np.ndarray) -> np.ndarray:
    """Average thrust of each active flipper for ``command``, newtons, shape `n_flippers`.

    ``T_i = thrust_scale_i * thrust_gain * A^ea * f^ef`` (zero unless ``A * f > 0``).
    """
    u = command.reshape(len(flippers), 4)
    amp, freq = u[:, 0], u[:, 1]
    scale = np.array([hydro.thrust_scale(f) for f in flippers])
    thrust = (
        scale
        * hydro.thrust_gain
        * amp**hydro.thrust_exponent_amplitude
        * freq**hydro.thrust_exponent_frequency
    )
    return np.where(amp * freq > 0, thrust, 0.0)


@dataclass
class _Period:
    """Everything one control period's rollout needs and returns."""

    controls: np.ndarray  # nstep x nu
    states: np.ndarray | None = None  # nstep x nstate
    sensordata: np.ndarray | None = None  # nstep x nsensor


class SwimmerRobot(Robot):
    """The simulated Aqua-like swimmer behind the robot interface.

    Args:
        hydro: hydrodynamic parameters (default: the source simulator's).
        sensors: sensor noise and latency.
        config: flippers, timing, start state.
        name: robot name recorded in logs (e.g. ``"source"``, ``"target:real"``).
        profile: the target profile this robot was built from, if any (recorded in logs).
    """

    def __init__(
        self,
        hydro: HydroParams | None = None,
        sensors: SensorConfig | None = None,
        config: SwimmerConfig | None = None,
        *,
        name: str = "source",
        profile: str | None = None,
    ) -> None:
        self.hydro = hydro or HydroParams()
        self.sensor_config = sensors or SensorConfig()
        self.config = config or SwimmerConfig()
        self.name = name
        self.profile = profile
        if self.sensor_config.latency > self.config.control_period:
            raise ConfigError(
                f"sensor latency {self.sensor_config.latency} s exceeds the control period "
                f"{self.config.control_period} s"
            )
        self.model = build_model(self.hydro, self.config)
        self.data = mujoco.MjData(self.model)
        self.flippers = self.config.active_flippers
        self._idx = _indices(self.model, self.flippers)
        encoders, velocity = self.config.encoders_in_state, self.config.velocity_in_state
        self.state_space: StateSpace = swimmer_state_space(
            self.flippers, encoders=encoders, velocity=velocity
        )
        self._n_enc = len(self.flippers) if encoders else 0
        self.command_space: CommandSpace = plc_command_space(self.flippers)
        self.control_period = self.config.control_period
        self._nstep = self.config.steps_per_period
        self._times = np.arange(self._nstep) * self.config.timestep
        self._latency_steps = round(self.sensor_config.latency / self.config.timestep)
        self._nstate = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self._state = np.zeros(self._nstate)
        self._rng = np.random.default_rng()
        self._velocity_rng = np.random.default_rng()
        self._angles: np.ndarray | None = None  # unwrapped true (roll, pitch, yaw)
        self._yaw0 = 0.0
        self._sensors: dict[str, float] = {}
        self._obs = np.zeros(self.state_space.dim)
        self._time = 0.0
        self._steps_taken = 0

    # ----------------------------------------------------------------------------------------- robot API
    def reset(self, seed: int | None = None, *, attitude: tuple[float, float] | None = None) -> np.ndarray:
        """Start an episode at the start depth, level up to a small random roll/pitch, yaw 0, at rest.

        Args:
            seed: fixes the initial perturbation and the sensor noise of the episode.
            attitude: ``(roll, pitch)`` in radians to start from instead of the random perturbation.
        """
        self._rng = np.random.default_rng(seed)
        # the velocity log's noise has a stream of its own: the other readings do not depend on it
        self._velocity_rng = np.random.default_rng(self._rng.bit_generator.seed_seq.spawn(1)[0])
        cfg = self.config
        mujoco.mj_resetData(self.model, self.data)
        roll, pitch = self._rng.normal(0.0, cfg.initial_attitude_std, 2)
        if attitude is not None:
            roll, pitch = attitude
        q = self._idx.root_qpos
        self.data.qpos[q : q + 3] = [0.0, 0.0, -cfg.start_depth]
        self.data.qpos[q + 3 : q + 7] = euler_to_quat(roll, pitch, 0.0)
        d = self._idx.root_dof
        self.data.qvel[d + 3 : d + 6] = self._rng.normal(0.0, cfg.initial_rate_std, 3)
        self.data.qpos[self._idx.flipper_qpos] = 0.0
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_getState(self.model, self.data, self._state, _STATE_SPEC)
        self._time = 0.0
        self._steps_taken = 0
        self._angles = None
        self.last_period_states = self._state[None, :].copy()
        sensordata = self.data.sensordata.copy()[None, :]
        self._finish(sensordata)
        return self._obs.copy()

    def step(self, command: np.ndarray) -> np.ndarray:
        """Hold ``command`` for one control period (validated: bounds, finiteness, names in the error)."""
        period = self._prepare(command)
        states, sensordata = mj_rollout.rollout(
            self.model, self.data, self._state[None, :], period.controls[None, :, :]
        )
        self._complete(period, states[0], sensordata[0])
        return self._obs.copy()

    def sensors(self) -> dict[str, float]:
        """Latest readings: the state entries plus flipper encoders (``<flipper>_encoder``, rad), and the
        velocity log's (``sim.sensors.VELOCITY_NAMES``, m/s) when it is in the state."""
        return dict(self._sensors)

    def metadata(self) -> dict[str, Any]:
        """Robot name, profile, flippers, timing, and every HydroParams / SensorConfig value."""
        meta: dict[str, Any] = {
            "robot": self.name,
            "profile": self.profile,
            "control_period": self.control_period,
            "active_flippers": ",".join(self.flippers),
        }
        meta.update({f"hydro.{k}": v for k, v in self.hydro.to_dict().items()})
        meta.update({f"sensor.{k}": v for k, v in dataclasses.asdict(self.sensor_config).items()})
        return meta

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean `S` and covariance `S x S` of the state returned by :meth:`reset` (noise included).

        Flippers start at 0 rad and the body at rest, so the encoder and velocity entries have mean 0 and
        their noise's variance.
        """
        cfg = self.config
        mean = np.zeros(self.state_space.dim)
        mean[6] = cfg.start_depth
        var = self.sensor_config.state_noise(self._n_enc, cfg.velocity_in_state) ** 2
        var[0:3] += cfg.initial_rate_std**2
        var[3:5] += cfg.initial_attitude_std**2
        return mean, np.diag(var)

    # --------------------------------------------------------------------------------------- extras
    @property
    def time(self) -> float:
        """Simulated seconds since reset."""
        return self._time

    def true_position(self) -> np.ndarray:
        """Ground-truth world position of the centre of gravity, metres (simulator only)."""
        q = self._idx.root_qpos
        return self._qpos()[q : q + 3].copy()

    def true_velocity(self) -> np.ndarray:
        """Ground-truth body-frame linear velocity, m/s (simulator only)."""
        qvel = self._qvel()
        d = self._idx.root_dof
        return self._rotation().T @ qvel[d : d + 3]

    def true_attitude(self) -> np.ndarray:
        """Ground-truth unwrapped (roll, pitch, yaw), radians, without noise or latency."""
        assert self._angles is not None
        return self._angles.copy()

    # ------------------------------------------------------------------------------------ internals
    def _qpos(self) -> np.ndarray:
        return self._state[1 : 1 + self.model.nq]

    def _qvel(self) -> np.ndarray:
        return self._state[1 + self.model.nq : 1 + self.model.nq + self.model.nv]

    def _rotation(self) -> np.ndarray:
        q = self._idx.root_qpos
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, self._qpos()[q + 3 : q + 7])
        return mat.reshape(3, 3)

    def _prepare(self, command: np.ndarray) -> _Period:
        """Validate the command and precompute the period's controls (and the added-mass projection)."""
        u = check_command(command, self.flippers)
        n_f = len(self.flippers)
        controls = np.zeros((self._nstep, self.model.nu))
        controls[:, self._idx.servo] = servo_targets(u, n_f, self._times)
        thrust = thrust_magnitude(self.hydro, self.flippers, u)
        offset = u.reshape(n_f, 4)[:, 3]
        controls[:, self._idx.thrust_x] = thrust * np.cos(offset)
        controls[:, self._idx.thrust_z] = thrust * np.sin(offset)
        rot = self._rotation()
        controls[:, self._idx.damping] = rot.T @ np.array(self.hydro.current)
        added = np.array(
            [self.hydro.added_mass_surge, self.hydro.added_mass_sway, self.hydro.added_mass_heave]
        )
        d = self._idx.root_dof
        self.model.dof_armature[d : d + 3] = np.einsum("ij,j,ij->i", rot, added, rot)
        return _Period(controls)

    def _complete(self, period: _Period, states: np.ndarray, sensordata: np.ndarray) -> None:
        if not np.all(np.isfinite(states[-1])):
            bad = int(np.argmax(~np.all(np.isfinite(states), axis=1)))
            raise SimulationDivergedError(
                f"{self.name}: physics diverged at t = {self._time + (bad + 1) * self.config.timestep:.3f} s "
                f"(period {self._steps_taken}, step {bad}); check HydroParams {self.hydro.to_dict()}"
            )
        self._state = states[-1].copy()
        self.last_period_states = states  # `nstep x nstate` physics states of the period (for rendering)
        self._time += self.control_period
        self._steps_taken += 1
        self._finish(sensordata)

    def _finish(self, sensordata: np.ndarray) -> None:
        """Turn a period's sensor trace (`n x nsensor`) into the noisy, delayed observation."""
        idx = self._idx
        euler = quat_to_euler(sensordata[:, idx.sensor_quat])
        if self._angles is None:
            unwrapped = euler
        else:
            unwrapped = unwrap_continuing(euler, self._angles)
        self._angles = unwrapped[-1].copy()
        k = max(0, len(sensordata) - 1 - self._latency_steps)
        true = np.concatenate(
            [sensordata[k, idx.sensor_gyro], unwrapped[k], [-sensordata[k, idx.sensor_pos][2]]]
        )
        noise = self._rng.normal(0.0, 1.0, BODY_STATE.dim) * self.sensor_config.state_noise()
        body = true + noise
        enc = sensordata[k, idx.sensor_encoders] + self._rng.normal(
            0.0, self.sensor_config.encoder_noise, len(self.flippers)
        )
        parts = [body, enc] if self._n_enc else [body]
        self._sensors = dict(zip(BODY_STATE.names, body.tolist(), strict=True))
        self._sensors.update({encoder_name(f): float(v) for f, v in zip(self.flippers, enc, strict=True)})
        if self.config.velocity_in_state:
            vel = sensordata[k, idx.sensor_velocity] + self._velocity_rng.normal(
                0.0, self.sensor_config.velocity_noise, len(VELOCITY_NAMES)
            )
            parts.append(vel)
            self._sensors.update(zip(VELOCITY_NAMES, vel.tolist(), strict=True))
        self._obs = np.concatenate(parts)


def step_batch(robots: Sequence[SwimmerRobot], commands: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Advance several swimmers by one control period in one native ``mujoco.rollout`` call.

    All robots must share flippers and timing (the same model size). Returns each robot's new state.
    """
    if len(robots) != len(commands):
        raise ConfigError(f"{len(robots)} robots but {len(commands)} commands")
    if not robots:
        return []
    nstep = {r._nstep for r in robots}
    flips = {r.flippers for r in robots}
    if len(nstep) != 1 or len(flips) != 1:
        raise ConfigError("step_batch needs robots with the same flippers and control period")
    periods = [r._prepare(u) for r, u in zip(robots, commands, strict=True)]
    states, sensordata = mj_rollout.rollout(
        [r.model for r in robots],
        robots[0].data,
        np.stack([r._state for r in robots]),
        np.stack([p.controls for p in periods]),
    )
    for i, (r, p) in enumerate(zip(robots, periods, strict=True)):
        r._complete(p, states[i], sensordata[i])
    return [r._obs.copy() for r in robots]


__all__ = [
    "MassLayout",
    "SwimmerConfig",
    "SwimmerRobot",
    "build_model",
    "control_steps",
    "mass_layout",
    "step_batch",
    "thrust_magnitude",
]
