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

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(params=["fused", "torch"])
def contract_path(request, monkeypatch):
    """Runs a test through the C library (``dynamics_models._fused``) and through the torch formulas."""
    from dynamics_models import _fused

    if request.param == "torch":
        monkeypatch.setattr(_fused, "kernel", lambda: None)
    else:
        k = _fused.built_kernel()  # the kernel itself, even where the torch path is the faster default
        if k is None:
            if _fused._compiler() is not None:
                pytest.fail("a C compiler is present but the fused kernel did not build (see the log)")
            pytest.skip("no C compiler: the fused kernel cannot be built here")
        monkeypatch.setattr(_fused, "kernel", lambda: k)
    return request.param
