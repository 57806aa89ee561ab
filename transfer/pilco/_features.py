"""State features for the policy and the loss: angles replaced by their sine and cosine.

A state ``x`` (`S`) with angle entries ``a`` maps to features ``x~ = [x_j (non-angle j, in order),
sin x_a1, cos x_a1, sin x_a2, cos x_a2, ...]``. Under a Gaussian state the feature moments are exact
(pilco ``gTrig``, ``dynamics_models.trig_moments``); their cross-covariance with the state comes back as
a gain ``G`` with
``Cov[x, x~] = cov @ G``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from dynamics_models import trig_moments


class TrigFeatures:
    """Feature map that keeps non-angle entries and replaces angles by (sin, cos).

    Args:
        state_dim: ``S``, length of the state vector.
        angle_indices: state entries that are angles in radians.
        dims: the state entries to use (default all); entries not listed are dropped.
    """

    def __init__(
        self, state_dim: int, angle_indices: Sequence[int], dims: Sequence[int] | None = None
    ) -> None:
        dims = list(range(state_dim)) if dims is None else [int(d) for d in dims]
        angles = set(int(a) for a in angle_indices)
        bad = [d for d in dims if not 0 <= d < state_dim]
        if bad:
            raise ValueError(f"feature dims {bad} outside the state's 0..{state_dim - 1}")
        self.state_dim = state_dim
        self.linear_dims = [d for d in dims if d not in angles]
        self.angle_dims = [d for d in dims if d in angles]
        self.dim = len(self.linear_dims) + 2 * len(self.angle_dims)

    def point(self, x: Tensor) -> Tensor:
        """Features of states ``x`` (`... x S`) → `... x D~`."""
        parts = [x[..., self.linear_dims]]
        if self.angle_dims:
            a = x[..., self.angle_dims]
            parts.append(torch.stack([torch.sin(a), torch.cos(a)], dim=-1).flatten(-2))
        return torch.cat(parts, dim=-1)

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact feature moments under ``x ~ N(mean, cov)``.

        Args:
            mean: `... x S` state mean.
            cov: `... x S x S` state covariance.

        Returns:
            ``(m~, s~, G)``: feature mean `... x D~`, covariance `... x D~ x D~` and gain `S x D~` or
            `... x S x D~` with ``Cov[x, x~] = cov @ G``.
        """
        S = self.state_dim
        eye = torch.eye(S, dtype=mean.dtype, device=mean.device)
        P = eye[self.linear_dims]  # L x S
        m_lin = mean[..., self.linear_dims]
        if not self.angle_dims:
            s_lin = cov[..., self.linear_dims, :][..., :, self.linear_dims]
            return m_lin, s_lin, P.T.expand(*mean.shape[:-1], S, P.shape[0])
        mt, st, _, vt = trig_moments(mean, cov, self.angle_dims, return_v=True, validate=False)
        G = torch.cat([P.T.expand(*vt.shape[:-2], S, P.shape[0]), vt], dim=-1)  # ... x S x D~
        m = torch.cat([m_lin, mt], dim=-1)
        cross = cov @ G  # Cov[x, x~]
        s_lt = cross[..., self.linear_dims, P.shape[0]:]  # Cov[x_lin, trig]
        s_ll = cov[..., self.linear_dims, :][..., :, self.linear_dims]
        top = torch.cat([s_ll, s_lt], dim=-1)
        bottom = torch.cat([s_lt.transpose(-1, -2), st], dim=-1)
        s = torch.cat([top, bottom], dim=-2)
        return m, 0.5 * (s + s.transpose(-1, -2)), G
