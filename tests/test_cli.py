"""The swimgait command line (typer's CliRunner), on good and bad input."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from transfer.cli import app

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"
runner = CliRunner()


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke study, run through the CLI (or found finished, shared with the other test modules)."""
    out = tmp_path_factory.getbasetemp() / "smoke-full"
    res = runner.invoke(app, ["run", str(SMOKE), "--output", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    return out


def test_help_and_version() -> None:
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for command in ("run", "validate", "table", "plot", "render", "status"):
        assert command in res.output
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and "swimgait" in res.output
    assert "<bool>" not in runner.invoke(app, ["--help"]).output  # flags take no value
    assert "--allow-import" in runner.invoke(app, ["run", "--help"]).output


def test_the_demo_has_help_and_makes_no_directory_of_it(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "sim.demo", "--help"], cwd=tmp_path, capture_output=True, text=True, check=True
    )
    assert "usage: python -m sim.demo" in out.stdout and list(tmp_path.iterdir()) == []


def test_validate_prints_the_resolved_study() -> None:
    res = runner.invoke(app, ["validate", str(ROOT / "studies" / "table1.yaml"), "--set", "seeds=4"])
    assert res.exit_code == 0, res.output
    assert "# hash:" in res.output and "target x96" in res.output


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("tasks: [1, 3\n", "broken YAML"),
        ("setups: [REAL-RAND/RANDOM]\n",
         "'RAND', 'SIM-FROM-SIM', 'SIM-FROM-REAL', 'SIM-CAL-FROM-SIM' or 'SIM-CAL-FROM-REAL'"),
        ("tasks: [42]\n", "valid tasks"),
        ("target: {profile: lake}\n", "valid profiles"),
        ("learing: {target_iterations: 2}\n", "valid fields here"),
        ("learning: {target_iterations: -2}\n", "greater than 0"),
    ],
)
def test_bad_study_exits_2_with_a_clear_message(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    res = runner.invoke(app, ["run", str(path), "--output", str(out), "--no-progress"])
    assert res.exit_code == 2
    assert f"{path}:" in res.output and expected in res.output
    assert not out.exists()


def test_bad_flags(tmp_path: Path) -> None:
    res = runner.invoke(app, ["run", str(SMOKE), "--set", "learning.target_iterations"])
    assert res.exit_code == 2 and "key.path=value" in res.output
    res = runner.invoke(app, ["run", str(SMOKE), "--executor", "dask", "-o", str(tmp_path / "x")])
    assert res.exit_code == 2 and "process" in res.output
    res = runner.invoke(app, ["run", "--resume", str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and "results directory" in res.output
    res = runner.invoke(app, ["table", str(tmp_path)])
    assert res.exit_code == 2 and "not a swimgait results directory" in res.output


def test_run_into_another_studys_results_is_refused(results: Path) -> None:
    before = (results / "study.yaml").read_text()
    res = runner.invoke(
        app, ["run", str(SMOKE), "--output", str(results), "--set", "seeds=2", "--no-progress"]
    )
    assert res.exit_code == 2 and "holds another study" in res.output
    assert (results / "study.yaml").read_text() == before


def test_rerun_and_resume_skip_finished_work(results: Path) -> None:
    res = runner.invoke(app, ["run", "--resume", str(results), "--no-progress", "--no-report"])
    assert res.exit_code == 0, res.output
    assert "0 unit(s) run" in res.output
    res = runner.invoke(app, ["status", str(results)])
    assert res.exit_code == 0 and "units finished" in res.output


def test_table_and_plot(results: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, ["table", str(results), "--n-boot", "200"])
    assert res.exit_code == 0, res.output
    assert "Table I" in res.output and "7.84" in res.output and "REAL-RAND" in res.output
    assert (results / "report" / "table1.md").exists() and (results / "report" / "table1.csv").exists()
    elsewhere = tmp_path / "tables"
    before = (results / "report" / "table1.md").stat().st_mtime_ns
    res = runner.invoke(app, ["table", str(results), "--n-boot", "200", "-o", str(elsewhere)])
    assert res.exit_code == 0, res.output
    assert (elsewhere / "table1.md").exists() and (elsewhere / "table1.csv").exists()
    assert (results / "report" / "table1.md").stat().st_mtime_ns == before  # the results' report untouched
    res = runner.invoke(app, ["plot", str(results), "--iterations", "1,2", "--output", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000
    assert (tmp_path / "trajectories_task1.png").exists() and (tmp_path / "setups_task1.png").exists()
    res = runner.invoke(app, ["plot", str(results), "--iterations", "1,99", "--output", str(tmp_path)])
    assert res.exit_code == 2 and "not recorded" in res.output
    res = runner.invoke(app, ["plot", str(results), "--setup", "SIM-ALL/RAND", "--output", str(tmp_path)])
    assert res.exit_code == 2 and "not in these results" in res.output


def test_plot_says_what_it_cannot_draw_from_records_only(results: Path, tmp_path: Path) -> None:
    import shutil

    bare = tmp_path / "records-only"
    shutil.copytree(results, bare, ignore=shutil.ignore_patterns("episodes", "report"))
    res = runner.invoke(app, ["plot", str(bare)])
    assert res.exit_code == 0, res.output
    assert (bare / "report" / "learning_curves.png").exists()
    assert "not drawn: trajectories_task1.png" in res.output and "keeps no episode logs" in res.output
    res = runner.invoke(app, ["table", str(bare), "--n-boot", "100"])
    assert res.exit_code == 0, res.output


def test_render(results: Path, tmp_path: Path) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    image = tmp_path / "film.png"
    res = runner.invoke(
        app,
        [
            "render",
            str(results),
            "--task",
            "1",
            "--setup",
            "REAL-RAND/RAND",
            "--iteration",
            "2",
            "--output",
            str(image),
        ],
    )
    assert res.exit_code == 0, res.output
    assert image.stat().st_size > 1000
    res = runner.invoke(
        app, ["render", str(results), "--task", "1", "--setup", "REAL-RAND/RAND", "--iteration", "40"]
    )
    assert res.exit_code == 2 and "was not recorded" in res.output
    res = runner.invoke(
        app, ["render", str(results), "--task", "5", "--setup", "REAL-RAND/RAND", "--iteration", "1"]
    )
    assert res.exit_code == 2 and "not in this study" in res.output
    named = tmp_path / "named.png"
    res = runner.invoke(
        app,
        ["render", str(results), "--task", "u_turn", "--setup", "REAL-RAND/RAND", "--iteration", "1", "-o",
         str(named)],
    )
    assert res.exit_code == 0 and named.exists(), res.output
    res = runner.invoke(
        app,
        ["render", str(results), "--task", "no_such_task", "--setup", "REAL-RAND/RAND", "--iteration", "1"],
    )
    assert res.exit_code == 2 and "valid tasks" in res.output


def test_a_video_without_its_backend_is_a_clear_error(tmp_path: Path, monkeypatch) -> None:
    import importlib.util

    from sim.errors import ConfigError
    from sim.render import check_video_backend

    real = importlib.util.find_spec
    def find_spec(name: str, *args):
        return None if name in ("imageio_ffmpeg", "av") else real(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    with pytest.raises(ConfigError, match=r"pip install 'swimgait\[video\]'"):
        check_video_backend(tmp_path / "x.mp4")
    check_video_backend(tmp_path / "x.gif")  # Pillow comes with matplotlib
    with pytest.raises(ConfigError, match="unknown format"):
        check_video_backend(tmp_path / "x.flv")
