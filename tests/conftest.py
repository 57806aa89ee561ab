"""Shared test settings.

One torch thread for the whole session: the tensors are small, the test machine's two cores are shared,
and results that must match exactly (save/load round trips) then come from the same thread count as the
module-level fixtures that built them.
"""

from __future__ import annotations

import torch

torch.set_num_threads(1)
