"""Compile a C source of the project into a cached shared library (the hydrodynamics plugin, the fused
moment-matching kernel).

The system C compiler (``$CC``, else ``cc``/``gcc``/``clang``) builds it into a per-user cache
(``$SWIMGAIT_CACHE`` or ``~/.cache/swimgait``), under a name keyed by whatever the caller says decides
the result (source, flags, compiler version, CPU, ...); later processes find it there. Concurrent builders
each write their own temporary file and move it into place atomically.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path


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
