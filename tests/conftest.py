"""Shared test settings.

MuJoCo renders headless through EGL unless a display is set (as the CLI and sim.render do).

One torch thread for the whole session: the tensors are small, the test machine's two cores are shared,
and results that must match exactly (save/load round trips) then come from the same thread count as the
module-level fixtures that built them.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # headless rendering; must be set before any test imports mujoco

import torch  # noqa: E402

torch.set_num_threads(1)
