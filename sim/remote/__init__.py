"""A real robot over the network: a robot-side gRPC server and a learner-side :class:`RemoteRobot`.

- :class:`RobotServer` (``swimgait robot-server``) serves any :class:`~sim.interface.Robot`: token and
  schema version checked on every call, commands checked against the robot's bounds, one episode at a time
  in request order, a watchdog that stops the robot when its learner goes silent.
- :class:`RemoteRobot` is the robot a learner (or a study: ``target: {remote: {address: HOST:PORT}}``)
  drives.

The wire format is ``sim/remote/robot.proto`` (protobuf, package ``swimgait.robot.v1``); the generated
modules ``robot_pb2*.py`` are committed, and ``python -m sim.remote.generate`` rebuilds them (needs
grpcio-tools). A physical robot's adapter: ``docs/robot-link.md``.
"""

from sim.remote._common import (
    SCHEMA_VERSION,
    EpisodeInterrupted,
    LinkError,
    read_token,
    self_signed_certificate,
    write_token,
)
from sim.remote.client import RemoteRobot
from sim.remote.server import RobotServer

__all__ = [
    "SCHEMA_VERSION",
    "EpisodeInterrupted",
    "LinkError",
    "RemoteRobot",
    "RobotServer",
    "read_token",
    "self_signed_certificate",
    "write_token",
]
