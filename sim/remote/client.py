"""The learner-side client: a :class:`~sim.interface.Robot` whose robot is behind a ``swimgait robot-server``.

``RemoteRobot("127.0.0.1:50051", token_file="~/.config/swimgait/robot.token", episode_length=20)`` is an
ordinary robot to the learner: ``reset`` queues for the robot (first come, first served among every learner
of the server) and starts an episode, ``step`` holds a command for one period. After ``episode_length``
steps (or at the next ``reset``, or ``close``) it hands the robot back, so that a learner thinking about its
next policy never holds it.

Faults: a step is retried (same step number: the server answers a duplicate with the reply it already
gave) while the link is briefly down; an episode that cannot be finished — the server abandoned it, the link
stayed down, a step overran its deadline — raises :class:`~sim.remote.EpisodeInterrupted`, and its states
must be discarded (the study engine retries the whole unit from its last checkpoint). A wrong token, a
server of another schema version or an unreachable server raises :class:`~sim.remote.LinkError` with what
the server said.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from sim.errors import CommandError, ConfigError
from sim.interface import CommandSpace, Robot, StateSpace
from sim.remote import robot_pb2 as pb
from sim.remote import robot_pb2_grpc as pb_grpc
from sim.remote._common import (
    AUTH_KEY,
    MAX_MESSAGE_BYTES,
    SCHEMA_KEY,
    SCHEMA_VERSION,
    EpisodeInterrupted,
    LinkError,
    is_loopback,
    read_file,
    read_token,
    split_address,
)

_TRANSIENT = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


class RemoteRobot(Robot):
    """A robot served by :class:`~sim.remote.RobotServer` at ``address``.

    Args:
        address: ``HOST:PORT`` of the server.
        token: the shared secret; or give ``token_file``.
        token_file: a file holding it (mode 0600).
        episode_length: steps after which the episode is handed back (the study's episode length);
            ``None``: only at the next ``reset`` or ``close``.
        tls_ca: PEM file of the certificate authority that signed the server's certificate; required
            unless ``address`` is a loopback address.
        tls_server_name: the name in the server's certificate, if it is not the address's host.
        client: a name for this learner in the server's log.
        call_timeout: seconds one step (or handshake) may take before it is retried.
        step_retries: retries of a step while the link is down before the episode is given up.
        queue_timeout: seconds ``reset`` may wait for the robot.
        schema_version: the schema this client speaks (tests set another to check the refusal).

    Raises:
        LinkError: the server cannot be reached or refuses this client.
        ConfigError: bad arguments (address form, a token file readable by others, TLS files).
    """

    def __init__(
        self,
        address: str,
        *,
        token: str | None = None,
        token_file: str | Path | None = None,
        episode_length: int | None = None,
        tls_ca: str | Path | None = None,
        tls_server_name: str | None = None,
        client: str = "learner",
        call_timeout: float = 30.0,
        step_retries: int = 3,
        queue_timeout: float = 24 * 3600.0,
        schema_version: int = SCHEMA_VERSION,
    ) -> None:
        split_address(address)
        if (token is None) == (token_file is None):
            raise ConfigError("a remote robot needs its server's token: give token or token_file (not both)")
        secret = token if token is not None else read_token(token_file)  # type: ignore[arg-type]
        if tls_ca is None and not is_loopback(address):
            raise ConfigError(
                f"{address} is another machine: the link needs TLS (tls_ca: the CA certificate that signed "
                "the server's); without TLS connect through 127.0.0.1 (e.g. an SSH tunnel)"
            )
        options = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            # a restarted server is found again within about half a second (gRPC's default backoff grows
            # from 1 s by 1.6x and can outlast a short call_timeout)
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.min_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 500),
        ]
        if tls_server_name:
            options.append(("grpc.ssl_target_name_override", tls_server_name))
        if tls_ca is not None:
            creds = grpc.ssl_channel_credentials(root_certificates=read_file(tls_ca, "TLS CA certificate"))
            self._channel = grpc.secure_channel(address, creds, options=options)
        else:
            self._channel = grpc.insecure_channel(address, options=options)
        self._stub = pb_grpc.RobotLinkStub(self._channel)
        self._metadata = ((SCHEMA_KEY, str(schema_version)), (AUTH_KEY, f"Bearer {secret}"))
        self.address = address
        self.client = client
        self.call_timeout = call_timeout
        self.step_retries = step_retries
        self.queue_timeout = queue_timeout
        self.episode_length = episode_length
        self._episode: str | None = None
        self._steps = 0
        self._sensors: dict[str, float] = {}
        self.waits: list[float] = []  # seconds each reset waited for the robot
        # waits up to call_timeout for the server (one that is restarting comes back within it)
        spaces = self._call("Describe", pb.DescribeRequest(client=client), timeout=call_timeout, ready=True)
        self._describe(spaces)

    # -------------------------------------------------------------- Robot

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Queue for the robot and start an episode (ending this client's open one, if any)."""
        self._end(complete=False)
        request = pb.BeginRequest(client=self.client, has_seed=seed is not None, seed=int(seed or 0))
        try:
            self._connect()
            reply = self._call("BeginEpisode", request, timeout=self.queue_timeout)
        except LinkError as exc:
            raise EpisodeInterrupted(f"could not start an episode on {self.address}: {exc}") from None
        self._episode, self._steps = reply.episode, 0
        self.waits.append(float(reply.waited))
        return self._state(reply)

    def step(self, command: np.ndarray) -> np.ndarray:
        """Hold ``command`` for one period on the robot (retried while the link is briefly down)."""
        if self._episode is None:
            raise EpisodeInterrupted("no episode is running on the remote robot: call reset first")
        u = self.command_space.validate(command)
        request = pb.StepRequest(episode=self._episode, step=self._steps + 1, command=u.tolist())
        for attempt in range(self.step_retries + 1):
            try:
                reply = self._stub.Step(
                    request, timeout=self.call_timeout, metadata=self._metadata, wait_for_ready=attempt > 0
                )
                break
            except grpc.RpcError as exc:
                code = exc.code()
                if code in _TRANSIENT and attempt < self.step_retries:
                    time.sleep(min(0.2 * 2**attempt, 2.0))
                    continue
                episode, self._episode = self._episode, None
                if code == grpc.StatusCode.INVALID_ARGUMENT and "command refused" in (exc.details() or ""):
                    raise CommandError(exc.details()) from None
                raise EpisodeInterrupted(
                    f"episode {episode[:8]} on {self.address} broke at step {request.step}: "
                    f"{code.name}: {exc.details()}"
                ) from None
        self._steps = int(reply.step)
        state = self._state(reply)
        if self.episode_length is not None and self._steps >= self.episode_length:
            self._end(complete=True)
        return state

    def sensors(self) -> dict[str, float]:
        return dict(self._sensors)

    def initial_state_distribution(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self._initial

    def metadata(self) -> dict[str, Any]:
        return dict(self._robot_metadata)

    def safe_command(self) -> np.ndarray:
        return self._safe.copy()

    def stop(self) -> None:
        """End the open episode early; the server stops the robot when an episode ends without a step."""
        self._end(complete=False)

    def close(self) -> None:
        """Hand back the robot (an open episode ends early) and close the connection."""
        try:
            self._end(complete=False)
        finally:
            self._channel.close()

    def episode_log(self) -> list[dict[str, Any]]:
        """The server's log of every episode it served (``episode, client, requested, start, end, steps,
        outcome``)."""
        reply = self._call("EpisodeLog", pb.LogRequest(), timeout=self.call_timeout)
        return [
            {k: getattr(r, k) for k in ("episode", "client", "requested", "start", "end", "steps", "outcome")}
            for r in reply.episodes
        ]

    # -------------------------------------------------------------- helpers

    def _connect(self) -> None:
        """Wait up to ``call_timeout`` for the channel to (re)connect (after a server restart the channel
        backs off; this waits for it instead of failing at once)."""
        try:
            self._stub.Describe(
                pb.DescribeRequest(client=self.client), timeout=self.call_timeout, metadata=self._metadata,
                wait_for_ready=True,
            )
        except grpc.RpcError as exc:
            raise LinkError(
                f"robot server {self.address} is unreachable (no answer in {self.call_timeout:g} s: "
                f"{exc.code().name})"
            ) from None

    def _call(self, method: str, request: Any, timeout: float, ready: bool = False) -> Any:
        try:
            return getattr(self._stub, method)(
                request, timeout=timeout, metadata=self._metadata, wait_for_ready=ready
            )
        except grpc.RpcError as exc:
            code = exc.code()
            if code == grpc.StatusCode.UNAUTHENTICATED:
                raise LinkError(f"robot server {self.address} refused the token: {exc.details()}") from None
            if code == grpc.StatusCode.FAILED_PRECONDITION and "schema" in (exc.details() or ""):
                raise LinkError(f"robot server {self.address}: {exc.details()}") from None
            if code == grpc.StatusCode.UNAVAILABLE or (ready and code == grpc.StatusCode.DEADLINE_EXCEEDED):
                raise LinkError(f"robot server {self.address} is unreachable: {exc.details()}") from None
            raise LinkError(
                f"robot server {self.address}: {method} failed: {code.name}: {exc.details()}"
            ) from None

    def _end(self, complete: bool) -> None:
        episode, self._episode = self._episode, None
        if episode is None:
            return
        try:
            self._stub.EndEpisode(
                pb.EndRequest(episode=episode, complete=complete),
                timeout=self.call_timeout,
                metadata=self._metadata,
            )
        except grpc.RpcError:
            pass  # the server abandons an episode nobody steps, and stops the robot

    def _state(self, reply: Any) -> np.ndarray:
        self._sensors = dict(reply.sensors)
        state = np.asarray(list(reply.state), dtype=np.float64)
        if state.shape != (self.state_space.dim,):
            raise EpisodeInterrupted(
                f"robot server {self.address} sent a state of {state.size} entries; its layout has "
                f"{self.state_space.dim}"
            )
        return state

    def _describe(self, spaces: Any) -> None:
        if spaces.schema_version != SCHEMA_VERSION:
            raise LinkError(
                f"robot server {self.address} speaks schema {spaces.schema_version}; this client "
                f"{SCHEMA_VERSION}"
            )
        self.name = f"remote:{spaces.robot_name}"
        self.state_space = StateSpace(
            tuple(spaces.state_names), tuple(spaces.state_units), tuple(int(i) for i in spaces.angle_indices)
        )
        self.command_space = CommandSpace(
            tuple(spaces.command_names),
            np.asarray(list(spaces.command_low), dtype=np.float64),
            np.asarray(list(spaces.command_high), dtype=np.float64),
            binary_groups=tuple(tuple(g) for g in json.loads(spaces.command_binary_groups_json or "[]")),
        )
        self.control_period = float(spaces.control_period)
        self.step_deadline = float(spaces.step_deadline)
        self._safe = np.asarray(list(spaces.safe_command), dtype=np.float64)
        self._robot_metadata = json.loads(spaces.metadata_json or "{}")
        S = self.state_space.dim
        if spaces.initial_mean:
            mean = np.asarray(list(spaces.initial_mean), dtype=np.float64)
            cov = np.asarray(list(spaces.initial_cov), dtype=np.float64).reshape(S, S)
            self._initial: tuple[np.ndarray, np.ndarray] | None = (mean, cov)
        else:
            self._initial = None
