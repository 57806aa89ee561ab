"""Hydrodynamic and actuation parameters of the swimmer: one typed, documented parameter set.

:class:`HydroParams` is what calibration fits and what target profiles perturb. Every entry has a unit,
a default (the source simulator's value; sources in ``docs/reference.md`` sections 1-3) and a plausible
range, wide enough on both sides of the default for calibration to move it; building a parameter set
outside its range is an error that names the entry and the range.

How each entry enters the model (``sim/models/aqua/README.md`` has the equations):

- body: Fossen's 6-DOF model. Added mass and inertia are in the mass matrix (free-joint armature) and
  in the Coriolis-centripetal terms ``C_A(nu_r) nu_r`` (the Munk moment); linear and quadratic damping
  per body axis, relative to the water; hydrostatics from the hull volume with a free surface at
  depth 0, the centre of buoyancy ``buoyancy_height`` above the centre of gravity;
- flippers: a quasi-steady blade-element normal force on each plate (``flipper_drag_coef``), plus the
  reactive thrust of a flapping fin, proportional to ``|hinge speed|^thrust_exponent``, so that its cycle
  average is ``thrust_gain * (A f)^thrust_exponent`` at zero inflow, reduced with the advance ratio and
  lagged by ``thrust_lag``; servos with velocity feedforward, a torque limit and a speed limit;
- water: density, a mean current and an Ornstein-Uhlenbeck gust (``gust_std``, ``gust_time``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sim.errors import ConfigError

FLIPPERS: tuple[str, ...] = (
    "front_left",
    "front_right",
    "middle_left",
    "middle_right",
    "back_left",
    "back_right",
)
"""The six flippers, in model order."""


def _p(default: float, unit: str, low: float, high: float, doc: str) -> Any:
    return field(default=default, metadata={"unit": unit, "range": (low, high), "doc": doc})


@dataclass(frozen=True)
class HydroParams:
    """Hydrodynamics and actuation of the swimmer (SI units; see each field's ``unit`` metadata).

    Use :meth:`replace` to change entries by name (validated), :meth:`spec` for the table of names,
    units, defaults and ranges, and :meth:`to_dict` / :meth:`from_dict` to store them.
    """

    # Body drag (quadratic: 0.5 rho Cd A on the box faces 0.64 x 0.21 x 0.12 m).
    drag_coef_surge: float = _p(0.90, "1", 0.3, 2.0, "quadratic drag coefficient on the box's front face")
    drag_coef_sway: float = _p(1.08, "1", 0.3, 2.0, "quadratic drag coefficient on the box's side face")
    drag_coef_heave: float = _p(1.28, "1", 0.3, 2.0, "quadratic drag coefficient on the box's top face")
    linear_damping_surge: float = _p(1.0, "N*s/m", 0.0, 10.0, "linear damping along body x")
    linear_damping_sway: float = _p(1.0, "N*s/m", 0.0, 10.0, "linear damping along body y")
    linear_damping_heave: float = _p(1.0, "N*s/m", 0.0, 10.0, "linear damping along body z")
    rot_damping_roll: float = _p(0.3, "N*m*s/rad", 0.0, 2.0, "linear rotational damping about body x")
    rot_damping_pitch: float = _p(0.5, "N*m*s/rad", 0.0, 2.0, "linear rotational damping about body y")
    rot_damping_yaw: float = _p(0.3, "N*m*s/rad", 0.0, 2.0, "linear rotational damping about body z")
    rot_drag_roll: float = _p(0.027, "N*m*s^2", 0.005, 0.2, "quadratic rotational drag about body x")
    rot_drag_pitch: float = _p(0.705, "N*m*s^2", 0.1, 3.0, "quadratic rotational drag about body y")
    rot_drag_yaw: float = _p(0.343, "N*m*s^2", 0.05, 1.5, "quadratic rotational drag about body z")
    # Added mass and inertia (Georgiades 2005), in the mass matrix and in the Coriolis terms.
    added_mass_surge: float = _p(6.98, "kg", 0.7, 14.0, "added mass along body x")
    added_mass_sway: float = _p(14.5, "kg", 4.0, 30.0, "added mass along body y")
    added_mass_heave: float = _p(32.41, "kg", 12.0, 60.0, "added mass along body z")
    added_inertia_roll: float = _p(0.40, "kg*m^2", 0.007, 0.8, "added inertia about body x")
    added_inertia_pitch: float = _p(1.19, "kg*m^2", 0.2, 2.4, "added inertia about body y")
    added_inertia_yaw: float = _p(0.55, "kg*m^2", 0.06, 1.1, "added inertia about body z")
    added_mass_coriolis: float = _p(
        1.0, "1", 0.0, 1.5, "scale on the added-mass Coriolis-centripetal terms (Munk moment); 0: none"
    )
    # Hydrostatics.
    net_buoyancy: float = _p(0.0, "N", -3.0, 3.0, "buoyancy minus weight of the robot (positive floats up)")
    buoyancy_height: float = _p(
        0.0015, "m", 0.0, 0.03, "centre of buoyancy above the centre of gravity (flippers at 0 rad)"
    )
    cg_offset_x: float = _p(0.0, "m", -0.01, 0.01, "centre of gravity ahead of the centre of buoyancy (trim)")
    flipper_net_buoyancy: float = _p(
        0.0, "N", -0.6, 0.3, "buoyancy minus weight of each flipper (0: ballasted neutral, as the hull)"
    )
    # Flippers. A mount error is the angle of a plate to its hinge's zero (tip down positive).
    flipper_drag_coef: float = _p(1.12, "1", 0.5, 2.0, "normal force coefficient of a flipper plate")
    thrust_gain: float = _p(0.33, "N/(rad*Hz)", 0.1, 2.0, "mean thrust per unit (A f)^e at zero inflow")
    thrust_exponent: float = _p(1.0, "1", 0.5, 2.0, "exponent e on the flap speed (A f) in the thrust model")
    thrust_advance_limit: float = _p(
        2.0, "1", 0.3, 5.0, "advance ratio (inflow / tip speed) at which a flipper's thrust vanishes"
    )
    thrust_advance_exponent: float = _p(
        1.0, "1", 0.5, 3.0, "shape of the thrust's fall with advance ratio J: factor 1 - (J / limit)^this"
    )
    thrust_lag: float = _p(0.1, "s", 0.02, 0.5, "time constant of the first-order thrust lag")
    thrust_scale_front_left: float = _p(1.0, "1", 0.7, 1.3, "thrust gain factor, front left flipper")
    thrust_scale_front_right: float = _p(1.0, "1", 0.7, 1.3, "thrust gain factor, front right flipper")
    thrust_scale_middle_left: float = _p(1.0, "1", 0.7, 1.3, "thrust gain factor, middle left flipper")
    thrust_scale_middle_right: float = _p(1.0, "1", 0.7, 1.3, "thrust gain factor, middle right flipper")
    thrust_scale_back_left: float = _p(1.0, "1", 0.7, 1.3, "thrust gain factor, back left flipper")
    thrust_scale_back_right: float = _p(1.0, "1", 0.7, 1.3, "thrust gain factor, back right flipper")
    mount_error_front_left: float = _p(0.0, "rad", -0.15, 0.15, "plate angle error, front left")
    mount_error_front_right: float = _p(0.0, "rad", -0.15, 0.15, "plate angle error, front right")
    mount_error_middle_left: float = _p(0.0, "rad", -0.15, 0.15, "plate angle error, middle left")
    mount_error_middle_right: float = _p(0.0, "rad", -0.15, 0.15, "plate angle error, middle right")
    mount_error_back_left: float = _p(0.0, "rad", -0.15, 0.15, "plate angle error, back left")
    mount_error_back_right: float = _p(0.0, "rad", -0.15, 0.15, "plate angle error, back right")
    # Servos.
    servo_gain: float = _p(50.0, "N*m/rad", 5.0, 100.0, "proportional gain of the flipper position servo")
    servo_damping: float = _p(0.75, "N*m*s/rad", 0.05, 3.0, "derivative gain of the flipper servo")
    servo_torque_limit: float = _p(10.0, "N*m", 2.0, 20.0, "servo torque limit")
    servo_speed_limit: float = _p(25.0, "rad/s", 8.0, 40.0, "largest speed of the servo's target")
    # Water.
    water_density: float = _p(999.97, "kg/m^3", 990.0, 1030.0, "water density (fresh 999.97, sea ~1025)")
    current_x: float = _p(0.0, "m/s", -0.3, 0.3, "mean water current, world x")
    current_y: float = _p(0.0, "m/s", -0.3, 0.3, "mean water current, world y")
    current_z: float = _p(0.0, "m/s", -0.3, 0.3, "mean water current, world z")
    gust_std: float = _p(0.0, "m/s", 0.0, 0.3, "standard deviation of the gust (OU) on each current axis")
    gust_time: float = _p(5.0, "s", 0.5, 60.0, "correlation time of the gust (OU process)")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            low, high = f.metadata["range"]
            if not isinstance(value, int | float) or value != value:
                raise ConfigError(f"HydroParams.{f.name} = {value!r} is not a number ({f.metadata['unit']})")
            if not low <= value <= high:
                raise ConfigError(
                    f"HydroParams.{f.name} = {value:g} {f.metadata['unit']} is outside its plausible range "
                    f"[{low:g}, {high:g}] ({f.metadata['doc']})"
                )

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """All parameter names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def spec(cls) -> list[dict[str, Any]]:
        """One row per parameter: name, unit, default, low, high, description."""
        return [
            {
                "name": f.name,
                "unit": f.metadata["unit"],
                "default": f.default,
                "low": f.metadata["range"][0],
                "high": f.metadata["range"][1],
                "description": f.metadata["doc"],
            }
            for f in dataclasses.fields(cls)
        ]

    @classmethod
    def bounds(cls, name: str) -> tuple[float, float]:
        """Plausible range of parameter ``name``."""
        cls._check_names([name])
        return next(f.metadata["range"] for f in dataclasses.fields(cls) if f.name == name)

    @classmethod
    def _check_names(cls, names: Any) -> None:
        valid = cls.names()
        unknown = [n for n in names if n not in valid]
        if unknown:
            raise ConfigError(
                f"unknown HydroParams entr{'y' if len(unknown) == 1 else 'ies'} {unknown}; "
                f"valid: {', '.join(valid)}"
            )

    def replace(self, **overrides: float) -> HydroParams:
        """A copy with ``overrides`` applied; unknown names and out-of-range values raise ConfigError."""
        self._check_names(overrides)
        return dataclasses.replace(self, **{k: float(v) for k, v in overrides.items()})

    def scaled(self, **factors: float) -> HydroParams:
        """A copy with entries multiplied by ``factors`` (e.g. ``thrust_gain=0.7``)."""
        self._check_names(factors)
        return self.replace(**{k: getattr(self, k) * v for k, v in factors.items()})

    def to_dict(self) -> dict[str, float]:
        """Plain ``name -> value`` mapping."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, float]) -> HydroParams:
        """Inverse of :meth:`to_dict`; missing entries take their defaults."""
        return cls().replace(**values)

    def thrust_scale(self, flipper: str) -> float:
        """Per-flipper thrust gain factor of ``flipper``."""
        return getattr(self, f"thrust_scale_{flipper}")

    def mount_error(self, flipper: str) -> float:
        """Angle of ``flipper``'s plate relative to its hinge's zero, radians (tip down positive)."""
        return getattr(self, f"mount_error_{flipper}")

    @property
    def current(self) -> tuple[float, float, float]:
        """Mean water current velocity, world frame, m/s."""
        return (self.current_x, self.current_y, self.current_z)
