"""The MuJoCo swimmer: model building from :class:`HydroParams`, and the simulated robot.

Physics, task and observation are separate: this module holds the physics (model, one control period of
simulation) and the :class:`SwimmerRobot` that exposes it through :class:`sim.interface.Robot`; sensors
are in :mod:`sim.sensors`, tasks in :mod:`sim.tasks`.

Everything runs natively inside MuJoCo: Python prepares one control period's servo controls (and the
water's gust for the period) and reads the result. The water is the passive-force plugin
``swimgait.hydrodynamics`` (:mod:`sim.hydro_plugin`; equations in ``sim/models/aqua/README.md``):

- **Rigid body**: hull 16.4 kg with a uniform box's inertia, its centre of gravity ballasted
  ``buoyancy_height`` below the hull's volume centre (and ``cg_offset_x`` ahead of it); flippers 0.065 kg.
- **Added mass and inertia**: free-joint armature (in the mass matrix: no explicit added-mass
  instability). Rotational armature is about the body axes (exact); MuJoCo's free-joint translation is in
  world axes, so the body-frame tensor ``R diag(m_a) R^T`` is projected on its diagonal at every control
  period (exact when the body axes are aligned with the world's). The Coriolis-centripetal added-mass
  terms (Munk moment) are in the plugin, with the same coefficients.
- **Damping, hydrostatics, free surface, plates, thrust**: the plugin.
- **Servos**: a PD servo with velocity and inertia feedforward of a speed-limited target (the PLC of
  :mod:`sim.plc`), torque-limited; the hinge carries the motor's armature and the water the plate moves.

Inactive flippers have no joint and no body: they are plates welded to the hull at their hold angle (their
mass joins the hull's; the plugin's plate forces act on them too).
"""

from __future__ import annotations

import dataclasses
import math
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

from sim import hydro_plugin
from sim.errors import ConfigError, SimulationDivergedError
from sim.hydro import FLIPPERS, HydroParams
from sim.hydro_plugin import servo_reference
from sim.interface import CommandSpace, Robot, StateSpace
from sim.plc import (
    advance_phase,
    check_command,
    plc_command_space,
    servo_speeds,
    servo_targets,
    validate_flippers,
)
from sim.sensors import (
    BODY_STATE,
    VELOCITY_NAMES,
    SensorConfig,
    SensorErrors,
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
"""Rigid inertia of the hull about its centre of gravity, kg m^2 (uniform 16.4 kg box, reference 1)."""
FLIPPER_MASS = 0.065
FLIPPER_PLATE = (0.16, 0.05, 0.003)
"""Flipper plate, metres (length x chord x thickness)."""
PLATE_OFFSET = 0.088
"""Distance from the hinge to the plate's centre, metres."""
TIP_RADIUS = PLATE_OFFSET + FLIPPER_PLATE[0] / 2
"""Distance from the hinge to the plate's tip, metres."""
MOTOR_ARMATURE = 0.002
"""Reflected rotor inertia of a flipper motor, kg m^2."""


def plate_added_inertia(water_density: float) -> float:
    """Added inertia of a flipper plate about its hinge, kg m^2.

    Strip theory: each strip of the plate (chord ``c``) carries the water of a flat plate moving normal to
    itself, ``rho pi c^2 / 4`` per metre, at its radius ``r``: ``rho pi c^2 / 4 * (r1^3 - r0^3) / 3``.
    """
    length, chord, _ = FLIPPER_PLATE
    r0, r1 = PLATE_OFFSET - length / 2, PLATE_OFFSET + length / 2
    return water_density * np.pi * chord**2 / 4 * (r1**3 - r0**3) / 3


def hinge_inertia(water_density: float) -> float:
    """Inertia the servo moves about a hinge (plate, rotor and entrained water), kg m^2."""
    length, chord, thick = FLIPPER_PLATE
    plate = FLIPPER_MASS * (PLATE_OFFSET**2 + (length**2 + thick**2) / 12)
    return plate + MOTOR_ARMATURE + plate_added_inertia(water_density)


_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_GUST = slice(hydro_plugin.INDEX["gust_x"], hydro_plugin.INDEX["gust_x"] + 3)
_GUST_RATE = slice(hydro_plugin.INDEX["gust_rate_x"], hydro_plugin.INDEX["gust_rate_x"] + 3)
_GUST_T0 = hydro_plugin.INDEX["gust_t0"]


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
        integrator: MuJoCo integrator. ``"euler"`` is the default: added mass is in the mass matrix
            (armature), so the water's explicit forces (the plugin's) are stable at the 1 ms step, and it is
            about 1.1x faster than ``"implicitfast"`` (AMD EPYC, 2026-12-16).
        start_depth: depth of every episode's start, metres.
        initial_attitude_std: standard deviation of the initial roll and pitch, radians (yaw starts at 0).
        initial_rate_std: standard deviation of the initial angular rates, rad/s.
        encoders_in_state: the learner's state ends with the active flippers' encoder angles (the paper's
            state, ``sim.sensors.swimmer_state_space``); False: roll/pitch/yaw rates, angles and depth only.
        phases_in_state: the learner's state then holds the active flippers' PLC oscillator phases
            (``<flipper>_phase``, angles; :mod:`sim.plc`): the next period's flapping continues from them, so
            without them the state is not Markov.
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
    phases_in_state: bool = True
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


def _box_inertia(mass: float, size: Sequence[float]) -> np.ndarray:
    """Inertia of a uniform box of full ``size`` (metres) about its centre, kg m^2."""
    a2 = np.asarray(size, dtype=float) ** 2
    return mass / 12.0 * np.array([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])


@dataclass
class MassLayout:
    """Masses, centre of gravity and displaced volume of the built robot (for inspection and tests).

    Positions are in the hull frame (origin: the hull box's centre, the centre of the hull's volume).
    """

    hull_mass: float
    """Hull body mass (shell, hips and welded plates), kg."""
    hull_com: np.ndarray
    """Hull body's centre of mass, metres."""
    hull_inertia: np.ndarray
    """Hull body's diagonal inertia about its centre of mass, kg m^2."""
    total_mass: float
    """The whole robot, kg."""
    hull_volume: float
    """Water the hull displaces when submerged, m^3."""
    plate_buoyancy: float
    """Buoyant force on each flipper plate when submerged, newtons."""
    centre_of_gravity: np.ndarray
    """The whole robot's centre of gravity, flippers at 0 rad (inactive ones at their hold angle), metres."""


HIP_POSITIONS: dict[str, tuple[float, float, float]] = {
    "front_left": (0.254, 0.162, 0.0),
    "front_right": (0.254, -0.162, 0.0),
    "middle_left": (0.0, 0.212, 0.0),
    "middle_right": (0.0, -0.212, 0.0),
    "back_left": (-0.254, 0.162, 0.0),
    "back_right": (-0.254, -0.162, 0.0),
}
"""Hinge positions in the hull frame, metres (reference section 1)."""


def _plate_centre(flipper: str, angle: float) -> np.ndarray:
    """Centre of a flipper plate at hinge ``angle`` (rad, tip down positive), hull frame, metres."""
    hip = np.array(HIP_POSITIONS[flipper])
    return hip + PLATE_OFFSET * np.array([-np.cos(angle), 0.0, -np.sin(angle)])


def mass_layout(hydro: HydroParams, config: SwimmerConfig | None = None) -> MassLayout:
    """Ballast the robot: place the hull's centre of mass and size its volume.

    The hull's centre of mass is placed so that, with the flippers at 0 rad (inactive ones at their hold
    angle), the robot's restoring moment for a small tilt is that of a centre of buoyancy
    ``buoyancy_height`` above the centre of gravity (``total weight * buoyancy_height`` per radian), and so
    that it trims level, with the centre of gravity ``cg_offset_x`` ahead of the centre of buoyancy. Each
    plate's buoyancy is its weight plus ``flipper_net_buoyancy``; the hull displaces the rest of the
    robot's weight plus ``net_buoyancy``.
    """
    config = config or SwimmerConfig()
    inactive = [f for f in FLIPPERS if f not in config.active_flippers]
    angles = {f: (config.inactive_angle if f in inactive else 0.0) + hydro.mount_error(f) for f in FLIPPERS}
    plates = np.array([_plate_centre(f, angles[f]) for f in FLIPPERS])
    total = HULL_MASS + len(FLIPPERS) * FLIPPER_MASS
    weight = total * GRAVITY
    shell_weight = HULL_MASS * GRAVITY
    net = hydro.flipper_net_buoyancy
    # Moments of the vertical forces about the hull origin (the hull volume's buoyancy acts there; each
    # plate's weight and buoyancy, net `net`, at its centre; the shell's weight at its centre of mass):
    #   restoring per radian of tilt:  net * sum(z_p) - W_shell * z_shell = W * buoyancy_height
    #   trim:                          W_shell * x_shell - net * sum(x_p) = W * cg_offset_x
    shell_com = np.array([
        (weight * hydro.cg_offset_x + net * plates[:, 0].sum()) / shell_weight,
        0.0,
        (net * plates[:, 2].sum() - weight * hydro.buoyancy_height) / shell_weight,
    ])
    welded = np.array([plates[FLIPPERS.index(f)] for f in inactive]).reshape(-1, 3)
    hull_mass = HULL_MASS + len(inactive) * FLIPPER_MASS
    hull_com = (HULL_MASS * shell_com + FLIPPER_MASS * welded.sum(axis=0)) / hull_mass

    def parallel(mass: float, d: np.ndarray) -> np.ndarray:
        return mass * np.array([d[1] ** 2 + d[2] ** 2, d[0] ** 2 + d[2] ** 2, d[0] ** 2 + d[1] ** 2])

    inertia = np.array(HULL_RIGID_INERTIA, dtype=float) + parallel(HULL_MASS, shell_com - hull_com)
    for p in welded:
        inertia += parallel(FLIPPER_MASS, p - hull_com)
    plate_buoyancy = FLIPPER_MASS * GRAVITY + net
    hull_buoyancy = weight + hydro.net_buoyancy - len(FLIPPERS) * plate_buoyancy
    return MassLayout(
        hull_mass=hull_mass,
        hull_com=hull_com,
        hull_inertia=inertia,
        total_mass=total,
        hull_volume=hull_buoyancy / (hydro.water_density * GRAVITY),
        plate_buoyancy=plate_buoyancy,
        centre_of_gravity=(HULL_MASS * shell_com + FLIPPER_MASS * plates.sum(axis=0)) / total,
    )


def _flipper_quat(angle: float) -> list[float]:
    """Quaternion of a rotation by ``angle`` about -y (the flipper hinge axis)."""
    return [float(np.cos(angle / 2)), 0.0, float(-np.sin(angle / 2)), 0.0]


def thrust_normaliser(exponent: float) -> float:
    """``c_e`` with ``c_e * E[|2 pi A f cos(phi)|^e] = (A f)^e``: the plugin's thrust is ``gain * c_e *
    |hinge speed|^e``, so that its cycle average over a sinusoidal flap is ``gain * (A f)^e``."""
    mean_abs_cos = math.gamma((exponent + 1) / 2) / (math.sqrt(math.pi) * math.gamma(exponent / 2 + 1))
    return 1.0 / ((2 * math.pi) ** exponent * mean_abs_cos)


def plugin_parameters(hydro: HydroParams, layout: MassLayout) -> np.ndarray:
    """The numeric ``swimgait_hydro`` for ``hydro`` (:data:`sim.hydro_plugin.PARAMS`)."""
    rho = hydro.water_density
    length, width, height = HULL_SIZE
    faces = (width * height, length * height, length * width)
    coefs = (hydro.drag_coef_surge, hydro.drag_coef_sway, hydro.drag_coef_heave)
    values = {
        "rho": rho,
        "g": GRAVITY,
        "hx": length / 2,
        "hy": width / 2,
        "hz": height / 2,
        "volume": layout.hull_volume,
        "am_u": hydro.added_mass_surge,
        "am_v": hydro.added_mass_sway,
        "am_w": hydro.added_mass_heave,
        "ai_p": hydro.added_inertia_roll,
        "ai_q": hydro.added_inertia_pitch,
        "ai_r": hydro.added_inertia_yaw,
        "coriolis": hydro.added_mass_coriolis,
        "dl_u": hydro.linear_damping_surge,
        "dl_v": hydro.linear_damping_sway,
        "dl_w": hydro.linear_damping_heave,
        "dl_p": hydro.rot_damping_roll,
        "dl_q": hydro.rot_damping_pitch,
        "dl_r": hydro.rot_damping_yaw,
        "dq_u": 0.5 * rho * coefs[0] * faces[0],
        "dq_v": 0.5 * rho * coefs[1] * faces[1],
        "dq_w": 0.5 * rho * coefs[2] * faces[2],
        "dq_p": hydro.rot_drag_roll,
        "dq_q": hydro.rot_drag_pitch,
        "dq_r": hydro.rot_drag_yaw,
        "current_x": hydro.current_x,
        "current_y": hydro.current_y,
        "current_z": hydro.current_z,
        "gust_x": 0.0,
        "gust_y": 0.0,
        "gust_z": 0.0,
        "gust_rate_x": 0.0,
        "gust_rate_y": 0.0,
        "gust_rate_z": 0.0,
        "gust_t0": 0.0,
        "plate_cn": hydro.flipper_drag_coef,
        "plate_buoyancy": layout.plate_buoyancy,
        "thrust_gain": hydro.thrust_gain,
        "thrust_exponent": hydro.thrust_exponent,
        "thrust_norm": thrust_normaliser(hydro.thrust_exponent),
        "thrust_j0": hydro.thrust_advance_limit,
        "thrust_jexp": hydro.thrust_advance_exponent,
        "thrust_lag": hydro.thrust_lag,
        "tip_radius": TIP_RADIUS,
    }
    values.update({f"scale_{f}": hydro.thrust_scale(f) for f in FLIPPERS})
    return hydro_plugin.parameter_vector(values)


def build_model(hydro: HydroParams, config: SwimmerConfig) -> mujoco.MjModel:
    """Compile the swimmer's MuJoCo model for ``hydro`` and ``config``."""
    hydro_plugin.load()
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    active = set(config.active_flippers)
    hull = spec.body("aqua")
    length, chord, thick = FLIPPER_PLATE
    for f in FLIPPERS:
        if f in active:
            continue
        # Inactive: no joint, no servo, no body: a welded plate on the hull (its mass is in the hull's).
        spec.delete(spec.actuator(f))
        spec.delete(spec.sensor(f"{f}_encoder"))
        spec.delete(spec.body(f"{f}_flipper"))
        angle = config.inactive_angle + hydro.mount_error(f)
        hull.add_geom(
            name=f"{f}_plate",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[length / 2, chord / 2, thick / 2],
            pos=_plate_centre(f, angle).tolist(),
            quat=_flipper_quat(angle),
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
    plate_inertia = _box_inertia(FLIPPER_MASS, FLIPPER_PLATE)
    armature = MOTOR_ARMATURE + plate_added_inertia(hydro.water_density)
    for f in config.active_flippers:
        body = spec.body(f"{f}_flipper")
        body.explicitinertial = True
        body.mass = FLIPPER_MASS
        mount = hydro.mount_error(f)
        body.ipos = (PLATE_OFFSET * np.array([-np.cos(mount), 0, -np.sin(mount)])).tolist()
        body.inertia = plate_inertia.tolist()
        plate = spec.geom(f"{f}_plate")
        plate.pos = body.ipos
        plate.quat = _flipper_quat(hydro.mount_error(f))
        spec.joint(f).armature = armature
        act = spec.actuator(f)
        act.gainprm[0] = 1.0
        act.biasprm[1] = -hydro.servo_gain
        act.biasprm[2] = -hydro.servo_damping
        act.forcerange = [-hydro.servo_torque_limit, hydro.servo_torque_limit]
    spec.option.timestep = config.timestep
    spec.option.integrator = (
        mujoco.mjtIntegrator.mjINT_EULER
        if config.integrator == "euler"
        else mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    )
    # no contacts (the robot never meets the floor in a study); no automatic reset on a bad acceleration,
    # so that a diverging simulation shows as non-finite states and raises SimulationDivergedError
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_AUTORESET
    model = spec.compile()
    numeric = model.numeric(hydro_plugin.NUMERIC_NAME)
    numeric.data[:] = plugin_parameters(hydro, layout)
    root = model.joint("root").dofadr[0]
    model.dof_armature[root + 3 : root + 6] = [
        hydro.added_inertia_roll,
        hydro.added_inertia_pitch,
        hydro.added_inertia_yaw,
    ]
    model.dof_armature[root : root + 3] = [
        hydro.added_mass_surge,
        hydro.added_mass_sway,
        hydro.added_mass_heave,
    ]
    return model


def write_model_defaults(path: Path | None = None) -> None:
    """Rewrite the placeholders in ``aqua.xml`` (the plugin's numeric and the hull's centre of mass) with
    the source defaults for six active flippers, so that the file loads on its own as that robot."""
    import re

    path = path or MODEL_DIR / "aqua.xml"
    hydro, config = HydroParams(), SwimmerConfig(active_flippers=FLIPPERS)
    layout = mass_layout(hydro, config)
    data = " ".join(f"{v:.10g}" for v in plugin_parameters(hydro, layout))
    text = path.read_text()
    text = re.sub(r'(<numeric name="swimgait_hydro" size=")\d+("\s+data=")[^"]*"',
                  lambda m: f'{m.group(1)}{len(hydro_plugin.PARAMS)}{m.group(2)}{data}"', text)
    com = " ".join(f"{v:.6g}" for v in layout.hull_com)
    text = re.sub(r'<inertial pos="[^"]*" mass="16.4"', f'<inertial pos="{com}" mass="16.4"', text)
    path.write_text(text)


@dataclass
class _Indices:
    root_qpos: int
    root_dof: int
    servo: np.ndarray
    flipper_qpos: np.ndarray
    flipper_dof: np.ndarray
    numeric: slice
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
    num = model.numeric(hydro_plugin.NUMERIC_NAME)
    adr = int(model.numeric_adr[num.id])
    return _Indices(
        root_qpos=model.joint("root").qposadr[0],
        root_dof=model.joint("root").dofadr[0],
        servo=np.array([model.actuator(f).id for f in flippers]),
        flipper_qpos=np.array([model.joint(f).qposadr[0] for f in flippers]),
        flipper_dof=np.array([model.joint(f).dofadr[0] for f in flippers]),
        numeric=slice(adr, adr + len(hydro_plugin.PARAMS)),
        sensor_quat=sens("orientation", 4),
        sensor_gyro=sens("angular_rate", 3),
        sensor_pos=sens("position", 3),
        sensor_encoders=slice(enc0, enc0 + len(flippers)),
        sensor_velocity=sens("velocity", 3),
    )


@dataclass
class _Period:
    """Everything one control period's rollout needs and returns."""

    controls: np.ndarray  # nstep x nu
    command: np.ndarray | None = None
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
            self.flippers, encoders=encoders, phases=self.config.phases_in_state, velocity=velocity
        )
        self._n_enc = len(self.flippers) if encoders else 0
        self._n_phase = len(self.flippers) if self.config.phases_in_state else 0
        self._phase = np.zeros(len(self.flippers))
        self.command_space: CommandSpace = plc_command_space(self.flippers)
        self.control_period = self.config.control_period
        self._nstep = self.config.steps_per_period
        self._times = np.arange(self._nstep) * self.config.timestep
        self._latency_steps = round(self.sensor_config.latency / self.config.timestep)
        self._nstate = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self._state = np.zeros(self._nstate)
        self._rng = np.random.default_rng()
        self._velocity_rng = np.random.default_rng()
        self._gust_rng = np.random.default_rng()
        self._gust = np.zeros(3)
        self.sensor_errors = SensorErrors(self.sensor_config)
        self._servo_target = np.zeros(len(self.flippers))
        self._servo_speed = np.zeros(len(self.flippers))
        self._phase = np.zeros(len(self.flippers))
        self._hinge_inertia = hinge_inertia(self.hydro.water_density)
        # the reference's acceleration: what the torque limit can give the hinge with 20 % to spare
        self._servo_accel_limit = 0.8 * self.hydro.servo_torque_limit / self._hinge_inertia
        self._angles: np.ndarray | None = None  # unwrapped true (roll, pitch, yaw)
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
        # the velocity log's noise, the water's gusts and the sensors' slow errors have streams of their
        # own: the other readings do not depend on them
        velocity, gust, errors = self._rng.bit_generator.seed_seq.spawn(3)
        self._velocity_rng = np.random.default_rng(velocity)
        self._gust_rng = np.random.default_rng(gust)
        self.sensor_errors.reset(np.random.default_rng(errors))
        cfg = self.config
        mujoco.mj_resetData(self.model, self.data)
        self._gust = self.hydro.gust_std * self._gust_rng.normal(size=3)
        params = self.model.numeric_data[self._idx.numeric]
        params[_GUST] = 0.0
        params[_GUST_RATE] = 0.0
        self._servo_target = np.zeros(len(self.flippers))
        self._servo_speed = np.zeros(len(self.flippers))
        self._phase = np.zeros(len(self.flippers))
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
        var = self.sensor_config.state_noise(self._n_enc, cfg.velocity_in_state, self._n_phase) ** 2
        var[: BODY_STATE.dim] += self.sensor_config.initial_error_std() ** 2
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

    def true_state(self) -> np.ndarray:
        """Ground truth of the body state (:data:`~sim.sensors.BODY_STATE`: body rates rad/s, unwrapped
        angles rad, depth m), without noise, slow errors or latency (simulator only), shape `7`."""
        d = self._idx.root_dof
        rates = self._qvel()[d + 3 : d + 6]  # free joint: angular velocity in body axes (the gyro's)
        return np.concatenate([rates, self.true_attitude(), [-self.true_position()[2]]])

    def snapshot(self) -> dict[str, Any]:
        """Everything the next periods depend on: the physics state (``mjSTATE_FULLPHYSICS``), the servos'
        reference and the oscillator phases, the gust, the unwrapped angles and the episode clock (not
        the random streams). :meth:`restore` puts it back, on this robot or on another built with the same
        flippers (a target profile, say), to compare their responses from the same state."""
        assert self._angles is not None, "reset the robot first"
        return {
            "physics": self._state.copy(),
            "servo_target": self._servo_target.copy(),
            "servo_speed": self._servo_speed.copy(),
            "phase": self._phase.copy(),
            "gust": self._gust.copy(),
            "angles": self._angles.copy(),
            "time": self._time,
            "steps": self._steps_taken,
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Continue from a :meth:`snapshot` (of this robot or one with the same flippers)."""
        if snapshot["physics"].shape != self._state.shape or snapshot["phase"].shape != self._phase.shape:
            raise ConfigError(
                f"snapshot of a robot with {snapshot['phase'].shape[0]} active flippers and "
                f"{snapshot['physics'].shape[0]} physics state entries; this one has {len(self.flippers)} "
                f"and {self._state.shape[0]}"
            )
        self._state = snapshot["physics"].copy()
        self._servo_target = snapshot["servo_target"].copy()
        self._servo_speed = snapshot["servo_speed"].copy()
        self._phase = snapshot["phase"].copy()
        self._gust = snapshot["gust"].copy()
        self._angles = snapshot["angles"].copy()
        self._time = snapshot["time"]
        self._steps_taken = snapshot["steps"]

    def set_observed_state(
        self, state: np.ndarray, *, hidden: Literal["rest", "keep"] = "keep"
    ) -> np.ndarray:
        """Put the robot in the state a log recorded: what the sensors measure is set from ``state``, the
        rest (position in the plane, linear velocity, hinge speeds, the servos' reference, the thrust lag,
        the gust) is at rest or kept.

        This is how logged episodes are replayed open loop (:mod:`sim.replay`): an episode starts from its
        first logged state with the hidden part at rest (as :meth:`reset` leaves it), and a multiple-shooting
        segment restarts from a later logged state with the hidden part the simulation has reached.

        Args:
            state: `S` learner state laid out by :attr:`state_space` (body rates rad/s, unwrapped angles
                rad, depth m, then the encoders rad and oscillator phases rad when the state has them).
            hidden: ``"rest"``: the hidden part as :meth:`reset` leaves it (body at rest, servos' reference
                at 0, episode clock at 0); ``"keep"``: as the simulation has it now (the clock goes on).

        Returns:
            The robot's `S` observation of the state it is now in (its own sensor noise included).

        Raises:
            ConfigError: ``state`` has the wrong shape or non-finite entries, or ``hidden`` is unknown.
        """
        x = np.asarray(state, dtype=np.float64)
        names = self.state_space.names
        if x.shape != (len(names),):
            raise ConfigError(f"state has shape {x.shape}; expected ({len(names)},) with entries {names}")
        bad = [names[i] for i in np.flatnonzero(~np.isfinite(x))]
        if bad:
            raise ConfigError(f"state entries {bad} are not finite")
        if hidden == "rest":
            mujoco.mj_resetData(self.model, self.data)
            params = self.model.numeric_data[self._idx.numeric]
            params[_GUST] = 0.0
            params[_GUST_RATE] = 0.0
            self._gust = np.zeros(3)
            self._servo_target = np.zeros(len(self.flippers))
            self._servo_speed = np.zeros(len(self.flippers))
            self._phase = np.zeros(len(self.flippers))
            self._time = 0.0
            self._steps_taken = 0
        elif hidden == "keep":
            if self._angles is None:
                raise ConfigError("hidden='keep' needs a robot that has been reset; use hidden='rest'")
            mujoco.mj_setState(self.model, self.data, self._state, _STATE_SPEC)
        else:
            raise ConfigError(f"hidden={hidden!r}; valid: 'rest', 'keep'")
        q, d = self._idx.root_qpos, self._idx.root_dof
        self.data.qpos[q + 3 : q + 7] = euler_to_quat(*x[3:6])
        self.data.qvel[d + 3 : d + 6] = x[0:3]
        if self._n_enc:
            self.data.qpos[self._idx.flipper_qpos] = x[BODY_STATE.dim : BODY_STATE.dim + self._n_enc]
        if self._n_phase:
            first = BODY_STATE.dim + self._n_enc
            self._phase = x[first : first + self._n_phase].copy()
        mujoco.mj_forward(self.model, self.data)
        # depth is read at the IMU site: move the body so that the site is at the logged depth
        self.data.qpos[q + 2] += -x[6] - self.data.sensordata[self._idx.sensor_pos][2]
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_getState(self.model, self.data, self._state, _STATE_SPEC)
        self._angles = x[3:6].copy()
        self.last_period_states = self._state[None, :].copy()
        self._finish(self.data.sensordata.copy()[None, :])
        return self._obs.copy()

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
        """Validate the command and precompute the period's servo controls, the water's gust and the
        added-mass projection."""
        u = check_command(command, self.flippers)
        n_f = len(self.flippers)
        dt = self.config.timestep
        hydro = self.hydro
        target = servo_targets(u, n_f, self._times, self._phase)
        speed = servo_speeds(u, n_f, self._times, self._phase)
        self._phase = advance_phase(u, n_f, self._phase, self.control_period)
        accel = servo_reference(target, speed, self._servo_target, self._servo_speed,
                                hydro.servo_speed_limit, self._servo_accel_limit, dt)
        controls = np.zeros((self._nstep, self.model.nu))
        controls[:, self._idx.servo] = (
            hydro.servo_gain * target + hydro.servo_damping * speed + self._hinge_inertia * accel
        )
        rot = self._rotation()
        added = np.array([hydro.added_mass_surge, hydro.added_mass_sway, hydro.added_mass_heave])
        d = self._idx.root_dof
        self.model.dof_armature[d : d + 3] = np.einsum("ij,j,ij->i", rot, added, rot)
        if hydro.gust_std > 0:
            keep = math.exp(-self.control_period / hydro.gust_time)
            new = self._gust * keep + hydro.gust_std * math.sqrt(1 - keep**2) * self._gust_rng.normal(size=3)
            params = self.model.numeric_data[self._idx.numeric]
            params[_GUST] = self._gust
            params[_GUST_RATE] = (new - self._gust) / self.control_period
            params[_GUST_T0] = self._state[0]
            self._gust = new
        return _Period(controls, command=u)

    def _complete(self, period: _Period, states: np.ndarray, sensordata: np.ndarray) -> None:
        if not np.all(np.isfinite(states[-1])):
            bad = int(np.argmax(~np.all(np.isfinite(states), axis=1)))
            raise SimulationDivergedError(
                f"{self.name}: physics diverged at t = {self._time + (bad + 1) * self.config.timestep:.3f} s "
                f"(period {self._steps_taken}, step {bad}) under command {period.command.tolist()}; "
                f"check HydroParams {self.hydro.to_dict()}"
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
        if len(sensordata) > 1:  # a period has passed (not the reading at reset)
            self.sensor_errors.advance(self.control_period)
        body = true + noise + self.sensor_errors.value
        enc = sensordata[k, idx.sensor_encoders] + self._rng.normal(
            0.0, self.sensor_config.encoder_noise, len(self.flippers)
        )
        parts = [body, enc] if self._n_enc else [body]
        if self._n_phase:
            parts.append(self._phase.copy())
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
    "hinge_inertia",
    "plate_added_inertia",
    "plugin_parameters",
    "step_batch",
    "thrust_normaliser",
    "write_model_defaults",
]
