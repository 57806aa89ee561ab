"""`swimgait collect` and `swimgait calibrate` on good and bad input; a study naming the calibrated file."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from sim.replay import load_logged_episodes
from transfer.cli import app
from transfer.study import study_from_yaml

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

CONFIG = """
parameters:
  thrust_gain: [0.1, 1.0]
search: {trials: 4, batch_size: 2, startup_trials: 2}
held_out: 1
"""


def test_collect_then_calibrate_then_a_study_sources_the_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["collect", "--robot", "mild", "--episodes", "2", "--length", "3", "-o", "logs"])
    assert res.exit_code == 0, res.output
    assert "2 episode(s) of 3 period(s) from mild" in res.output
    episodes = load_logged_episodes([tmp_path / "logs" / "episodes.parquet"])
    assert len(episodes) == 2 and episodes[0].length == 3

    (tmp_path / "cal.yaml").write_text(CONFIG)
    res = runner.invoke(app, ["calibrate", "logs", "--config", "cal.yaml", "-o", "cal", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "held-out objective" in res.output and "calibrated: cal/calibrated.yaml" in res.output

    smoke = (ROOT / "studies" / "smoke.yaml").read_text()
    study = study_from_yaml(smoke + "\nsource:\n  hydro: cal/calibrated.yaml\n", source="s.yaml")
    from transfer.calibration import read_calibrated

    values = read_calibrated(tmp_path / "cal" / "calibrated.yaml")
    assert study.source.hydro == values and "thrust_gain" in values
    # the study's hash covers the values, not the path: the same values given inline hash the same
    inline = study_from_yaml(smoke + f"\nsource:\n  hydro: {values}\n", source="s.yaml")
    assert inline.hash() == study.hash()
    with pytest.raises(
        ValueError, match=r"s.yaml:\d+: source.hydro: calibrated parameters 'nope.yaml' cannot be"
    ):
        study_from_yaml(smoke + "\nsource:\n  hydro: nope.yaml\n", source="s.yaml")


def test_cli_bad_input_exits_2_with_the_reason(tmp_path: Path) -> None:
    res = runner.invoke(app, ["collect", "--robot", "import:os:getcwd", "-o", str(tmp_path / "l")])
    assert res.exit_code == 2 and "pass --allow-import" in res.output
    res = runner.invoke(app, ["collect", "--robot", "mild", "--episodes", "0", "-o", str(tmp_path / "l")])
    assert res.exit_code == 2 and "record at least one episode" in res.output
    (tmp_path / "bad.yaml").write_text("parameters:\n  thrust_gain: [1.0, 0.5]\n")
    res = runner.invoke(
        app, ["calibrate", str(tmp_path), "--config", str(tmp_path / "bad.yaml"), "-o", str(tmp_path / "c")]
    )
    assert res.exit_code == 2 and "bad.yaml:2: parameters.thrust_gain: inverted range [1, 0.5]" in res.output
    assert not (tmp_path / "c").exists()
    res = runner.invoke(app, ["--help"])
    assert "collect" in res.output and "calibrate" in res.output


def test_collect_runs_a_saved_policy(tmp_path: Path) -> None:
    unit = ROOT / "results" / "quickstart" / "units" / "sim-from-sim_task1_seed0"
    policy = unit / "policies" / "iter_001.json"
    res = runner.invoke(app, ["collect", "--robot", "mild", "--episodes", "1", "--length", "2", "--commands",
                              str(policy), "-o", str(tmp_path / "p")])
    assert res.exit_code == 0, res.output
    from sim.logs import read_log

    log = read_log(tmp_path / "p" / "episodes.parquet")
    assert set(log["meta.commands"]) == {"policy:iter_001.json"}
    (tmp_path / "bad.json").write_text("[1, 2]")
    res = runner.invoke(app, ["collect", "--robot", "mild", "--commands", str(tmp_path / "bad.json"), "-o",
                              str(tmp_path / "q")])
    assert res.exit_code == 2 and "a policy JSON is a mapping" in res.output
