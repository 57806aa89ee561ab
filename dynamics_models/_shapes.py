"""Broadcasting of batch shapes, in plain Python.

``torch.broadcast_shapes`` goes through ``torch._refs`` and costs some 50-90 microseconds a call on CPU;
the moment-matching steps call it several times per rollout step, about 3 % of a policy search's
objective evaluation. :func:`broadcast_shapes` gives the same result (and the same ``RuntimeError`` on
shapes that do not broadcast) at a few microseconds.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """The shape that ``shapes`` broadcast to (numpy rules), as ``torch.broadcast_shapes``.

    Raises:
        RuntimeError: when two shapes have different sizes other than 1 in one dimension.
    """
    n = max((len(s) for s in shapes), default=0)
    out = [1] * n
    for s in shapes:
        for i, d in enumerate(s, n - len(s)):
            if d != 1:
                if out[i] != 1 and out[i] != d:
                    raise RuntimeError(
                        f"shapes {[tuple(x) for x in shapes]} do not broadcast: size {out[i]} against {d} "
                        f"at dimension {i}"
                    )
                out[i] = int(d)
    return torch.Size(out)
