"""The C build cache (``sim._cbuild``): one compile when processes build at once, a damaged cached
library rebuilt, and a message when (and only when) it compiles."""

from __future__ import annotations

import ctypes
import subprocess
import sys
from pathlib import Path

import pytest

from sim import _cbuild

SOURCE = "int swimgait_answer(void) { return 42; }\n"

BUILD = """
import sys
from pathlib import Path
from sim import _cbuild
src = Path(sys.argv[1])
path = _cbuild.build_library(_cbuild.compiler(), src, "tiny", b"key", [["-shared", "-fPIC", str(src)]])
print(path)
"""


@pytest.fixture
def tiny(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    if _cbuild.compiler() is None:
        pytest.skip("no C compiler on this machine")
    monkeypatch.setenv("SWIMGAIT_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "tiny.c"
    src.write_text(SOURCE)
    return src


def test_processes_building_at_once_compile_once(tiny: Path, tmp_path: Path) -> None:
    import os

    env = {**os.environ, "SWIMGAIT_CACHE": str(tmp_path / "cache")}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", BUILD, str(tiny)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(4)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert len({o.strip() for o, _ in outs}) == 1  # the same library
    assert sum("compiling tiny.c" in e for _, e in outs) == 1  # compiled (and said so) once


def test_a_damaged_cached_library_is_rebuilt(tiny: Path, capsys: pytest.CaptureFixture) -> None:
    def build(force: bool) -> Path:
        return _cbuild.build_library(
            _cbuild.compiler(), tiny, "tiny", b"key", [["-shared", "-fPIC", str(tiny)]], force=force
        )

    path = build(False)
    path.write_bytes(path.read_bytes()[:100])  # truncated, as a crash or a full disk leaves it
    lib = _cbuild.load_library(build, lambda p: ctypes.CDLL(str(p)))
    assert lib.swimgait_answer() == 42
    err = capsys.readouterr().err
    assert "does not load" in err and "compiling it again" in err
    build(False)
    assert "compiling" not in capsys.readouterr().err  # cached: silent
