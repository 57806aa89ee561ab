"""The calibration config: what a calibration YAML may say, validated with pydantic.

A calibration YAML names the :class:`~sim.hydro.HydroParams` entries to fit, each with its search range
(inside the entry's own plausible range); every other entry stays at the source simulator's value (the
defaults, with ``source.hydro`` overrides). It also sets the objective's weights, the sampler and the
budget. Order of precedence: built-in defaults < the YAML < ``swimgait calibrate`` flags (``--workers``).

Errors name the file, the line and the field, and say what is valid::

    cal.yaml:4: parameters.thrust_gain: empty range [0.4, 0.4]; give low < high

A config is data: nothing in it imports or runs code.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sim.discrepancy import SIGNALS, default_noise
from sim.errors import ConfigError
from sim.hydro import FLIPPERS, HydroParams

__all__ = ["CalibrationConfig", "ParameterRange", "calibration_from_yaml", "load_calibration_config"]

_FORBID = ConfigDict(extra="forbid", frozen=True)


def _check_hydro_name(name: str) -> None:
    if name not in HydroParams.names():
        raise ValueError(f"unknown HydroParams entry {name!r}; valid: {', '.join(HydroParams.names())}")


class ParameterRange(BaseModel):
    """The search range of one fitted parameter (its unit: ``HydroParams.spec()``).

    Args:
        low: lower end.
        high: upper end (> low).
        log: search on a log scale (needs low > 0).
    """

    model_config = _FORBID

    low: float
    high: float
    log: bool = False

    @model_validator(mode="before")
    @classmethod
    def _short_form(cls, value: Any) -> Any:
        if isinstance(value, list | tuple):
            if len(value) != 2:
                raise ValueError(f"a range is [low, high] (got {list(value)})")
            return {"low": value[0], "high": value[1]}
        return value

    @model_validator(mode="after")
    def _ordered(self) -> ParameterRange:
        if not (self.low == self.low and self.high == self.high):
            raise ValueError(f"range [{self.low}, {self.high}] is not a pair of numbers")
        if self.low == self.high:
            raise ValueError(f"empty range [{self.low:g}, {self.high:g}]; give low < high")
        if self.low > self.high:
            raise ValueError(f"inverted range [{self.low:g}, {self.high:g}]; give low < high")
        if self.log and self.low <= 0:
            raise ValueError(f"log: true needs low > 0 (got [{self.low:g}, {self.high:g}])")
        return self


class SourceSection(BaseModel):
    """The source simulator the fit starts from and keeps for every entry it does not fit."""

    model_config = _FORBID

    hydro: dict[str, float] = Field(default_factory=dict, description="HydroParams overrides (name: value)")

    @field_validator("hydro")
    @classmethod
    def _valid(cls, value: dict[str, float]) -> dict[str, float]:
        for name in value:
            _check_hydro_name(name)
        try:
            HydroParams().replace(**value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return value


class RobotSection(BaseModel):
    """What the logs must have been recorded with (None: whatever the logs agree on)."""

    model_config = _FORBID

    active_flippers: tuple[Literal[FLIPPERS], ...] | None = None  # type: ignore[valid-type]
    control_period: float | None = Field(None, gt=0, description="seconds per command")


class ObjectiveSection(BaseModel):
    """The trajectory discrepancy (:mod:`sim.discrepancy`)."""

    model_config = _FORBID

    weights: dict[str, float] = Field(
        default_factory=lambda: dict.fromkeys(SIGNALS, 1.0),
        description="weight of each signal (rates, angles, depth, encoders); missing: 0",
    )
    noise: dict[str, float] = Field(
        default_factory=default_noise,
        description="each signal's sensor noise standard deviation (rad/s, rad, m, rad): the residuals' unit",
    )
    shooting_horizon: int | None = Field(
        None, ge=1, description="multiple shooting: restart from the logged state every this many periods"
    )

    @field_validator("weights")
    @classmethod
    def _weights(cls, value: dict[str, float]) -> dict[str, float]:
        unknown = [k for k in value if k not in SIGNALS]
        if unknown:
            raise ValueError(f"unknown signal(s) {unknown}; valid: {', '.join(SIGNALS)}")
        bad = {k: v for k, v in value.items() if not (v >= 0 and v < float("inf"))}
        if bad:
            raise ValueError(f"weights {bad} must be finite and >= 0")
        if sum(value.values()) <= 0:
            raise ValueError("at least one weight must be > 0")
        return value

    @field_validator("noise")
    @classmethod
    def _noise(cls, value: dict[str, float]) -> dict[str, float]:
        unknown = [k for k in value if k not in SIGNALS]
        if unknown:
            raise ValueError(f"unknown signal(s) {unknown}; valid: {', '.join(SIGNALS)}")
        bad = {k: v for k, v in value.items() if not (v > 0 and v < float("inf"))}
        if bad:
            raise ValueError(f"noise levels {bad} must be finite and > 0")
        return {**default_noise(), **value}


_LEGACY_START = "middle"
"""Where CMA-ES started before ``search.start`` existed (an identity leaves ``start`` out while it has this
value, so results made then keep their hashes)."""


class SearchSection(BaseModel):
    """The optuna search."""

    model_config = _FORBID

    sampler: Literal["tpe", "cmaes"] = Field("tpe", description="optuna sampler: TPE (default) or CMA-ES")
    seed: int = Field(0, ge=0, description="seed of the sampler (the replay itself is deterministic)")
    trials: int = Field(200, ge=1, le=100_000, description="budget: trials (parameter settings) in all")
    batch_size: int = Field(
        4,
        ge=1,
        le=256,
        description="trials proposed together and evaluated in parallel; the results depend "
        "on it, not on the number of workers",
    )
    startup_trials: int = Field(16, ge=1, description="random trials before TPE models the results")
    patience: int | None = Field(
        None, ge=1, description="stop when the best has not improved for this many trials (None: never)"
    )
    popsize: int | None = Field(None, ge=2, description="CMA-ES population (None: its default)")
    start: Literal["source", "middle"] = Field(
        "source",
        description="where CMA-ES's search distribution is centred at first: the source's values "
        "(clipped into the ranges; the default) or the ranges' middle (optuna's own default, which "
        "calibrations before this option used); its step is a sixth of each range either way. TPE "
        "ignores it: its first startup_trials are random. The source is trial 0 with either sampler",
    )


class ReportSection(BaseModel):
    """How the report judges the fit."""

    model_config = _FORBID

    near_optimum: float = Field(
        0.1, gt=0, description="trials within this relative objective increase of the best give the spread"
    )
    identifiability_step: float = Field(
        0.1, gt=0, le=1, description="relative parameter change an identifiable parameter must be pinned to"
    )
    identifiability_rise: float = Field(
        0.05, gt=0, description="relative objective rise that such a change must cause (others re-fitted)"
    )
    correlation_limit: float = Field(0.95, gt=0, lt=1, description="|correlation| that flags a pair")
    misspecification_ratio: float = Field(
        3.0, gt=1, description="held-out residual RMS, in sensor-noise units, above which the fit is flagged"
    )


class ExecutionSection(BaseModel):
    """Where trials run (does not change the results)."""

    model_config = _FORBID

    executor: Literal["serial", "process", "ray"] = "process"
    workers: int = Field(1, ge=1, le=256, description="processes (or Ray tasks) evaluating trials at once")
    address: str | None = Field(None, description="Ray cluster address (executor: ray; None: a local Ray)")


class CalibrationConfig(BaseModel):
    """A calibration (see the module docstring)."""

    model_config = _FORBID

    description: str = ""
    parameters: dict[str, ParameterRange] = Field(description="HydroParams entries to fit: name: [low, high]")
    source: SourceSection = SourceSection()
    robot: RobotSection = RobotSection()
    objective: ObjectiveSection = ObjectiveSection()
    search: SearchSection = SearchSection()
    held_out: int = Field(2, ge=1, description="episodes kept out of the fit (the last ones, in log order)")
    report: ReportSection = ReportSection()
    execution: ExecutionSection = ExecutionSection()

    @field_validator("parameters")
    @classmethod
    def _parameters(cls, value: dict[str, ParameterRange]) -> dict[str, ParameterRange]:
        if not value:
            raise ValueError("name at least one HydroParams entry to fit")
        for name, rng in value.items():
            try:
                _check_hydro_name(name)
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None
            low, high = HydroParams.bounds(name)
            if rng.low < low or rng.high > high:
                raise ValueError(
                    f"{name}: range [{rng.low:g}, {rng.high:g}] leaves the entry's plausible range "
                    f"[{low:g}, {high:g}] ({HydroParams.spec()[HydroParams.names().index(name)]['unit']})"
                )
        return value

    def identity(self) -> dict[str, Any]:
        """Everything that determines the result: all but the description and where trials run."""
        data = self.model_dump(mode="json")
        data.pop("description")
        data.pop("execution")
        # search.start came later: a calibration that starts at the ranges' middle (as every one did before
        # it) keeps its hash
        if data["search"].get("start") == _LEGACY_START:
            data["search"].pop("start")
        return data

    def hash(self, logs_digest: str) -> str:
        """SHA-256 (16 hex characters) of :meth:`identity` and the logs' digest."""
        text = json.dumps({"config": self.identity(), "logs": logs_digest}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_yaml(self) -> str:
        """The resolved config (every default written out); loads back to an equal config."""
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# ------------------------------------------------------------------------ YAML with line numbers


def _marks(node: yaml.Node, path: tuple = (), out: dict | None = None) -> dict:
    out = {} if out is None else out
    out.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            _marks(value_node, (*path, key_node.value), out)
            out[(*path, key_node.value)] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _marks(item, (*path, i), out)
    return out


def _message(exc: ValidationError, source: str, marks: dict) -> str:
    lines = []
    for err in exc.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and "[" in p))
        dotted = ".".join(str(p) for p in loc) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = f"unknown field {loc[-1]!r}"
        elif "input" in err and err["type"] != "missing" and not isinstance(err["input"], dict | list):
            msg = f"{msg} (got {err['input']!r})"
        head = msg.split(":", 1)[0]
        if (*loc, head) in marks:  # a mapping's validator naming the key it refuses
            loc, msg = (*loc, head), msg.split(":", 1)[1].strip()
            dotted = ".".join(str(p) for p in loc)
        cut = loc
        while cut and cut not in marks:
            cut = cut[:-1]
        where = f"{source}:{marks[cut]}" if cut in marks else source
        lines.append(f"{where}: {dotted}: {msg}")
    return "invalid calibration config:\n  " + "\n  ".join(lines)


def calibration_from_yaml(text: str, *, source: str = "<string>") -> CalibrationConfig:
    """Validate a calibration config given as YAML text (see :func:`load_calibration_config`)."""
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark is not None else source
        raise ConfigError(f"{where}: broken YAML: {getattr(exc, 'problem', None) or exc}") from None
    except RecursionError:
        raise ConfigError(f"{source}: the YAML nests too deeply to be a calibration config") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: a calibration config is a YAML mapping with at least `parameters:` "
            f"(got {type(data).__name__})"
        )
    try:
        return CalibrationConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_message(exc, source, _marks(node) if node is not None else {})) from None


def load_calibration_config(path: str | Path) -> CalibrationConfig:
    """Load and validate a calibration YAML.

    Raises:
        ConfigError: unreadable or broken YAML, or an invalid field (file, line, field, what is valid).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the calibration config ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: the calibration config is not UTF-8 text") from None
    return calibration_from_yaml(text, source=str(path))
