"""A robot over the network (``sim.remote``), loopback only: the same episodes as in process, and faults
that lose nothing: a killed server, a dropped connection, an overrun step, a silent learner, duplicated
messages, a wrong token, another schema version, and 1000+ malformed messages that move no flipper."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from sim.errors import CommandError, ConfigError
from sim.interface import CommandSpace, Robot, run_episode
from sim.remote import (
    EpisodeInterrupted,
    LinkError,
    RemoteRobot,
    RobotServer,
    read_token,
    self_signed_certificate,
    write_token,
)
from sim.remote import robot_pb2 as pb
from sim.remote._common import AUTH_KEY, SCHEMA_KEY
from sim.robots import make_target_robot

TOKEN = "t" * 40
ROOT = Path(__file__).resolve().parents[1]


class CountingRobot(Robot):
    """Wraps a robot; counts the periods it moves and the stops; optionally sleeps in a step."""

    def __init__(self, robot: Robot, slow_step: int | None = None, delay: float = 0.0) -> None:
        self.inner, self.slow_step, self.delay = robot, slow_step, delay
        self.state_space, self.command_space = robot.state_space, robot.command_space
        self.control_period, self.name = robot.control_period, robot.name
        self.moves = self.stops = self._t = 0

    def reset(self, seed=None):
        self._t = 0
        return self.inner.reset(seed)

    def step(self, command):
        self._t += 1
        self.moves += 1
        if self.slow_step is not None and self._t == self.slow_step:
            time.sleep(self.delay)
        return self.inner.step(command)

    def stop(self) -> None:
        self.stops += 1

    def sensors(self):
        return self.inner.sensors()

    def metadata(self):
        return self.inner.metadata()

    def initial_state_distribution(self):
        return self.inner.initial_state_distribution()


def _policy(x, t):
    return np.array([1.0, 3.5, 0.0, 0.3 * np.sin(t), 0.6, 2.5, 0.0, -0.2])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_episodes_over_the_link_equal_the_robot_in_process() -> None:
    with RobotServer(make_target_robot("real"), token=TOKEN) as server:
        remote = RemoteRobot(server.address, token=TOKEN, episode_length=6)
        local = make_target_robot("real")
        assert (
            remote.state_space == local.state_space
            and remote.command_space.names == local.command_space.names
            and remote.command_space.binary_groups == local.command_space.binary_groups != ()
        )
        assert np.array_equal(remote.safe_command(), local.safe_command())
        assert remote.metadata() == local.metadata()
        for seed in (0, 7):
            a, b = run_episode(remote, _policy, 6, seed=seed), run_episode(local, _policy, 6, seed=seed)
            assert np.array_equal(a.states, b.states) and np.array_equal(a.commands, b.commands)
            assert a.sensors == b.sensors
        mean, cov = remote.initial_state_distribution()
        assert np.array_equal(mean, local.initial_state_distribution()[0]) and cov.shape == (11, 11)
        remote.close()
        outcomes = [r["outcome"] for r in server.records]
        assert outcomes == ["complete", "complete"], outcomes  # handed back after episode_length steps


def test_wrong_token_other_schema_and_no_tls_off_loopback_are_refused() -> None:
    robot = CountingRobot(make_target_robot("identical"))
    with RobotServer(robot, token=TOKEN) as server:
        with pytest.raises(LinkError, match="refused the token"):
            RemoteRobot(server.address, token="x" * 40)
        with pytest.raises(LinkError, match="speaks swimgait robot link schema 1; the client speaks 2"):
            RemoteRobot(server.address, token=TOKEN, schema_version=2)
        assert robot.moves == 0
    with pytest.raises(ConfigError, match="needs TLS"):
        RobotServer(robot, token=TOKEN, listen="0.0.0.0:0")
    with pytest.raises(ConfigError, match="needs TLS"):
        RemoteRobot("192.0.2.1:50051", token=TOKEN)


def test_tls_link(tmp_path: Path) -> None:
    cert, key = self_signed_certificate(tmp_path)
    robot = make_target_robot("identical")
    with RobotServer(
        robot, token=TOKEN, listen="127.0.0.1:0", tls_cert=str(cert), tls_key=str(key)
    ) as server:
        port = server.address.rsplit(":", 1)[1]
        remote = RemoteRobot(f"localhost:{port}", token=TOKEN, tls_ca=cert, episode_length=3)
        episode = run_episode(remote, _policy, 3, seed=1)
        assert np.array_equal(
            episode.states, run_episode(make_target_robot("identical"), _policy, 3, seed=1).states
        )
        remote.close()
        with pytest.raises(LinkError):  # a client without TLS cannot talk to it
            RemoteRobot(server.address, token=TOKEN, call_timeout=3)


def test_token_files(tmp_path: Path) -> None:
    path = tmp_path / "robot.token"
    token = write_token(path)
    assert read_token(path) == token and len(token) >= 32
    with pytest.raises(ConfigError, match="exists"):
        write_token(path)
    path.chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        read_token(path)


def test_duplicated_and_out_of_order_steps_move_nothing_twice() -> None:
    robot = CountingRobot(make_target_robot("identical"))
    with RobotServer(robot, token=TOKEN) as server:
        channel = grpc.insecure_channel(server.address)
        from sim.remote import robot_pb2_grpc

        stub = robot_pb2_grpc.RobotLinkStub(channel)
        md = ((SCHEMA_KEY, "1"), (AUTH_KEY, f"Bearer {TOKEN}"))
        begin = stub.BeginEpisode(pb.BeginRequest(client="t", has_seed=True, seed=3), metadata=md)
        step = pb.StepRequest(episode=begin.episode, step=1, command=_policy(None, 0).tolist())
        first, again = stub.Step(step, metadata=md), stub.Step(step, metadata=md)
        assert list(first.state) == list(again.state) and robot.moves == 1
        with pytest.raises(grpc.RpcError) as info:
            stub.Step(pb.StepRequest(episode=begin.episode, step=3, command=step.command), metadata=md)
        assert (
            info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "out of order" in info.value.details()
        )
        assert robot.moves == 1
        channel.close()


def test_a_command_out_of_bounds_is_refused_and_nothing_moves() -> None:
    robot = CountingRobot(make_target_robot("identical"))
    with RobotServer(robot, token=TOKEN) as server:
        remote = RemoteRobot(server.address, token=TOKEN)
        remote.reset(0)
        bad = _policy(None, 0)
        bad[0] = 5.0
        remote.command_space = CommandSpace(
            remote.command_space.names, remote.command_space.low, remote.command_space.high * 10
        )  # a client that does not check: the server still does
        with pytest.raises(CommandError, match="the robot did not move"):
            remote.step(bad)
        assert robot.moves == 0
        remote.close()


def test_a_silent_learner_gets_the_robot_stopped_and_its_episode_abandoned() -> None:
    robot = CountingRobot(make_target_robot("identical"))
    with RobotServer(robot, token=TOKEN, step_deadline=0.5) as server:
        remote = RemoteRobot(server.address, token=TOKEN, episode_length=5)
        remote.reset(0)
        remote.step(_policy(None, 0))
        time.sleep(1.5)  # the learner goes silent
        with pytest.raises(EpisodeInterrupted, match="abandoned: the learner was silent"):
            remote.step(_policy(None, 1))
        assert robot.stops == 1 and robot.moves == 1
        assert server.records[-1]["outcome"].startswith("abandoned: the learner was silent")
        again = run_episode(remote, _policy, 5, seed=0)  # the robot serves the next episode
        assert again.length == 5 and server.records[-1]["outcome"] == "complete"
        remote.close()


def test_a_step_past_its_deadline_is_abandoned() -> None:
    robot = CountingRobot(make_target_robot("identical"), slow_step=2, delay=1.2)
    with RobotServer(robot, token=TOKEN, step_deadline=0.8) as server:
        remote = RemoteRobot(server.address, token=TOKEN, episode_length=4)
        with pytest.raises(EpisodeInterrupted, match="overran its deadline"):
            run_episode(remote, _policy, 4, seed=0)
        time.sleep(0.3)
        assert robot.stops == 1 and server.records[-1]["outcome"].startswith("abandoned: a step took")
        remote.close()


class _Proxy:
    """A TCP relay between a client and a server whose connections can be cut."""

    def __init__(self, target: str) -> None:
        host, port = target.rsplit(":", 1)
        self.target = (host, int(port))
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self.listener.getsockname()[1]}"
        self.conns: list[socket.socket] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            server = socket.create_connection(self.target)
            with self.lock:
                self.conns += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cut(self) -> None:
        with self.lock:
            for s in self.conns:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            self.conns.clear()

    def close(self) -> None:
        self.cut()
        self.listener.close()


def test_a_dropped_connection_mid_episode_is_retried_without_moving_twice() -> None:
    robot = CountingRobot(make_target_robot("real"))
    with RobotServer(robot, token=TOKEN) as server:
        proxy = _Proxy(server.address)
        remote = RemoteRobot(proxy.address, token=TOKEN, episode_length=6, call_timeout=5)

        def policy(x, t):
            if t == 3:
                proxy.cut()  # the link drops between two steps
            return _policy(x, t)

        episode = run_episode(remote, policy, 6, seed=2)
        assert np.array_equal(
            episode.states, run_episode(make_target_robot("real"), _policy, 6, seed=2).states
        )
        assert robot.moves == 6
        remote.close()
        proxy.close()


SERVER_SCRIPT = """
import sys, time
from sim.remote import RobotServer
from sim.robots import make_target_robot
server = RobotServer(make_target_robot("real"), token=sys.argv[2], listen="127.0.0.1:" + sys.argv[1]).start()
print("up", flush=True)
server.wait()
"""


def _start_server(port: int) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVER_SCRIPT, str(port), TOKEN], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert proc.stdout.readline().strip() == "up"
    return proc


def test_a_killed_server_breaks_the_episode_and_a_new_one_serves_again() -> None:
    port = _free_port()
    proc = _start_server(port)
    try:
        remote = RemoteRobot(
            f"127.0.0.1:{port}", token=TOKEN, episode_length=5, call_timeout=2, step_retries=1
        )
        remote.reset(0)
        remote.step(_policy(None, 0))
        proc.kill()
        proc.wait(10)
        with pytest.raises(EpisodeInterrupted, match="broke at step 2"):
            remote.step(_policy(None, 1))
        proc = _start_server(port)
        episode = run_episode(remote, _policy, 5, seed=0)  # the same client, a new server
        assert np.array_equal(
            episode.states, run_episode(make_target_robot("real"), _policy, 5, seed=0).states
        )
        remote.close()
    finally:
        proc.kill()


def test_a_thousand_malformed_messages_move_no_flipper() -> None:
    robot = CountingRobot(make_target_robot("identical"))
    rng = np.random.default_rng(0)
    with RobotServer(robot, token=TOKEN, step_deadline=600) as server:
        remote = RemoteRobot(server.address, token=TOKEN)
        remote.reset(0)
        episode = remote._episode
        channel = grpc.insecure_channel(server.address, options=[("grpc.max_send_message_length", 4 << 20)])
        md = ((SCHEMA_KEY, "1"), (AUTH_KEY, f"Bearer {TOKEN}"))
        # methods whose every message is refused unless it names the live episode and its next step
        methods = ["Step", "Heartbeat", "EndEpisode"]
        raw = {
            m: channel.unary_unary(
                f"/swimgait.robot.v1.RobotLink/{m}", request_serializer=None, response_deserializer=None
            )
            for m in methods
        }
        steps = channel.unary_unary(
            "/swimgait.robot.v1.RobotLink/Step",
            request_serializer=pb.StepRequest.SerializeToString,
            response_deserializer=pb.StateReply.FromString,
        )
        answered = errors = 0
        for i in range(1200):
            kind = i % 6
            try:
                if kind == 0:  # random bytes to a random method
                    raw[methods[i % len(methods)] if i % 12 else "Step"](
                        rng.bytes(int(rng.integers(1, 300))), metadata=md, timeout=5
                    )
                elif kind == 1 and i % 60 == 1:  # oversized (the transport refuses them, slowly: 20 of them)
                    raw["Step"](rng.bytes((1 << 20) + 100), metadata=md, timeout=5)
                elif kind == 1:  # truncated or bit-flipped valid steps
                    good = pb.StepRequest(episode=episode, step=1, command=[0.5] * 8).SerializeToString()
                    cut = bytearray(good[: int(rng.integers(1, len(good)))])
                    cut[int(rng.integers(0, len(cut)))] ^= 1 << int(rng.integers(0, 8))
                    raw["Step"](bytes(cut), metadata=md, timeout=5)
                elif kind == 2:  # bad commands for the live episode
                    cmd = rng.normal(size=int(rng.integers(0, 20))) * 10.0 ** int(rng.integers(0, 6))
                    if cmd.size:
                        cmd[int(rng.integers(0, cmd.size))] = rng.choice([np.nan, np.inf, -np.inf, 1e300])
                    steps(
                        pb.StepRequest(episode=episode, step=1, command=cmd.tolist()), metadata=md, timeout=5
                    )
                elif kind == 3:  # another episode, or a step number far off
                    steps(
                        pb.StepRequest(
                            episode=rng.bytes(8).hex(), step=int(rng.integers(0, 2**32)), command=[0.0] * 8
                        ),
                        metadata=md,
                        timeout=5,
                    )
                elif kind == 4:  # no token, a wrong token, a wrong schema
                    bad_md = [
                        (),
                        ((SCHEMA_KEY, "1"),),
                        ((SCHEMA_KEY, "1"), (AUTH_KEY, "Bearer x")),
                        ((SCHEMA_KEY, "0"), (AUTH_KEY, f"Bearer {TOKEN}")),
                    ][i % 4]
                    steps(
                        pb.StepRequest(episode=episode, step=1, command=[0.5] * 8), metadata=bad_md, timeout=5
                    )
                else:  # a valid step number on a random, out-of-order position
                    steps(
                        pb.StepRequest(episode=episode, step=int(rng.integers(2, 1000)), command=[0.5] * 8),
                        metadata=md,
                        timeout=5,
                    )
                answered += 1
            except grpc.RpcError as exc:
                errors += 1
                assert exc.code() != grpc.StatusCode.UNAVAILABLE, exc.details()  # the server is still up
        assert errors == 1200 and answered == 0
        assert robot.moves == 0 and server.moves == 0
        state = remote.step(_policy(None, 0))  # and the live episode goes on
        assert state.shape == (11,) and robot.moves == 1
        remote.close()
        channel.close()


LEARNER_SCRIPT = """
import sys, json, time, numpy as np
from sim.interface import run_episode
from sim.remote import RemoteRobot
r = RemoteRobot(sys.argv[1], token=sys.argv[2], episode_length=4, client=sys.argv[3])
for k in range(int(sys.argv[4])):
    run_episode(r, lambda x, t: np.array([1.0, 3.5, 0, 0, 0.5, 2.0, 0, 0]), 4, seed=k)
    time.sleep(0.05)  # thinking about the next policy, without the robot
r.close()
print(json.dumps(r.waits))
"""


def test_learner_processes_share_one_robot_in_turn() -> None:
    with RobotServer(make_target_robot("identical"), token=TOKEN) as server:
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", LEARNER_SCRIPT, server.address, TOKEN, f"learner{i}", "4"],
                stdout=subprocess.PIPE,
                text=True,
                cwd=ROOT,
            )
            for i in range(3)
        ]
        for p in procs:
            assert p.wait(120) == 0
        records = sorted(server.records, key=lambda r: r["start"])
    assert len(records) == 12 and all(r["outcome"] == "complete" for r in records)
    for a, b in zip(records, records[1:], strict=False):
        assert a["end"] <= b["start"] + 1e-6  # one episode at a time
    per_client = {f"learner{i}": sum(r["client"] == f"learner{i}" for r in records) for i in range(3)}
    assert per_client == {"learner0": 4, "learner1": 4, "learner2": 4}


def test_the_generated_modules_match_the_schema(tmp_path: Path) -> None:
    pytest.importorskip("grpc_tools")
    from sim.remote.generate import generate

    for path in generate(tmp_path):
        committed = ROOT / path.relative_to(tmp_path)
        assert path.read_text() == committed.read_text(), (
            f"{committed} is stale: python -m sim.remote.generate"
        )


def test_the_robot_server_command(tmp_path: Path) -> None:
    token_file = tmp_path / "robot.token"
    port = _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "transfer.cli",
            "robot-server",
            "--robot",
            "identical",
            "--listen",
            f"127.0.0.1:{port}",
            "--token-file",
            str(token_file),
            "--new-token",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
    )
    try:
        line = proc.stdout.readline()
        assert f"on 127.0.0.1:{port}" in line, line
        remote = RemoteRobot(f"127.0.0.1:{port}", token_file=token_file, episode_length=3)
        assert run_episode(remote, _policy, 3, seed=0).length == 3
        remote.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0 and "stopped" in proc.stdout.read()
    finally:
        proc.kill()
    refused = subprocess.run(
        [
            sys.executable,
            "-m",
            "transfer.cli",
            "robot-server",
            "--listen",
            "0.0.0.0:0",
            "--token-file",
            str(token_file),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert refused.returncode == 2 and "needs TLS" in refused.stderr
