"""A study whose target is served over the network (``target: {remote: ...}``): the same records as the
in-process target, and the same records again when the server is killed mid-episode and restarted (the
broken episode is discarded, its unit runs again from its checkpoint)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from sim.errors import ConfigError
from sim.remote import RobotServer, write_token
from transfer.study import load_study, run_study, study_from_yaml
from transfer.study._worker import build_target_robot

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"
TIMING = ["fit_seconds", "optimise_seconds", "episode_seconds"]


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.getbasetemp() / "smoke-full"  # shared with the engine and CLI tests
    run_study(load_study(SMOKE, overrides={"output": str(out)}), progress=False)
    return out


@pytest.fixture(scope="module")
def token(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    path = tmp_path_factory.mktemp("token") / "robot.token"
    return write_token(path), path


def _records(root: Path) -> pd.DataFrame:
    frame = pd.read_parquet(root / "records.parquet").drop(columns=TIMING)
    return frame.sort_values(["unit", "iteration"]).reset_index(drop=True)


def _remote_study(out: Path, address: str, token_file: Path, **remote):
    return load_study(
        SMOKE,
        overrides={
            "output": str(out),
            "target": {"remote": {"address": address, "token_file": str(token_file), **remote}},
        },
    )


def test_remote_options_are_validated_and_leave_the_hash_alone(token) -> None:
    _, path = token
    a = study_from_yaml(f"target: {{remote: {{address: '127.0.0.1:1', token_file: {path}}}}}\n")
    b = study_from_yaml(
        f"target: {{remote: {{address: '127.0.0.1:2', token_file: {path}, retry_wait: 1}}}}\n"
    )
    assert a.hash() == b.hash() != study_from_yaml("tasks: [1, 3, 4, 6]\n").hash()
    with pytest.raises(ConfigError, match="HOST:PORT"):
        study_from_yaml("target: {remote: {address: nowhere}}\n")
    with pytest.raises(ConfigError, match="give either remote"):
        study_from_yaml("target: {profile: real, remote: {address: '127.0.0.1:1'}}\n")


def test_an_unreachable_server_fails_before_anything_is_written(tmp_path: Path, token) -> None:
    from sim.remote import LinkError

    out = tmp_path / "out"
    study = _remote_study(out, "127.0.0.1:9", token[1], call_timeout=2)
    with pytest.raises(LinkError, match="unreachable"):
        run_study(study, progress=False)
    assert not out.exists()


def test_a_remote_target_gives_the_records_of_the_in_process_target(
    local: Path, tmp_path: Path, token
) -> None:
    secret, path = token
    study = study_from_yaml((local / "study.yaml").read_text(), check_output=False)
    with RobotServer(build_target_robot(study), token=secret) as server:
        out = tmp_path / "remote"
        started = time.time()
        run_study(_remote_study(out, server.address, path), progress=False, report=True)
        seconds = time.time() - started
        served = server.records
    pd.testing.assert_frame_equal(_records(out), _records(local))
    robot = pd.read_parquet(out / "robot.parquet")
    target_units = {u.name for u in (out / "units").iterdir() if u.name.startswith("target")}
    assert set(robot["unit"]) == target_units and (robot["outcome"] == "complete").all()
    assert len(robot) == len(served)
    assert "robot utilisation" in (out / "report" / "robot.md").read_text().lower()
    print(f"remote smoke study: {seconds:.1f} s, {len(served)} episodes served")


SERVER_SCRIPT = """
import sys, time
from sim.remote import RobotServer, read_token
from transfer.study import study_from_yaml
from transfer.study._worker import build_target_robot

class Paced:  # each step takes 0.15 s, so that a kill lands inside an episode
    def __init__(self, robot):
        self.__dict__["robot"] = robot
    def __getattr__(self, name):
        return getattr(self.robot, name)
    def step(self, command):
        print("step", flush=True)
        time.sleep(0.15)
        return self.robot.step(command)

study = study_from_yaml(open(sys.argv[1]).read(), check_output=False)
robot = build_target_robot(study)
from sim.interface import Robot
Robot.register(Paced)
server = RobotServer(Paced(robot), token=read_token(sys.argv[3]), listen="127.0.0.1:" + sys.argv[2]).start()
print("up", flush=True)
server.wait()
"""


def _serve(study_file: Path, port: int, token_file: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVER_SCRIPT, str(study_file), str(port), str(token_file)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout.readline().strip() == "up"
    return proc


def test_a_server_killed_mid_episode_loses_nothing(local: Path, tmp_path: Path, token) -> None:
    import socket

    _, path = token
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = _serve(local / "study.yaml", port, path)
    killed = threading.Event()

    def kill_in_the_third_episode() -> None:
        steps = 0
        for line in server.stdout:
            steps += line.strip() == "step"
            if steps == 10:  # smoke episodes have 4 steps: the 10th is inside the third episode
                os.kill(server.pid, signal.SIGKILL)
                killed.set()
                return

    watcher = threading.Thread(target=kill_in_the_third_episode, daemon=True)
    watcher.start()
    out = tmp_path / "faults"
    result: dict = {}
    runner = threading.Thread(
        target=lambda: result.setdefault(
            "run",
            run_study(
                _remote_study(out, f"127.0.0.1:{port}", path, retry_wait=1.0, call_timeout=5, step_retries=1),
                progress=False,
            ),
        ),
        daemon=True,
    )
    runner.start()
    assert killed.wait(300), "the server was never killed"
    server.wait(10)
    time.sleep(1.0)
    server = _serve(local / "study.yaml", port, path)  # a new server process on the same address
    threading.Thread(target=lambda: [None for _ in server.stdout], daemon=True).start()
    try:
        runner.join(600)
        assert not runner.is_alive() and "run" in result, "the study did not finish"
    finally:
        server.kill()
    faults = result["run"].faults
    assert faults and all(f"127.0.0.1:{port}" in f["error"] for f in faults), faults
    assert any("broke at step" in f["error"] for f in faults), faults  # one episode was cut mid-way
    pd.testing.assert_frame_equal(_records(out), _records(local))  # the same table, nothing corrupted
    from transfer.report import write_report

    _, paths = write_report(out, n_boot=100)
    assert paths["robot"]["episodes_discarded"] >= 1
    assert "episodes_discarded" in (out / "report" / "robot.md").read_text()
    broken = sum("broke at step" in f["error"] for f in faults)
    print(
        f"faults injected: 1 server kill; episodes discarded: {broken}; unit starts refused while the server "
        f"was down: {len(faults) - broken}; records identical; records corrupted: 0"
    )
