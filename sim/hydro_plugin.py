"""The swimmer's hydrodynamics plugin (``sim/models/aqua/hydrodynamics.c``): build, load, parameters.

The water's forces on the swimmer (hydrostatics with a free surface, Fossen's added-mass Coriolis terms,
body damping, the flipper plates' blade-element forces and the flippers' thrust) are a MuJoCo passive-force
plugin, ``swimgait.hydrodynamics``, so they run inside the compiled physics step and batched
``mujoco.rollout`` keeps working. Its equations are in ``sim/models/aqua/README.md``.

The plugin is compiled on first use with the system C compiler (``$CC``, else ``cc``/``gcc``/``clang``)
against the headers and library of the installed ``mujoco`` wheel, into the per-user cache that the fused
moment-matching kernel uses (``$SWIMGAIT_CACHE`` or ``~/.cache/swimgait``), keyed by the source, the
compiler and the MuJoCo version; later processes load the cached library. Without a compiler the swimmer
cannot be built, and :func:`load` raises :class:`~sim.errors.ConfigError` saying so.

The plugin reads its parameters from the model's numeric ``swimgait_hydro`` (:data:`PARAMS`, in the order
of the C enum), so they can change between control periods without recompiling (the gusts of the water do).
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import mujoco
import numpy as np

from sim._cbuild import build_library, compiler, compiler_version, load_library
from sim.errors import ConfigError

SOURCE = Path(__file__).parent / "models" / "aqua" / "hydrodynamics.c"
PLUGIN_NAME = "swimgait.hydrodynamics"
NUMERIC_NAME = "swimgait_hydro"
LAYOUT_VERSION = 2.0

PARAMS: tuple[str, ...] = (
    "version", "count", "rho", "g",
    "hx", "hy", "hz", "volume",
    "am_u", "am_v", "am_w", "ai_p", "ai_q", "ai_r", "coriolis",
    "dl_u", "dl_v", "dl_w", "dl_p", "dl_q", "dl_r",
    "dq_u", "dq_v", "dq_w", "dq_p", "dq_q", "dq_r",
    "current_x", "current_y", "current_z",
    "gust_x", "gust_y", "gust_z", "gust_rate_x", "gust_rate_y", "gust_rate_z", "gust_t0",
    "plate_cn", "plate_buoyancy",
    "thrust_gain", "thrust_exponent", "thrust_norm", "thrust_j0", "thrust_jexp", "thrust_lag", "tip_radius",
    "scale_front_left", "scale_front_right", "scale_middle_left", "scale_middle_right",
    "scale_back_left", "scale_back_right",
)
"""The plugin's parameter vector, in the order of the C enum (``P_*`` in ``hydrodynamics.c``)."""

INDEX: dict[str, int] = {name: i for i, name in enumerate(PARAMS)}
"""Position of each parameter in :data:`PARAMS`."""

_FLAGS = ["-O2", "-std=gnu11", "-fPIC", "-shared", "-fno-math-errno"]


def _mujoco_paths() -> tuple[Path, Path]:
    root = Path(mujoco.__file__).parent
    libs = sorted(root.glob("libmujoco.so*")) + sorted(root.glob("libmujoco*.dylib"))
    if not libs:
        raise ConfigError(f"the mujoco package at {root} has no libmujoco shared library to link against")
    return root / "include", libs[0]


def build(force: bool = False) -> Path:
    """Compile the plugin for this machine (or find it in the cache); returns the shared library's path.

    Raises:
        ConfigError: no C compiler, or the compilation failed (with the compiler's message).
    """
    cc = compiler()
    if cc is None:
        raise ConfigError(
            "the swimmer's hydrodynamics plugin needs a C compiler ($CC, cc, gcc or clang) to be built once; "
            "install one (Debian: apt-get install gcc)"
        )
    include, lib = _mujoco_paths()
    key = (SOURCE.read_bytes() + " ".join(_FLAGS).encode() + compiler_version(cc).encode()
           + mujoco.__version__.encode())
    args = [*_FLAGS, f"-I{include}", str(SOURCE), str(lib), f"-Wl,-rpath,{lib.parent}", "-lm"]
    try:
        return build_library(cc, SOURCE, "hydrodynamics", key, [args], force=force)
    except RuntimeError as exc:
        raise ConfigError(str(exc)) from None


@functools.lru_cache(maxsize=1)
def load() -> ctypes.CDLL:
    """Build (once) and register the plugin with MuJoCo; returns the library (for its helpers)."""
    lib = load_library(build, lambda path: ctypes.CDLL(str(path)))  # a damaged cached file is rebuilt
    mujoco.mj_loadPluginLibrary(lib._name)
    lib.swimgait_servo_reference.restype = None
    lib.swimgait_servo_reference.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_long] * 2 + [
        ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_double
    ]
    return lib


def servo_reference(target: np.ndarray, speed: np.ndarray, position: np.ndarray, velocity: np.ndarray,
                    max_speed: float, max_accel: float, dt: float) -> np.ndarray:
    """The servos' reference: the PLC target, followed within a speed and an acceleration limit.

    Where the target moves within both limits the reference is the target itself; a step of the command
    becomes a ramp that brakes to arrive without overshoot.

    Args:
        target: `n x k` float64 C-contiguous targets, radians, one row per physics step (overwritten with
            the reference's position).
        speed: `n x k` the targets' speed, rad/s (overwritten with the reference's speed).
        position: `k` reference positions at the start, radians (updated to the end).
        velocity: `k` reference speeds at the start, rad/s (updated to the end).
        max_speed: rad/s.
        max_accel: rad/s^2.
        dt: physics step, seconds.

    Returns:
        `n x k` the reference's acceleration, rad/s^2.
    """
    lib = load()
    n, k = target.shape
    for a in (target, speed, position, velocity):
        assert a.dtype == np.float64 and a.flags.c_contiguous
    accel = np.empty_like(target)
    for j in range(k):
        y = ctypes.c_double(position[j])
        v = ctypes.c_double(velocity[j])
        lib.swimgait_servo_reference(target.ctypes.data + 8 * j, speed.ctypes.data + 8 * j,
                                     accel.ctypes.data + 8 * j, n, k, ctypes.byref(y), ctypes.byref(v),
                                     float(max_speed), float(max_accel), float(dt))
        position[j], velocity[j] = y.value, v.value
    return accel


def parameter_vector(values: dict[str, float]) -> np.ndarray:
    """The numeric ``swimgait_hydro`` from named values (every name of :data:`PARAMS` but the first two)."""
    missing = [n for n in PARAMS[2:] if n not in values]
    extra = [n for n in values if n not in INDEX]
    if missing or extra:
        raise ConfigError(f"plugin parameters: missing {missing}, unknown {extra}")
    vec = np.zeros(len(PARAMS))
    vec[0], vec[1] = LAYOUT_VERSION, len(PARAMS)
    for name, value in values.items():
        vec[INDEX[name]] = value
    return vec


__all__ = ["INDEX", "NUMERIC_NAME", "PARAMS", "PLUGIN_NAME", "build", "load", "parameter_vector",
           "servo_reference"]
