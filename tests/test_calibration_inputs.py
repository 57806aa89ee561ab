"""Calibration's bad input: each refused with a message naming what and where, and nothing overwritten.

Logs with missing columns, NaN rows, other active flippers or another control period; unknown parameter
names, empty or inverted ranges, ranges outside an entry's own; an output directory that holds another
calibration or other files; a robot factory without the opt-in."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sim.errors import ConfigError, LogSchemaError
from sim.logs import read_log, write_log
from sim.replay import load_logged_episodes
from transfer.calibration import (
    CalibrationDirError,
    calibrate,
    calibration_from_yaml,
    collect_logs,
    load_calibration_config,
    read_calibrated,
)

TINY = """
parameters:
  thrust_gain: [0.1, 1.0]
search: {trials: 4, batch_size: 2, startup_trials: 2}
held_out: 1
"""


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 3-period episodes of the `mild` target."""
    folder = tmp_path_factory.mktemp("logs")
    collect_logs("mild", 3, folder, length=3, seed=0)
    return folder / "episodes.parquet"


def _edited(logs: Path, tmp_path: Path, edit: Callable[[pd.DataFrame], pd.DataFrame]) -> Path:
    df = read_log(logs)
    df = edit(df.copy())
    out = tmp_path / "edited.parquet"
    df.to_parquet(out, index=False)
    return out


# ---------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    ("parameters", "message"),
    [
        ("thrust_gian: [0.1, 1.0]", r"unknown HydroParams entry 'thrust_gian'; valid: drag_coef_surge"),
        ("thrust_gain: [0.4, 0.4]", r"empty range \[0.4, 0.4\]; give low < high"),
        ("thrust_gain: [1.0, 0.2]", r"inverted range \[1, 0.2\]; give low < high"),
        ("thrust_gain: [0.05, 1.0]", r"leaves the entry's plausible range \[0.1, 2\]"),
        ("thrust_gain: [0.1]", r"a range is \[low, high\]"),
        ("buoyancy_height: {low: 0.0, high: 0.01, log: true}", r"log: true needs low > 0"),
    ],
)
def test_bad_parameter_entries_name_file_line_and_field(
    tmp_path: Path, parameters: str, message: str
) -> None:
    path = tmp_path / "cal.yaml"
    path.write_text(f"description: x\nparameters:\n  {parameters}\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_calibration_config(path)
    assert f"{path}:3: parameters." in str(info.value)


def test_other_bad_config_fields() -> None:
    with pytest.raises(ConfigError, match=r"parameters: name at least one HydroParams entry"):
        calibration_from_yaml("parameters: {}\n")
    with pytest.raises(
        ConfigError, match=r"<string>:3: objective.weights: Value|unknown signal\(s\) \['yaw'\]"
    ):
        calibration_from_yaml("parameters: {thrust_gain: [0.1, 1]}\nobjective:\n  weights: {yaw: 1}\n")
    with pytest.raises(ConfigError, match=r"search.sampler: Input should be 'tpe' or 'cmaes'"):
        calibration_from_yaml("parameters: {thrust_gain: [0.1, 1]}\nsearch: {sampler: grid}\n")
    with pytest.raises(ConfigError, match=r"unknown field 'paramters'"):
        calibration_from_yaml("paramters: {thrust_gain: [0.1, 1]}\n")
    with pytest.raises(ConfigError, match=r"a calibration config is a YAML mapping"):
        calibration_from_yaml("- thrust_gain\n")
    with pytest.raises(ConfigError, match=r"source.hydro: .*outside its plausible range"):
        calibration_from_yaml("parameters: {thrust_gain: [0.1, 1]}\nsource: {hydro: {servo_gain: 500}}\n")


# ---------------------------------------------------------------------- logs


def test_a_log_missing_columns_names_them(logs: Path, tmp_path: Path) -> None:
    bad = _edited(logs, tmp_path, lambda df: df.drop(columns=["obs.depth", "cmd.back_left.phase"]))
    with pytest.raises(
        LogSchemaError, match=r"episode 0: missing columns \['obs.depth', 'cmd.back_left.phase'\]"
    ):
        load_logged_episodes([bad])
    bad = _edited(logs, tmp_path, lambda df: df.drop(columns=["meta.control_period"]))
    with pytest.raises(LogSchemaError, match=r"episode 0: missing column 'meta.control_period'"):
        load_logged_episodes([bad])


def test_a_nan_row_names_file_episode_step_and_column(logs: Path, tmp_path: Path) -> None:
    def edit(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[(df.episode == 1) & (df.step == 2), "obs.pitch"] = np.nan
        return df

    bad = _edited(logs, tmp_path, edit)
    with pytest.raises(
        LogSchemaError, match=r"edited.parquet', episode 1, step 2: column 'obs.pitch' is nan"
    ):
        load_logged_episodes([bad])


def test_logs_of_other_flippers_or_another_period_are_refused(logs: Path, tmp_path: Path) -> None:
    other = tmp_path / "six"
    from sim.robots import make_target_robot

    collect_logs(make_target_robot("mild", active_flippers=("middle_left", "back_left")), 1, other, length=2)
    with pytest.raises(
        LogSchemaError, match=r"recorded with active flippers \['middle_left', 'back_left'\], but"
    ):
        load_logged_episodes([logs, other / "episodes.parquet"])
    slow = tmp_path / "slow"
    collect_logs(make_target_robot("mild", control_period=0.5), 1, slow, length=2)
    with pytest.raises(LogSchemaError, match=r"recorded with control period 0.5 s, but .* has 1 s"):
        load_logged_episodes([logs, slow / "episodes.parquet"])
    with pytest.raises(
        LogSchemaError, match=r"control period 1 s, but the calibration's robot section has 0.5 s"
    ):
        load_logged_episodes([logs], control_period=0.5)

    def relabel(df: pd.DataFrame) -> pd.DataFrame:
        df["meta.control_period"] = 0.5  # but the time column says 1 s
        return df

    with pytest.raises(LogSchemaError, match=r"step 1: time 1 s is not step x control period \(1 x 0.5 s\)"):
        load_logged_episodes([_edited(logs, tmp_path, relabel)])


# ---------------------------------------------------------------------- output directories


def test_an_output_directory_holding_another_calibration_is_refused_untouched(
    logs: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cal"
    calibrate(logs, calibration_from_yaml(TINY), out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    other = calibration_from_yaml(TINY.replace("[0.1, 1.0]", "[0.1, 1.5]"))
    with pytest.raises(
        CalibrationDirError, match=r"holds another calibration .*the config differ\); nothing was"
    ):
        calibrate(logs, other, out)
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == before
    # the same config and logs resume: nothing left to do, the same best
    again = calibrate(logs, calibration_from_yaml(TINY), out)
    assert again.resumed and again.summary["trials_this_run"] == 0
    assert again.analysis.estimate == pytest.approx(read_calibrated(out) | {})  # same values as written
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(
        CalibrationDirError, match=r"is not empty and holds no calibration \(it has \['notes.txt'\]"
    ):
        calibrate(logs, calibration_from_yaml(TINY), stranger)
    assert sorted(p.name for p in stranger.iterdir()) == ["notes.txt"]


def test_bad_logs_touch_no_output(logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "never"
    with pytest.raises(ConfigError, match=r"held_out = 1 leaves none to fit|3 episode\(s\); held_out = 3"):
        calibrate(logs, calibration_from_yaml(TINY.replace("held_out: 1", "held_out: 3")), out)
    with pytest.raises(ConfigError, match=r"no such file or folder"):
        calibrate(tmp_path / "nothing", calibration_from_yaml(TINY), out)
    assert not out.exists()


# ---------------------------------------------------------------------- collect


def test_collect_refuses_imports_without_opt_in_and_never_overwrites(logs: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"would import and run code \(os:getcwd\); pass --allow-import"):
        collect_logs("import:os:getcwd", 1, tmp_path / "x")
    with pytest.raises(ConfigError, match=r"the factory returned str, not a sim Robot"):
        collect_logs("import:os:getcwd", 1, tmp_path / "x", allow_import=True)
    with pytest.raises(ConfigError, match=r"unknown; valid: source, real, parametric"):
        collect_logs("realistic", 1, tmp_path / "x")
    original = logs.read_bytes()
    with pytest.raises(ConfigError, match=r"episodes.parquet exists; collect into a new folder"):
        collect_logs("mild", 1, logs.parent)
    assert logs.read_bytes() == original
    assert not (tmp_path / "x").exists()


def test_collected_logs_follow_the_schema_and_reload(logs: Path) -> None:
    episodes = load_logged_episodes([logs])
    assert [ep.episode for ep in episodes] == [0, 1, 2]
    assert all(ep.length == 3 and ep.flippers == ("back_left", "back_right") for ep in episodes)
    assert episodes[0].truth["thrust_gain"] == pytest.approx(0.30)  # the `mild` target's, as recorded
    # the phases in the log equal the PLC's integral of the commanded frequency
    ep = episodes[1]
    f = ep.commands[:, [1, 5]]
    assert np.allclose(ep.states[1:, 9:11], 2 * np.pi * np.cumsum(f, axis=0))
    write_log(logs.parent / "copy.parquet", read_log(logs))  # the file is a valid log
