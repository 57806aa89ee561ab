"""Source and target robots: the simulator a study learns in, and the "real robot" it transfers to.

The *source* is the simulator with default :class:`~sim.hydro.HydroParams` (plus any overrides a study
gives). A *target* is the same simulator with a named perturbation of its hydrodynamics, sensors,
latency, flipper asymmetry and current, standing in for the physical robot behind the same interface.

Target profiles (:data:`TARGET_PROFILES`):

=================  ==========================================================================================
``real``           the default "real robot" of studies: weaker, lagging and asymmetric thrust, more drag and
                   added inertia, a stronger righting moment, positive buoyancy, a 0.1 m/s cross current,
                   noisier sensors and 30 ms latency. Different enough that naive sim transfer suffers.
``mild``           small, symmetric miscalibration (thrust -10 %, drag +10 %, 10 ms latency).
``asymmetric``     mostly a flipper asymmetry (back left 0.8, back right 1.2) and its yaw bias.
``current``        the source robot in a 0.25 m/s cross current with a slight downward flow.
``identical``      exactly the source simulator (a control: transfer should then be lossless).
=================  ==========================================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from sim.errors import ConfigError
from sim.hydro import HydroParams
from sim.sensors import SensorConfig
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
            "the default real robot: weak lagging asymmetric thrust, more drag and inertia, current, latency",
            hydro={
                "thrust_gain": 0.28,
                "thrust_lag": 0.3,
                "thrust_scale_back_left": 0.85,
                "thrust_scale_back_right": 1.1,
                "drag_coef_surge": 1.15,
                "drag_coef_sway": 1.35,
                "drag_coef_heave": 1.45,
                "linear_damping_surge": 3.0,
                "rot_damping_roll": 0.45,
                "rot_damping_yaw": 0.15,
                "added_inertia_roll": 0.3,
                "added_inertia_yaw": 0.45,
                "buoyancy_height": 0.0015,
                "net_buoyancy": 1.0,
                "current_y": 0.1,
            },
            sensors={"orientation_noise": 0.02, "gyro_noise": 0.02, "depth_noise": 0.015, "latency": 0.03},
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
        TargetProfile("current", "a 0.25 m/s cross current", hydro={"current_y": 0.25, "current_z": -0.05}),
        TargetProfile("identical", "exactly the source simulator"),
    )
}
DEFAULT_TARGET_PROFILE = "real"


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
