"""What the robot-side server and the learner-side client share: the schema version, the metadata keys,
the token file, TLS credentials and the link's errors."""

from __future__ import annotations

import ipaddress
import os
import secrets
import stat
from pathlib import Path

from sim.errors import ConfigError, SwimgaitError

SCHEMA_VERSION = 1
"""Version of ``sim/remote/robot.proto`` (package ``swimgait.robot.v1``) this code speaks."""

SCHEMA_KEY = "swimgait-schema"
AUTH_KEY = "authorization"

MAX_MESSAGE_BYTES = 1 << 20
"""Largest message either side accepts (a state or command is a few hundred bytes)."""


class LinkError(SwimgaitError, ConnectionError):
    """The robot link failed: the server is unreachable, refused the client, or broke off an episode."""


class EpisodeInterrupted(LinkError):
    """An episode could not be finished (the link dropped, the server abandoned it, a step overran its
    deadline). Its states are discarded: it is never recorded as complete."""


def read_token(path: str | Path) -> str:
    """The shared secret of a token file (its first line, stripped).

    Raises:
        ConfigError: the file is missing, empty, or readable by others than its owner.
    """
    path = Path(path).expanduser()
    try:
        mode = path.stat().st_mode
        token = path.read_text().strip().splitlines()[0].strip() if path.read_text().strip() else ""
    except OSError as exc:
        raise ConfigError(f"robot link token file {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(
            f"robot link token file {path} is readable by others (mode {stat.S_IMODE(mode):o}); "
            f"chmod 600 {path}"
        )
    if len(token) < 16:
        raise ConfigError(f"robot link token file {path} holds no token of at least 16 characters")
    return token


def write_token(path: str | Path) -> str:
    """Create a token file with a fresh random token (mode 0600) and return the token; refuses to
    overwrite an existing file."""
    path = Path(path).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(
            f"{path} exists; the server reads its token from it (or choose another file)"
        ) from None
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token


def self_signed_certificate(folder: str | Path, name: str = "localhost", days: int = 1) -> tuple[Path, Path]:
    """Make a self-signed TLS certificate and key for ``name`` in ``folder`` with the ``openssl`` command
    (for trying TLS on one machine; a lab uses certificates from its own CA). Returns ``(cert, key)``; the
    certificate is also the client's ``tls_ca``.

    Raises:
        ConfigError: no ``openssl`` command, or it failed.
    """
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        raise ConfigError("making a certificate needs the openssl command (Debian: apt-get install openssl)")
    folder = Path(folder)
    cert, key = folder / f"{name}.pem", folder / f"{name}.key"
    done = subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
         "-days", str(days), "-subj", f"/CN={name}", "-addext", f"subjectAltName=DNS:{name}"],
        capture_output=True, text=True,
    )
    if done.returncode != 0:
        raise ConfigError(f"openssl failed to make a certificate: {done.stderr.strip()}")
    return cert, key


def is_loopback(address: str) -> bool:
    """Whether ``HOST:PORT`` names this machine only (127.0.0.0/8, ::1 or localhost)."""
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def split_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` → ``(host, port)``; raises a :class:`ConfigError` naming the valid form."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"a robot link address is HOST:PORT, e.g. 127.0.0.1:50051 (got {address!r})")
    return host, int(port)


def read_file(path: str | Path, what: str) -> bytes:
    """The bytes of a TLS file, or a :class:`ConfigError` naming it."""
    path = Path(path).expanduser()
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{what} {path}: {exc.strerror}") from None
