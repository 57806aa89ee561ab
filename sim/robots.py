"""Source and target robots: the simulator a study learns in, and the "real robot" it transfers to.

The *source* is the simulator with default :class:`~sim.hydro.HydroParams` (plus any overrides a study
gives). A *target* stands in for the physical robot behind the same interface: the same simulator with a
named profile of differences. Some profiles differ in *structure*, not only in the values of parameters
the source uses: they switch on terms the source does not have (a gusting current, flipper mounting
errors, heavier-than-water flippers, sensor biases that drift), change the shape of a law (the thrust's
fall with inflow, its growth with flap speed), or make a limit bind that the source never reaches (a
slower servo clips the flapping). Each profile's ``hydro`` and ``sensors`` list exactly what differs from
the source; :func:`describe_profile` prints them.

Target profiles (:data:`TARGET_PROFILES`):

=================  ==========================================================================================
``real``           the default "real robot" of studies. Structure: thrust that grows faster than linearly
                   with flap speed and holds up longer with inflow before it collapses (exponents 1.25 and
                   2, limit 0.8), a slower servo (18 rad/s, so fast flapping is clipped), plates mounted
                   0.1 / -0.06 rad off, flippers 20 g heavier than water (the trim moves with the flippers),
                   a gusting current (0.04 m/s, 4 s), larger and drifting gyro biases and attitude errors.
                   Values: asymmetric, weaker thrust (scales 0.85 / 1.1, gain 0.25), more lag (0.25 s),
                   more drag and added inertia, slightly buoyant (0.3 N) and nose-heavy, a 0.05 m/s cross
                   current, noisier sensors and 30 ms latency.
``parametric``     known changes of parameters the source uses and calibration fits (thrust gain and lag,
                   drag, damping, added mass, centre of buoyancy, servo gain), no structural difference:
                   the profile where calibration can be exact.
``mild``           small, symmetric miscalibration (thrust -10 %, drag +10-20 %, 10 ms latency).
``asymmetric``     mostly a flipper asymmetry (back left 0.8, back right 1.2) and its yaw bias.
``current``        the source robot in a 0.25 m/s cross current with a slight downward flow and gusts.
``identical``      exactly the source simulator (a control: transfer should then be lossless).
=================  ==========================================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from sim.errors import ConfigError
from sim.hydro import FLIPPERS, HydroParams
from sim.interface import CommandSpace, StateSpace
from sim.plc import plc_command_space
from sim.sensors import SensorConfig, swimmer_state_space
from sim.swimmer import SwimmerConfig, SwimmerRobot


@dataclass(frozen=True)
class TargetProfile:
    """A named perturbation of the source simulator.

    Args:
        name: profile name.
        description: one line for humans.
        hydro: HydroParams overrides (absolute values).
        sensors: SensorConfig overrides.
    """

    name: str
    description: str
    hydro: dict[str, float] = field(default_factory=dict)
    sensors: dict[str, float] = field(default_factory=dict)


TARGET_PROFILES: dict[str, TargetProfile] = {
    p.name: p
    for p in (
        TargetProfile(
            "real",
            "the default real robot: a different thrust law, slower servos, mounting errors, heavy flippers, "
            "gusts, drifting sensor biases, and miscalibrated values",
            hydro={
                # structure: laws and terms the source does not have
                "thrust_exponent": 1.25,
                "thrust_advance_exponent": 2.0,
                "thrust_advance_limit": 0.8,
                "servo_speed_limit": 18.0,
                "mount_error_back_left": 0.1,
                "mount_error_back_right": -0.06,
                "flipper_net_buoyancy": -0.2,
                "gust_std": 0.04,
                "gust_time": 4.0,
                # values
                "thrust_gain": 0.25,
                "thrust_lag": 0.25,
                "thrust_scale_back_left": 0.85,
                "thrust_scale_back_right": 1.1,
                "drag_coef_surge": 1.15,
                "drag_coef_sway": 1.35,
                "drag_coef_heave": 1.6,
                "linear_damping_surge": 3.0,
                "rot_drag_roll": 0.04,
                "rot_drag_pitch": 0.9,
                "rot_drag_yaw": 0.45,
                "added_inertia_roll": 0.5,
                "added_inertia_yaw": 0.7,
                "buoyancy_height": 0.001,
                "cg_offset_x": 0.0001,
                "net_buoyancy": 0.3,
                "current_y": 0.05,
                "servo_gain": 35.0,
                "servo_damping": 0.6,
            },
            sensors={
                "orientation_noise": 0.015,
                "gyro_noise": 0.015,
                "depth_noise": 0.015,
                "latency": 0.03,
                "gyro_bias_std": 0.005,
                "gyro_bias_walk": 0.0005,
                "attitude_error_std": 0.01,
                "yaw_drift": 0.003,
            },
        ),
        TargetProfile(
            "parametric",
            "known changes of calibratable parameters only (no structural difference)",
            hydro={
                "thrust_gain": 0.27,
                "thrust_lag": 0.2,
                "drag_coef_surge": 1.15,
                "drag_coef_sway": 1.3,
                "drag_coef_heave": 1.5,
                "linear_damping_surge": 2.5,
                "rot_drag_pitch": 0.9,
                "rot_drag_yaw": 0.45,
                "added_mass_heave": 38.0,
                "added_inertia_roll": 0.5,
                "added_inertia_yaw": 0.7,
                "buoyancy_height": 0.0025,
                "servo_gain": 35.0,
            },
        ),
        TargetProfile(
            "mild",
            "small symmetric miscalibration",
            hydro={
                "thrust_gain": 0.30,
                "drag_coef_surge": 1.0,
                "drag_coef_sway": 1.2,
                "drag_coef_heave": 1.4,
            },
            sensors={"latency": 0.01},
        ),
        TargetProfile(
            "asymmetric",
            "flipper asymmetry: back left weak, back right strong",
            hydro={"thrust_scale_back_left": 0.8, "thrust_scale_back_right": 1.2},
        ),
        TargetProfile(
            "current",
            "a 0.25 m/s cross current with gusts",
            hydro={"current_y": 0.25, "current_z": -0.05, "gust_std": 0.05},
        ),
        TargetProfile("identical", "exactly the source simulator"),
    )
}
DEFAULT_TARGET_PROFILE = "real"

STRUCTURAL_ENTRIES: frozenset[str] = frozenset(
    {
        # the shape of a law: how thrust grows with flap speed and falls with inflow
        "hydro.thrust_exponent",
        "hydro.thrust_advance_exponent",
        # terms that are zero in the source
        *(f"hydro.mount_error_{f}" for f in FLIPPERS),
        "hydro.flipper_net_buoyancy",
        "hydro.cg_offset_x",
        "hydro.gust_std",
        "sensor.latency",
        # a limit that binds on the target but not on the source (fast flapping is clipped)
        "hydro.servo_speed_limit",
    }
)
"""Profile entries that change the model's structure rather than the value of a term the source uses
(``"hydro.<name>"`` / ``"sensor.<name>"``): the ``parametric`` profile has none of them, ``real`` several."""


def profile_entries(name: str) -> dict[str, float]:
    """Everything profile ``name`` sets, as ``{"hydro.<entry>" or "sensor.<entry>": value}``."""
    p = get_target_profile(name)
    hydro = {f"hydro.{k}": v for k, v in p.hydro.items()}
    return {**hydro, **{f"sensor.{k}": v for k, v in p.sensors.items()}}


def describe_profile(name: str) -> str:
    """What profile ``name`` changes from the source, a line per entry (``entry: source -> target``)."""
    source = {"hydro": HydroParams(), "sensor": SensorConfig()}
    lines = [f"{name}: {get_target_profile(name).description}"]
    for entry, value in profile_entries(name).items():
        kind, _, field = entry.partition(".")
        mark = " (structure)" if entry in STRUCTURAL_ENTRIES else ""
        lines.append(f"  {entry}: {getattr(source[kind], field):g} -> {value:g}{mark}")
    return "\n".join(lines)


def get_target_profile(name: str) -> TargetProfile:
    """The profile called ``name``; unknown names raise ConfigError listing the valid ones."""
    try:
        return TARGET_PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown target profile {name!r}; valid: {', '.join(TARGET_PROFILES)}") from None


def make_source_robot(
    *,
    hydro_overrides: dict[str, float] | None = None,
    sensor_overrides: dict[str, Any] | None = None,
    config: SwimmerConfig | None = None,
    **config_fields: Any,
) -> SwimmerRobot:
    """The source simulator.

    Args:
        hydro_overrides: HydroParams entries to change from the defaults.
        sensor_overrides: SensorConfig entries to change.
        config: a full SwimmerConfig; or give its fields as keywords (``active_flippers=...``).
    """
    hydro = HydroParams().replace(**(hydro_overrides or {}))
    sensors = _sensor_config(SensorConfig(), sensor_overrides or {})
    return SwimmerRobot(hydro, sensors, _swimmer_config(config, config_fields), name="source")


def make_target_robot(
    profile: str = DEFAULT_TARGET_PROFILE,
    *,
    hydro_overrides: dict[str, float] | None = None,
    sensor_overrides: dict[str, Any] | None = None,
    source_overrides: dict[str, float] | None = None,
    config: SwimmerConfig | None = None,
    **config_fields: Any,
) -> SwimmerRobot:
    """A target robot: the source simulator (with ``source_overrides``) perturbed by ``profile``.

    Args:
        profile: a name in :data:`TARGET_PROFILES`.
        hydro_overrides: applied after the profile's own values.
        sensor_overrides: applied after the profile's sensor values.
        source_overrides: the study's source HydroParams overrides (the profile perturbs that source).
        config: a full SwimmerConfig; or give its fields as keywords.
    """
    p = get_target_profile(profile)
    hydro = (
        HydroParams()
        .replace(**(source_overrides or {}))
        .replace(**p.hydro)
        .replace(**(hydro_overrides or {}))
    )
    sensors = _sensor_config(_sensor_config(SensorConfig(), p.sensors), sensor_overrides or {})
    return SwimmerRobot(
        hydro, sensors, _swimmer_config(config, config_fields), name=f"target:{p.name}", profile=p.name
    )


def robot_spaces(options: dict[str, Any]) -> tuple[StateSpace, CommandSpace]:
    """The state and command spaces that :func:`make_source_robot` / :func:`make_target_robot` with these
    keyword arguments give, found without building a model (what a study checks before it runs).

    Args:
        options: the factory's keyword arguments (``config`` or :class:`SwimmerConfig` fields decide the
            layout; the others are ignored).

    Returns:
        ``(state_space, command_space)``: as :attr:`SwimmerRobot.state_space` and ``command_space``.
    """
    fields = {k: v for k, v in options.items() if k in SwimmerConfig.__dataclass_fields__}
    cfg = _swimmer_config(options.get("config"), fields)
    state = swimmer_state_space(
        cfg.active_flippers,
        encoders=cfg.encoders_in_state,
        phases=cfg.phases_in_state,
        velocity=cfg.velocity_in_state,
    )
    return state, plc_command_space(cfg.active_flippers)


def check_robot_options(options: dict[str, Any], *, target: bool, fixed: tuple[str, ...] = ()) -> None:
    """Check keyword arguments meant for :func:`make_source_robot` (``target=False``) or
    :func:`make_target_robot` (``target=True``) without building a model: every name is known, every value
    is one the robot accepts.

    Args:
        options: the extra keyword arguments (``sensor_overrides``, ``hydro_overrides``, ``config`` or
            :class:`SwimmerConfig` fields).
        target: check against the target factory's arguments (which adds ``source_overrides``).
        fixed: names the caller sets itself, refused here (a study sets ``active_flippers`` and
            ``control_period`` from its ``robot`` section).

    Raises:
        ConfigError: naming the unknown or invalid entry and listing the valid names.
    """
    if not isinstance(options, dict):
        raise ConfigError(f"robot options are a mapping of argument names to values (got {options!r})")
    factory = ["hydro_overrides", "sensor_overrides", "config"] + (["source_overrides"] if target else [])
    fields = list(SwimmerConfig.__dataclass_fields__)
    valid = [n for n in factory + fields if n not in fixed]
    unknown = [k for k in options if k not in valid]
    refused = [k for k in options if k in fixed]
    if refused:
        raise ConfigError(f"{refused} cannot be given here: the caller sets them itself")
    if unknown:
        raise ConfigError(f"unknown robot argument(s) {unknown}; valid: {', '.join(valid)}")
    for name in ("hydro_overrides", "source_overrides"):
        if name in options:
            value = options[name]
            if not isinstance(value, dict):
                raise ConfigError(f"{name} is a mapping of HydroParams names to numbers (got {value!r})")
            HydroParams().replace(**value)
    if "sensor_overrides" in options:
        value = options["sensor_overrides"]
        if not isinstance(value, dict):
            raise ConfigError(f"sensor_overrides maps SensorConfig names to values (got {value!r})")
        try:
            _sensor_config(SensorConfig(), value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"sensor_overrides: {exc}") from None
    config = options.get("config")
    if config is not None and not isinstance(config, SwimmerConfig):
        raise ConfigError(f"config must be a sim.swimmer.SwimmerConfig (got {type(config).__name__})")
    settings = {k: v for k, v in options.items() if k in fields}
    try:
        _swimmer_config(config, settings)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"swimmer settings {settings}: {exc}") from None


def _sensor_config(base: SensorConfig, overrides: dict[str, Any]) -> SensorConfig:
    valid = SensorConfig.__dataclass_fields__
    unknown = [k for k in overrides if k not in valid]
    if unknown:
        raise ConfigError(f"unknown sensor setting(s) {unknown}; valid: {', '.join(valid)}")
    return replace(base, **overrides)


def _swimmer_config(config: SwimmerConfig | None, fields: dict[str, Any]) -> SwimmerConfig:
    if config is not None and fields:
        raise ConfigError("give either config=SwimmerConfig(...) or its fields as keywords, not both")
    if config is not None:
        return config
    valid = SwimmerConfig.__dataclass_fields__
    unknown = [k for k in fields if k not in valid]
    if unknown:
        raise ConfigError(f"unknown swimmer setting(s) {unknown}; valid: {', '.join(valid)}")
    if "active_flippers" in fields:
        fields = {**fields, "active_flippers": tuple(fields["active_flippers"])}
    return SwimmerConfig(**fields)
