"""Single-robot mode: one target robot, shared by every learning run of a study (paper Sec. IV-B).

The paper's robot swam one task's episode while the learning jobs of up to 20 tasks ran off-board; an
episode of a task whose policy was ready waited in a queue for the robot. Here the one target robot lives
in a :class:`RobotService` (its own process for the process pool, a threaded actor on Ray); each learning
run drives it through a :class:`QueuedRobot`, an ordinary :class:`~sim.interface.Robot` whose ``reset``
waits for the robot (first come, first served) and which hands the robot back after ``episode_length``
steps. Learning (GP fitting, policy optimisation) never holds the robot.

The service logs every episode (when it was requested, started and ended) for the robot-utilisation
figures of the report.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from multiprocessing.managers import BaseManager, RemoteError
from typing import Any

import numpy as np

from sim.errors import ConfigError
from sim.interface import Robot


class RobotService:
    """Owns the one target robot and serves whole episodes, one at a time, in request order.

    Args:
        study: the resolved study as a dict (``Study.model_dump(mode="json", by_alias=True)``).
        pace: wall seconds per robot second (1 = real time); 0 returns as fast as the robot does.
    """

    def __init__(self, study: dict[str, Any], pace: float = 0.0) -> None:
        from transfer.study._config import study_from_dict
        from transfer.study._worker import build_target_robot

        self._study = study_from_dict(study, source="<robot service>")
        self._robot = build_target_robot(self._study)
        self._pace = pace
        self._cond = threading.Condition()
        self._queue: deque[str] = deque()
        self._owner: str | None = None
        self._current: dict[str, Any] = {}
        self._log: list[dict[str, Any]] = []
        self._last_step = 0.0

    def describe(self) -> dict[str, Any]:
        """The robot's spaces, control period, name and metadata (for :class:`QueuedRobot`)."""
        r = self._robot
        return {
            "state_space": r.state_space,
            "command_space": r.command_space,
            "control_period": r.control_period,
            "name": r.name,
            "metadata": r.metadata(),
            "initial": r.initial_state_distribution() if hasattr(r, "initial_state_distribution") else None,
        }

    def begin(self, client: str, seed: int | None, unit: str = "") -> tuple[np.ndarray, dict[str, float]]:
        """Wait for the robot (first come, first served), then reset it; returns ``(state, sensors)``."""
        requested = time.time()
        with self._cond:
            self._queue.append(client)
            while self._owner is not None or self._queue[0] != client:
                self._cond.wait()
            self._queue.popleft()
            self._owner = client
        start = time.time()
        self._current = {
            "client": client,
            "unit": unit,
            "seed": seed,
            "requested": requested,
            "start": start,
            "steps": 0,
        }
        try:
            x = self._robot.reset(seed)
        except BaseException:
            self._release()
            raise
        self._last_step = time.time()
        return np.asarray(x, dtype=np.float64), self._robot.sensors()

    def step(self, client: str, command: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        """One control period for the client holding the robot; returns ``(state, sensors)``."""
        if self._owner != client:
            raise ConfigError(
                f"robot step from {client!r}, which does not hold the robot ({self._owner!r} does)"
            )
        try:
            x = self._robot.step(command)
        except BaseException:
            self._release()
            raise
        if self._pace > 0:
            wait = self._last_step + self._pace * self._robot.control_period - time.time()
            if wait > 0:
                time.sleep(wait)
        self._last_step = time.time()
        self._current["steps"] += 1
        return np.asarray(x, dtype=np.float64), self._robot.sensors()

    def end(self, client: str) -> None:
        """Hand the robot back (the episode is over)."""
        if self._owner != client:
            return
        self._release()

    def _release(self) -> None:
        with self._cond:
            if self._current:
                self._log.append({**self._current, "end": time.time()})
                self._current = {}
            self._owner = None
            self._cond.notify_all()

    def log(self) -> list[dict[str, Any]]:
        """One dict per episode served: ``client, unit, seed, requested, start, end, steps``."""
        return list(self._log)


# ---------------------------------------------------------------------- process-pool transport

_SERVICE: RobotService | None = None
_SERVICE_LOCK = threading.Lock()


def _get_service(study: dict[str, Any] | None = None, pace: float = 0.0) -> RobotService:
    global _SERVICE
    with _SERVICE_LOCK:
        if _SERVICE is None:
            if study is None:
                raise ConfigError("the robot service was not started")
            _SERVICE = RobotService(study, pace)
        return _SERVICE


class _RobotManager(BaseManager):
    pass


def _remote_cause(exc: RemoteError) -> str:
    """The last ``Type: message`` line of a traceback sent by a manager's process."""
    lines = [ln for ln in str(exc).splitlines() if ln.strip() and not ln.startswith((" ", "-"))]
    for line in reversed(lines):
        if ": " in line and not line.startswith("Traceback"):
            return line.split(": ", 1)[1] if line.split(": ", 1)[0].endswith(("Error", "Exception")) else line
    return str(exc).strip()


_RobotManager.register("robot", callable=_get_service)


class ManagerChannel:
    """Talks to a :class:`RobotService` in a manager process (picklable: carries address and key)."""

    def __init__(self, address: Any, authkey: bytes) -> None:
        self.address = address
        self.authkey = authkey
        self._proxy: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {"address": self.address, "authkey": self.authkey, "_proxy": None}

    def call(self, method: str, *args: Any) -> Any:
        """Call ``RobotService.<method>(*args)``."""
        if self._proxy is None:
            mgr = _RobotManager(address=self.address, authkey=self.authkey)
            mgr.connect()
            self._proxy = mgr.robot()
        return getattr(self._proxy, method)(*args)


class RayChannel:
    """Talks to a :class:`RobotService` Ray actor."""

    def __init__(self, actor: Any) -> None:
        self.actor = actor

    def call(self, method: str, *args: Any) -> Any:
        """Call ``RobotService.<method>(*args)``."""
        import ray

        return ray.get(getattr(self.actor, method).remote(*args))


class RobotHost:
    """Starts the robot service for a study and hands out channels to it.

    Args:
        study: the resolved study as a dict.
        pace: wall seconds per robot second.
        kind: ``"process"`` (a manager process; used by the process pool and serial executors) or
            ``"ray"`` (a threaded actor).
        max_clients: the most learning runs that may wait at once (Ray actor concurrency).
    """

    def __init__(self, study: dict[str, Any], pace: float, kind: str, max_clients: int = 64) -> None:
        self.kind = kind
        if kind == "ray":
            import ray

            actor_cls = ray.remote(num_cpus=0, max_concurrency=max_clients + 2)(RobotService)
            self._actor = actor_cls.remote(study, pace)
            self.channel: ManagerChannel | RayChannel = RayChannel(self._actor)
            self.channel.call("describe")  # fail early if the robot cannot be built
        else:
            import multiprocessing
            import os
            import secrets

            from transfer.study._executors import watch_parent

            key = secrets.token_bytes(16)
            self._mgr = _RobotManager(
                address=("127.0.0.1", 0), authkey=key, ctx=multiprocessing.get_context("spawn")
            )
            self._mgr.start(watch_parent, (os.getpid(),))  # the robot's process ends with the engine
            try:
                self._mgr.robot(study, pace)  # build the service (and the robot) now
            except RemoteError as exc:  # the robot's process sends the traceback as text
                self._mgr.shutdown()
                raise ConfigError(f"the target robot could not be built: {_remote_cause(exc)}") from None
            self.channel = ManagerChannel(self._mgr.address, key)

    def log(self) -> list[dict[str, Any]]:
        """The service's episode log."""
        return self.channel.call("log")

    def close(self) -> None:
        """Stop the service."""
        if self.kind == "ray":
            import ray

            ray.kill(self._actor)
        else:
            self.channel._proxy = None
            self._mgr.shutdown()


class QueuedRobot(Robot):
    """A :class:`~sim.interface.Robot` backed by the shared robot service.

    ``reset`` queues for the robot; after ``episode_length`` steps (or the next ``reset``, or ``close``)
    the robot is handed back.

    Args:
        channel: a :class:`ManagerChannel` or :class:`RayChannel`.
        episode_length: control periods per episode.
        client: this run's name in the queue and the log.
    """

    def __init__(self, channel: ManagerChannel | RayChannel, episode_length: int, client: str) -> None:
        self._channel = channel
        self._length = episode_length
        self._client = client
        info = channel.call("describe")
        self.state_space = info["state_space"]
        self.command_space = info["command_space"]
        self.control_period = info["control_period"]
        self.name = info["name"]
        self._metadata = info["metadata"]
        self._initial = info["initial"]
        self._holding = False
        self._steps = 0
        self._sensors: dict[str, float] = {}

    def reset(self, seed: int | None = None) -> np.ndarray:
        if self._holding:
            self._channel.call("end", self._client)
        x, self._sensors = self._channel.call("begin", self._client, seed, self._client)
        self._holding = True
        self._steps = 0
        return x

    def step(self, command: np.ndarray) -> np.ndarray:
        if not self._holding:
            raise ConfigError(f"{self._client}: step() before reset() on the shared robot")
        x, self._sensors = self._channel.call("step", self._client, np.asarray(command, dtype=np.float64))
        self._steps += 1
        if self._steps >= self._length:
            self._channel.call("end", self._client)
            self._holding = False
        return x

    def sensors(self) -> dict[str, float]:
        return dict(self._sensors)

    def metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    def initial_state_distribution(self) -> Any:
        return self._initial

    def close(self) -> None:
        if self._holding:
            self._channel.call("end", self._client)
            self._holding = False
