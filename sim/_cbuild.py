"""Compile a C source of the project into a cached shared library (the hydrodynamics plugin, the fused
moment-matching kernel).

The system C compiler (``$CC``, else ``cc``/``gcc``/``clang``) builds it into a per-user cache
(``$SWIMGAIT_CACHE`` or ``~/.cache/swimgait``), under a name keyed by whatever the caller says decides
the result (source, flags, compiler version, CPU, ...); later processes find it there. Builders take a
lock on ``<library>.lock`` (two processes starting at once compile it once: the second waits and finds it
built), write a temporary file and move it into place atomically, and say on stderr that they are compiling
(once per machine and source). :func:`load_library` loads a cached library and rebuilds it once when the
cached file is damaged.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def compiler() -> str | None:
    """The C compiler to use, or None when there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def compiler_version(cc: str) -> str:
    """What ``cc --version`` prints (part of every cache key)."""
    return subprocess.run([cc, "--version"], capture_output=True, text=True).stdout


def cache_dir() -> Path:
    """Where compiled libraries are kept (``$SWIMGAIT_CACHE`` or ``~/.cache/swimgait``)."""
    root = os.environ.get("SWIMGAIT_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "swimgait"


def build_library(
    cc: str,
    source: Path,
    stem: str,
    key: bytes,
    attempts: Sequence[Sequence[str]],
    *,
    force: bool = False,
    on_retry: Callable[[str], None] | None = None,
) -> Path:
    """Compile into ``<cache>/<stem>-<hash of key>.so`` unless it is there already.

    Args:
        cc: the compiler (:func:`compiler`).
        source: the C file (named in the error).
        stem: the library's name before its key.
        key: everything that decides the library (hashed into its file name).
        attempts: argument lists for ``cc`` without the output (``-o``, added), tried in turn until one
            compiles (a fallback without an optional feature, say).
        force: compile even when the cached library exists.
        on_retry: called with the compiler's message when an attempt fails and another follows.

    Raises:
        RuntimeError: every attempt failed (with the last compiler message).
    """
    out = cache_dir() / f"{stem}-{hashlib.sha256(key).hexdigest()[:16]}.so"
    if out.exists() and not force:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be compiling it: wait for it
        if out.exists() and not force:
            return out
        sys.stderr.write(f"swimgait: compiling {source.name} once for this machine, into {out.parent}\n")
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
        os.close(fd)
        try:
            for i, args in enumerate(attempts):
                res = subprocess.run([cc, *args, "-o", tmp], capture_output=True, text=True)
                if res.returncode == 0:
                    os.replace(tmp, out)
                    return out
                if i + 1 < len(attempts) and on_retry is not None:
                    on_retry(res.stderr.strip())
            raise RuntimeError(f"compiling {source.name} with {cc} failed:\n{res.stderr.strip()}")
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def load_library(build: Callable[[bool], Path], load: Callable[[Path], T]) -> T:
    """``load(build(False))``; when loading the cached file fails (a damaged or truncated library), build it
    again (``build(True)``) and load that.

    Raises:
        OSError: the fresh library does not load either.
    """
    path = build(False)
    try:
        return load(path)
    except OSError as exc:
        sys.stderr.write(f"swimgait: the cached {path.name} does not load ({exc}); compiling it again\n")
        return load(build(True))
