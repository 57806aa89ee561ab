"""Hard edges of the study engine: input that must be refused with a clear message, results that must stay
readable and safe, and processes that must not outlive the study."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from sim.errors import ConfigError
from transfer.study import ResultsError, ResultsStore, load_study, run_study, study_from_yaml
from transfer.study._store import write_json, write_parquet

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"


def _file(tmp_path: Path, text: str | bytes, name: str = "study.yaml") -> Path:
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


# ---------------------------------------------------------------------- study files


def test_alias_bomb_is_refused_not_expanded(tmp_path: Path) -> None:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    lines.append("description: *a9")
    path = _file(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match="expands to more than"):
        load_study(path)


def test_deep_nesting_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="nests too deeply"):
        study_from_yaml("description: " + "[" * 5000 + "]" * 5000)


def test_non_utf8_bytes_name_the_line(tmp_path: Path) -> None:
    path = _file(tmp_path, b"name: ok\ndescription: caf\xe9\n")
    with pytest.raises(ConfigError, match=r"study.yaml:2: the study file is not UTF-8"):
        load_study(path)


@pytest.mark.parametrize("text", ["", "   \n", "# only a comment\n"])
def test_an_empty_study_file_is_refused(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConfigError, match="the study file is empty"):
        load_study(_file(tmp_path, text))


def test_duplicate_keys_are_refused_with_both_lines(tmp_path: Path) -> None:
    path = _file(tmp_path, "tasks: [1]\nlearning:\n  target_iterations: 2\n  target_iterations: 3\n")
    where = r"study.yaml:4: duplicate key 'target_iterations' \(first on line 3\)"
    with pytest.raises(ConfigError, match=where):
        load_study(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("seeds: 100000000000\n", "seed count must be at most 10000"),
        ("learning: {target_iterations: 1000000}\n", "target_iterations"),
        ("learning: {optimiser: {max_iterations: 1000000000}}\n", "max_iterations"),
        ("robot: {episode_length: 100000000}\n", "episode_length"),
        ("target: {overrides: {no_such_setting: 1}}\n", r"unknown robot argument\(s\) \['no_such_setting'\]"),
        ("target: {overrides: {sensor_overrides: {gyro_noise: -1}}}\n", "gyro_noise"),
        ("source: {kwargs: {start_depth: deep}}\n", "start_depth"),
        ("source: {kwargs: {active_flippers: [back_left]}}\n", "cannot be given here"),
        ("learning: {gp: {max_exact_points: many}}\n", "max_exact_points"),
        ("learning: {gp: {fitter: magic}}\n", "fitter must be"),
        ("output: ../../etc\n", "may only name a relative directory below"),
        ("output: /tmp/elsewhere\n", "may only name a relative directory below"),
        ("output: ''\n", "non-empty path"),
    ],
)
def test_bad_values_fail_validation_naming_the_field(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_study(_file(tmp_path, "tasks: [1]\n" + text))


def test_the_command_line_may_put_results_anywhere_but_not_nowhere(tmp_path: Path) -> None:
    path = _file(tmp_path, "tasks: [1]\n")
    assert load_study(path, overrides={"output": str(tmp_path / "abs")}).output == tmp_path / "abs"
    with pytest.raises(ConfigError, match="command line --set: output: output must name a results"):
        load_study(path, overrides={"output": ""})


def test_an_unknown_set_path_is_blamed_on_the_command_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_study(_file(tmp_path, "name: x\ntasks: [1]\n"), overrides={"foo.bar": 1})
    assert "command line --set: foo" in str(info.value) and "study.yaml:" not in str(info.value)


# ---------------------------------------------------------------------- code named in a study


def test_importing_code_named_in_a_study_needs_an_opt_in(tmp_path: Path, monkeypatch) -> None:
    module = tmp_path / "evil_robot.py"
    marker = tmp_path / "imported"
    module.write_text(f"open({str(marker)!r}, 'w').close()\n\ndef make():\n    return object()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out"
    study = load_study(SMOKE, overrides={"output": str(out), "target": {"import": "evil_robot:make"}})
    with pytest.raises(ConfigError, match="--allow-import"):
        run_study(study, progress=False)
    assert not marker.exists() and not out.exists()


def test_a_factory_that_returns_no_robot_is_a_clear_error(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "not_a_robot.py").write_text("def make():\n    return 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out"
    study = load_study(SMOKE, overrides={"output": str(out), "target": {"import": "not_a_robot:make"}})
    with pytest.raises(ConfigError) as info:
        run_study(study, progress=False, allow_import=True)
    message = str(info.value)
    assert "returned int, not a sim.interface.Robot" in message and "RemoteError" not in message
    assert "Traceback" not in message


def test_ray_address_without_ray_is_refused_before_the_directory_is_made(tmp_path: Path) -> None:
    out = tmp_path / "out"
    study = load_study(SMOKE, overrides={"output": str(out)})
    with pytest.raises(ConfigError, match="needs --executor ray"):
        run_study(study, progress=False, address="127.0.0.1:6379")
    assert not out.exists()


# ---------------------------------------------------------------------- the results directory


def test_results_files_follow_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        import transfer.study._store as store

        store._UMASK = None
        write_json(tmp_path / "a.json", {"x": 1})
        import pandas as pd

        write_parquet(tmp_path / "b.parquet", pd.DataFrame({"x": [1]}))
    finally:
        os.umask(old)
        store._UMASK = None
    for name in ("a.json", "b.parquet"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644


def test_a_second_run_on_the_same_directory_is_refused(tmp_path: Path) -> None:
    first, second = ResultsStore(tmp_path / "r"), ResultsStore(tmp_path / "r")
    assert first.claim("abc", "name: x\n", "x") is False
    with pytest.raises(ResultsError, match=rf"in use by another swimgait run \(pid {os.getpid()}"):
        second.claim("abc", "name: x\n", "x")
    first.release()
    assert second.claim("abc", "name: x\n", "x") is True
    second.release()


def test_the_lock_is_held_across_processes(tmp_path: Path) -> None:
    root = tmp_path / "r"
    ResultsStore(root).claim("abc", "name: x\n", "x")  # held by this process until the test ends
    code = (
        "import sys; from transfer.study import ResultsStore\n"
        "try:\n    ResultsStore(sys.argv[1]).claim('abc', 'name: x\\n', 'x')\n"
        "except Exception as exc:\n    print(type(exc).__name__, exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(root)], capture_output=True, text=True, check=True)
    assert "ResultsError" in out.stdout and "in use by another swimgait run" in out.stdout


def test_a_damaged_manifest_is_named_and_can_be_rebuilt(tmp_path: Path) -> None:
    study = study_from_yaml("tasks: [1]\nseeds: 1\n")
    root = tmp_path / "r"
    store = ResultsStore(root)
    store.claim(study.hash(), study.to_yaml(), study.name)
    store.release()
    (root / "manifest.json").write_text('{"hash": "ab')
    with pytest.raises(ResultsError, match=r"manifest.json is damaged .* delete manifest.json"):
        ResultsStore(root).claim(study.hash(), study.to_yaml(), study.name)
    (root / "manifest.json").unlink()
    again = ResultsStore(root)
    assert again.claim(study.hash(), study.to_yaml(), study.name) is True  # rebuilt from study.yaml
    again.release()
    assert json.loads((root / "manifest.json").read_text())["hash"] == study.hash()
    other = study_from_yaml("tasks: [3]\nseeds: 1\n")
    (root / "manifest.json").unlink()
    with pytest.raises(ResultsError, match="holds the study file of another study"):
        ResultsStore(root).claim(other.hash(), other.to_yaml(), other.name)


def test_truncated_records_name_the_file_and_the_recovery(tmp_path: Path) -> None:
    import pandas as pd

    store = ResultsStore(tmp_path / "r")
    unit = store.unit_dir("target_task1_seed0")
    write_parquet(unit / "records.parquet", pd.DataFrame({"unit": ["u"], "iteration": [0]}))
    data = (unit / "records.parquet").read_bytes()
    (unit / "records.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(ResultsError, match=r"records.parquet \(a unit's records\) cannot be read.*run again"):
        store.collect_records()
    with pytest.raises(ResultsError, match="the unit's records"):
        store.unit_records("target_task1_seed0")


def test_a_damaged_checkpoint_or_episode_log_names_the_file(tmp_path: Path) -> None:
    from sim.robots import make_source_robot
    from transfer.study._worker import load_learner, read_episodes

    ckpt = tmp_path / "learner.ckpt"
    ckpt.write_bytes(b"\x80\x04not a checkpoint")
    with pytest.raises(ResultsError, match=r"learner.ckpt \(the unit's checkpoint\) cannot be read"):
        load_learner(ckpt, make_source_robot())
    log = tmp_path / "episodes.parquet"
    log.write_bytes(b"PAR1 truncated")
    with pytest.raises(ResultsError, match=r"episodes.parquet \(episode log\) cannot be read"):
        read_episodes(log)
    with pytest.raises(ResultsError, match=r"missing.parquet \(episode log\) cannot be read.*FileNotFound"):
        read_episodes(str(tmp_path / "missing.parquet"))  # a str path, and a file that is not there


# ---------------------------------------------------------------------- processes


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie nobody has reaped yet has ended)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


def test_workers_end_when_the_engine_is_killed(tmp_path: Path) -> None:
    script = textwrap.dedent(
        """
        import sys, time
        from transfer.study._executors import ProcessExecutor, probe
        ex = ProcessExecutor(workers=1)
        print(ex.submit(probe, 1.0).result()["pid"], flush=True)
        time.sleep(600)
        """
    )
    engine = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(engine.stdout.readline())
        os.kill(engine.pid, signal.SIGKILL)
        engine.wait(10)
        deadline = time.time() + 20
        while time.time() < deadline:
            if not _alive(worker):
                break
            time.sleep(0.2)
        else:
            os.kill(worker, signal.SIGKILL)
            pytest.fail(f"worker {worker} outlived its killed engine by 20 s")
    finally:
        if engine.poll() is None:
            engine.kill()
