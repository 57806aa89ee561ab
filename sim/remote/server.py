"""The robot-side server: serves one :class:`~sim.interface.Robot` to many learners over gRPC.

``swimgait robot-server --robot real --listen 127.0.0.1:50051 --token-file ~/.config/swimgait/robot.token``
runs it; on a physical robot the robot is its driver's ``Robot`` class (``--robot import:module:factory``).

What it guarantees, whatever the learners do:

- **No command from a stranger.** An interceptor checks every call's schema version and token
  (``sim.remote._common``) before any handler (or even the message parser) runs. Links that leave the
  machine need TLS (``tls_cert``/``tls_key``); a non-loopback address without it is refused.
- **Nothing moves on bad input.** A command is checked against the robot's own bounds (length, finite,
  within ``command_space``) before the robot sees it; a step of another episode, out of order, or from a
  malformed or oversized message gets an error and the robot does not move.
- **One episode at a time, first come first served.** ``BeginEpisode`` queues; the queue is shared by every
  learner process and machine that talks to the server.
- **A silent learner stops the robot.** A watchdog abandons the episode when neither a step nor a heartbeat
  came for ``step_deadline`` seconds, and a step whose robot period overran the deadline is abandoned too:
  the robot's :meth:`~sim.interface.Robot.stop` runs (its declared safe command), the episode is logged as
  abandoned and the next learner gets the robot. The learner's client sees
  :class:`~sim.remote.EpisodeInterrupted` and discards the episode.
- **Duplicates are harmless.** Steps are numbered; a repeated step gets the reply it already got.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
import time
import uuid
from collections import deque
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np

from sim.errors import CommandError, ConfigError
from sim.interface import Robot
from sim.remote import robot_pb2 as pb
from sim.remote import robot_pb2_grpc as pb_grpc
from sim.remote._common import (
    AUTH_KEY,
    MAX_MESSAGE_BYTES,
    SCHEMA_KEY,
    SCHEMA_VERSION,
    is_loopback,
    read_file,
    split_address,
)

log = logging.getLogger("swimgait.robot_server")


def _refuse(code: grpc.StatusCode, message: str) -> grpc.RpcMethodHandler:
    def handler(request: bytes, context: grpc.ServicerContext) -> None:
        context.abort(code, message)

    return grpc.unary_unary_rpc_method_handler(handler)  # no deserializer: the body is never parsed


class _Gate(grpc.ServerInterceptor):
    """Refuses every call whose schema version or token is wrong, before its message is parsed."""

    def __init__(self, token: str) -> None:
        self._expected = f"Bearer {token}".encode()

    def intercept_service(self, continuation, details):  # noqa: ANN001 - grpc's signature
        metadata = dict(details.invocation_metadata or ())
        version = metadata.get(SCHEMA_KEY)
        if version != str(SCHEMA_VERSION):
            return _refuse(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"this robot server speaks swimgait robot link schema {SCHEMA_VERSION}; the client speaks "
                f"{version or 'no version'}: update the client or the server so that they match",
            )
        if not hmac.compare_digest(str(metadata.get(AUTH_KEY, "")).encode(), self._expected):
            return _refuse(grpc.StatusCode.UNAUTHENTICATED, "wrong or missing token for this robot server")
        return continuation(details)


@dataclass
class _Episode:
    id: str
    client: str
    requested: float
    start: float
    steps: int = 0
    last_seen: float = field(default_factory=time.time)
    last_reply: Any = None
    abandoned: str | None = None  # why, once the server has given up on it (the robot is being stopped)
    moving: bool = False  # a step is running on the robot (the step's own deadline check covers it)


class _Link(pb_grpc.RobotLinkServicer):
    def __init__(self, robot: Robot, step_deadline: float, max_queue: int) -> None:
        self.robot = robot
        self.step_deadline = step_deadline
        self.max_queue = max_queue
        self.cond = threading.Condition()
        self.robot_lock = threading.Lock()  # held while the robot moves
        self.queue: deque[str] = deque()
        self.current: _Episode | None = None
        self.records: list[dict[str, Any]] = []
        self.stopped = False
        self.moves = 0  # robot periods run for learners (fault stops not counted)

    # -------------------------------------------------------------- the RPCs

    def Describe(self, request, context):  # noqa: N802 - gRPC's method names
        r = self.robot
        mean_cov = r.initial_state_distribution()
        return pb.Spaces(
            schema_version=SCHEMA_VERSION,
            robot_name=r.name,
            state_names=list(r.state_space.names),
            state_units=list(r.state_space.units),
            angle_indices=list(r.state_space.angle_indices),
            command_names=list(r.command_space.names),
            command_low=r.command_space.low.tolist(),
            command_high=r.command_space.high.tolist(),
            control_period=float(r.control_period),
            safe_command=np.asarray(r.safe_command(), dtype=np.float64).tolist(),
            step_deadline=self.step_deadline,
            metadata_json=json.dumps(r.metadata(), default=str),
            command_binary_groups_json=json.dumps([list(g) for g in r.command_space.binary_groups]),
            initial_mean=[]
            if mean_cov is None
            else np.asarray(mean_cov[0], dtype=np.float64).ravel().tolist(),
            initial_cov=[]
            if mean_cov is None
            else np.asarray(mean_cov[1], dtype=np.float64).ravel().tolist(),
        )

    def BeginEpisode(self, request, context):  # noqa: N802
        ticket = uuid.uuid4().hex
        requested = time.time()
        with self.cond:
            if len(self.queue) >= self.max_queue:
                context.abort(
                    grpc.StatusCode.RESOURCE_EXHAUSTED, f"the robot's queue is full ({self.max_queue})"
                )
            self.queue.append(ticket)
            try:
                while self.current is not None or self.queue[0] != ticket:
                    if self.stopped or not context.is_active():
                        break
                    self.cond.wait(0.2)
                if self.stopped or not context.is_active() or self.current is not None:
                    context.abort(grpc.StatusCode.CANCELLED, "the server is stopping or the client left")
            finally:
                self.queue.remove(ticket)
                self.cond.notify_all()
            episode = _Episode(ticket, request.client or context.peer(), requested, time.time())
            self.current = episode
        try:
            with self.robot_lock:
                state = self.robot.reset(int(request.seed) if request.has_seed else None)
                sensors = self.robot.sensors()
        except Exception as exc:  # the robot failed to reset: free it and say why
            self._finish(episode, f"abandoned: reset failed: {exc}")
            context.abort(grpc.StatusCode.INTERNAL, f"the robot failed to reset: {type(exc).__name__}: {exc}")
        episode.last_seen = time.time()
        log.info(
            "episode %s for %s started (waited %.1f s)", ticket[:8], episode.client, episode.start - requested
        )
        return self._reply(episode, state, sensors, waited=episode.start - requested)

    def Step(self, request, context):  # noqa: N802
        with self.cond:
            episode = self._episode(request.episode, context)
            if request.step == episode.steps and episode.last_reply is not None:
                episode.last_seen = time.time()
                return episode.last_reply  # a repeated step: the same reply, nothing moves
            if request.step != episode.steps + 1:
                context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"step {request.step} out of order: episode {episode.id[:8]} is at step {episode.steps}",
                )
            try:
                command = self.robot.command_space.validate(
                    np.asarray(list(request.command), dtype=np.float64)
                )
            except (CommandError, ValueError) as exc:
                context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT, f"command refused, the robot did not move: {exc}"
                )
            episode.last_seen = time.time()
            episode.moving = True
        started = time.time()
        failed = None
        with self.robot_lock:
            if self.current is not episode or episode.abandoned:  # abandoned while waiting for the robot
                episode.moving = False
                context.abort(grpc.StatusCode.ABORTED, f"the episode was abandoned: {episode.abandoned}")
            try:
                state = self.robot.step(command)
                sensors = self.robot.sensors()
                self.moves += 1
            except Exception as exc:  # the robot itself failed: stop it, end the episode, say why
                failed = f"the robot's step failed: {type(exc).__name__}: {exc}"
        if failed is not None:
            with self.cond:
                episode.moving = False
                self._abandon(episode, failed)
            context.abort(
                grpc.StatusCode.ABORTED, f"{failed}; the robot was stopped and the episode abandoned"
            )
        took = time.time() - started
        with self.cond:
            episode.moving = False
            if took > self.step_deadline:
                self._abandon(
                    episode, f"a step took {took:.2f} s, past the {self.step_deadline:g} s deadline"
                )
                context.abort(
                    grpc.StatusCode.ABORTED,
                    f"the step overran its deadline ({took:.2f} s); "
                    "the robot was stopped and the episode abandoned",
                )
            episode.steps += 1
            episode.last_seen = time.time()
            episode.last_reply = self._reply(episode, state, sensors)
            return episode.last_reply

    def Heartbeat(self, request, context):  # noqa: N802
        with self.cond:
            episode = self._episode(request.episode, context)
            episode.last_seen = time.time()
        return pb.Ack(note="alive")

    def EndEpisode(self, request, context):  # noqa: N802
        with self.cond:
            episode = self.current
            if episode is None or episode.id != request.episode or episode.abandoned:
                context.abort(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    f"episode {request.episode[:8] or '?'} is not running (already ended or abandoned)",
                )
            self._finish(episode, "complete" if request.complete else "ended early")
        return pb.Ack(note="ended")

    def EpisodeLog(self, request, context):  # noqa: N802
        with self.cond:
            records = list(self.records)
        return pb.LogReply(episodes=[pb.EpisodeRecord(**r) for r in records])

    # -------------------------------------------------------------- helpers

    def _episode(self, episode_id: str, context: grpc.ServicerContext) -> _Episode:
        episode = self.current
        if episode is None or episode.id != episode_id or episode.abandoned:
            last = next((r for r in reversed(self.records) if r["episode"] == episode_id), None)
            if episode is not None and episode.id == episode_id:
                why = f"abandoned: {episode.abandoned}"
            else:
                why = f"it ended: {last['outcome']}" if last else "no such episode"
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION, f"episode {episode_id[:8] or '?'} is not running ({why})"
            )
        return episode

    def _reply(self, episode: _Episode, state: np.ndarray, sensors: dict[str, float], waited: float = 0.0):
        values = {str(k): float(v) for k, v in (sensors or {}).items() if np.isscalar(v)}
        return pb.StateReply(
            episode=episode.id,
            step=episode.steps,
            state=np.asarray(state, dtype=np.float64).tolist(),
            sensors=values,
            waited=waited,
        )

    def _finish(self, episode: _Episode, outcome: str) -> None:
        with self.cond:
            if self.current is episode:
                self.current = None
            self.records.append(
                {
                    "episode": episode.id,
                    "client": episode.client,
                    "requested": episode.requested,
                    "start": episode.start,
                    "end": time.time(),
                    "steps": episode.steps,
                    "outcome": outcome,
                }
            )
            self.cond.notify_all()

    def _abandon(self, episode: _Episode, why: str) -> None:
        """Give up on the episode: stop the robot (its safe command), then end the episode, and only then
        hand the robot to the next learner. Called with ``cond`` held; the stop runs in its own thread."""
        if episode.abandoned:
            return
        episode.abandoned = why
        log.warning("episode %s of %s abandoned: %s; stopping the robot", episode.id[:8], episode.client, why)
        threading.Thread(target=self._stop_robot, args=(episode,), name="robot-stop", daemon=True).start()

    def _stop_robot(self, episode: _Episode) -> None:
        with self.robot_lock:
            try:
                self.robot.stop()
            except Exception:  # the robot's own stop failed: say so loudly, keep serving
                log.exception("the robot's stop() failed")
        self._finish(episode, f"abandoned: {episode.abandoned}")

    def watch(self) -> None:
        """Abandon the running episode when its learner has been silent for ``step_deadline`` seconds."""
        while not self.stopped:
            time.sleep(min(0.1, self.step_deadline / 4))
            with self.cond:
                episode = self.current
                silent = (
                    episode is not None
                    and not episode.moving
                    and time.time() - episode.last_seen > self.step_deadline
                )
                if silent and not episode.abandoned:
                    self._abandon(episode, f"the learner was silent for more than {self.step_deadline:g} s")


class RobotServer:
    """Serve ``robot`` on ``listen`` (``HOST:PORT``; port 0 picks a free one).

    Args:
        robot: any :class:`~sim.interface.Robot`.
        token: the shared secret every client must present.
        listen: address to bind.
        step_deadline: seconds without a step or heartbeat after which the running episode is abandoned
            and the robot stopped; a robot period that takes longer is abandoned too.
        tls_cert, tls_key: PEM files of the server's certificate and key; required unless ``listen`` is a
            loopback address.
        max_queue: learners that may wait for the robot at once.
        workers: threads serving calls (at least ``max_queue`` + a few: waiting learners hold one each).

    Raises:
        ConfigError: a non-loopback address without TLS, an unreadable TLS file, a port in use.
    """

    def __init__(
        self,
        robot: Robot,
        *,
        token: str,
        listen: str = "127.0.0.1:0",
        step_deadline: float = 10.0,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        max_queue: int = 32,
        workers: int | None = None,
    ) -> None:
        if not isinstance(robot, Robot):
            raise ConfigError(f"a robot server serves a sim.interface.Robot (got {type(robot).__name__})")
        if not step_deadline > 0:
            raise ConfigError(f"step_deadline must be > 0 seconds (got {step_deadline})")
        split_address(listen)
        if (tls_cert is None) != (tls_key is None):
            raise ConfigError("give both tls_cert and tls_key (PEM files), or neither")
        if tls_cert is None and not is_loopback(listen):
            raise ConfigError(
                f"{listen} is reachable from other machines: the link needs TLS there (--tls-cert, "
                "--tls-key); without TLS listen on 127.0.0.1 (e.g. behind an SSH tunnel)"
            )
        self.link = _Link(robot, step_deadline, max_queue)
        self._server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers or max_queue + 8, thread_name_prefix="robot-link"),
            interceptors=[_Gate(token)],
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        pb_grpc.add_RobotLinkServicer_to_server(self.link, self._server)
        if tls_cert is not None:
            creds = grpc.ssl_server_credentials(
                [(read_file(tls_key, "TLS key"), read_file(tls_cert, "TLS certificate"))]
            )
            port = self._server.add_secure_port(listen, creds)
        else:
            port = self._server.add_insecure_port(listen)
        if port == 0:
            raise ConfigError(f"cannot listen on {listen} (in use, or not an address of this machine)")
        host = listen.rsplit(":", 1)[0]
        self.address = f"{host}:{port}"
        self._watch = threading.Thread(target=self.link.watch, name="robot-watchdog", daemon=True)

    def start(self) -> RobotServer:
        """Start serving (returns at once); :attr:`address` is where."""
        self._server.start()
        self._watch.start()
        log.info("serving %s on %s", self.link.robot.name, self.address)
        return self

    def wait(self) -> None:
        """Block until the server stops."""
        self._server.wait_for_termination()

    def stop(self, grace: float = 1.0) -> None:
        """Stop serving: waiting learners are told so, a running episode is abandoned (robot stopped)."""
        with self.link.cond:
            self.link.stopped = True
            if self.link.current is not None:
                self.link._abandon(self.link.current, "the server is stopping")
            self.link.cond.notify_all()
        self._server.stop(grace).wait()

    @property
    def records(self) -> list[dict[str, Any]]:
        """Every episode served so far (``episode, client, requested, start, end, steps, outcome``)."""
        with self.link.cond:
            return list(self.link.records)

    @property
    def moves(self) -> int:
        """Robot periods run for learners so far (steps that moved the robot)."""
        return self.link.moves

    def __enter__(self) -> RobotServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
