"""Rebuild ``robot_pb2.py`` and ``robot_pb2_grpc.py`` from ``robot.proto`` (needs grpcio-tools).

Run from anywhere: ``python -m sim.remote.generate``. The generated files are committed, so users need
only grpcio and protobuf; ``tests/test_remote.py`` checks that they match the schema.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def generate(out: Path = ROOT) -> list[Path]:
    """Run protoc on ``sim/remote/robot.proto`` with ``out`` as the output root; returns the files."""
    from grpc_tools import protoc

    (out / "sim" / "remote").mkdir(parents=True, exist_ok=True)
    code = protoc.main(
        [
            "protoc",
            f"-I{ROOT}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            str(ROOT / "sim/remote/robot.proto"),
        ]
    )
    if code != 0:
        raise RuntimeError(f"protoc failed with exit status {code}")
    return [out / "sim/remote/robot_pb2.py", out / "sim/remote/robot_pb2_grpc.py"]


if __name__ == "__main__":
    for path in generate():
        print(f"wrote {path}")
    sys.exit(0)
