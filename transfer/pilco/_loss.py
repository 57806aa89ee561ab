"""The saturating loss of PILCO and its exact expectation under a Gaussian state.

``L(x) = 1 - exp(-1/2 (y(x) - z)^T W (y(x) - z))`` where ``y`` are the loss features of the state: rate
and other non-angle entries as they are, angle entries as ``(sin, cos)`` pairs, so an angle's distance
to its target is the chord in the (sin, cos) plane (pilcoV0.9 ``lossSat`` with angle dims), which equals
the angle error to second order. ``W = diag(weights) / width^2``, with each angle's weight on both its
sine and cosine. Entries with zero weight are ignored. This is the loss ``sim.tasks.Task.loss`` defines.

A full weight matrix (pilcoV0.9 ``cost.W``, whose cart-pole loss on the pole tip couples the cart's
position with the angle's sine) is given on the loss features with ``feature_weights``: a symmetric positive
semi-definite `D~ x D~` matrix over the features in :attr:`feature_names` order (the weighted non-angle
entries in state order, then ``sin``/``cos`` of each weighted angle). ``weights`` then only picks the
entries that enter the loss (those > 0). The expectation stays exact in the same sense.

Several widths make a scale mixture, the mean of one saturating loss per width (pilcoV0.9 ``loss_cp.m``
and its siblings: ``cost.width`` an array, "scale mixture of immediate costs"): the wide terms keep a
gradient far from the target, the narrow ones reward precision near it. Its expectation stays exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sim.errors import ConfigError
from sim.interface import StateSpace
from sim.tasks import loss_widths
from transfer.pilco._features import TrigFeatures


class SaturatingLoss:
    """Saturating loss on a robot's state (values in ``[0, 1]``; 0 at the target).

    Args:
        state_space: the robot's state layout (its ``angle_indices`` pick the angles).
        target: `S` target state (radians for angles, state units otherwise).
        weights: `S` non-negative diagonal weights, 1/unit² (1/rad² on an angle's squared chord); zero
            ignores that entry.
        width: loss width, dimensionless, > 0: the quadratic form is divided by ``width²`` (with unit
            weight the loss reaches ``1 - exp(-1/2)`` at a distance of ``width`` units); or a sequence of
            widths, whose losses are averaged (a scale mixture).
        feature_weights: optional `D~ x D~` symmetric positive semi-definite weight matrix on the loss
            features (:attr:`feature_names`), replacing the diagonal one ``weights`` implies; ``weights``
            still picks the entries whose features it covers.

    Attributes:
        width: the width as given (a float, or a tuple of floats for a mixture).
        widths: the widths as a tuple (one entry for a plain saturating loss).

    Raises:
        ConfigError: on wrong shapes, negative or all-zero weights, or a non-positive width.
    """

    def __init__(self, state_space: StateSpace, target: Any, weights: Any,
                 width: float | Sequence[float], *, feature_weights: Any = None) -> None:
        S = state_space.dim
        target = np.asarray(target, dtype=np.float64).reshape(-1)
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if target.shape != (S,) or weights.shape != (S,):
            raise ConfigError(
                f"loss target has shape {target.shape} and weights {weights.shape}; the state "
                f"{state_space.names} needs ({S},) for both"
            )
        if not (np.all(np.isfinite(target)) and np.all(np.isfinite(weights))):
            raise ConfigError("loss target and weights must be finite")
        if np.any(weights < 0) or not np.any(weights > 0):
            raise ConfigError(f"loss weights must be >= 0 with at least one > 0; got {weights.tolist()}")
        widths = loss_widths(width)
        if widths is None:
            raise ConfigError(f"loss width must be a positive number or a list of them, got {width!r}")
        self.widths = widths
        self.width: float | tuple[float, ...] = self.widths[0] if np.ndim(width) == 0 else self.widths
        self.state_space = state_space
        self.target = target
        self.weights = weights
        dims = [int(i) for i in np.flatnonzero(weights > 0)]
        self.features = TrigFeatures(S, state_space.angle_indices, dims)
        f = self.features
        z = torch.as_tensor(target, dtype=torch.float64).unsqueeze(0)
        self._z = f.point(z)[0]  # D~
        w = [weights[d] for d in f.linear_dims] + [weights[d] for d in f.angle_dims for _ in (0, 1)]
        names = state_space.names
        trig = [f"{p}({names[d]})" for d in f.angle_dims for p in ("sin", "cos")]
        self.feature_names = tuple([names[d] for d in f.linear_dims] + trig)
        if feature_weights is None:
            self.feature_weights: np.ndarray | None = None
            W = np.diag(w)
        else:
            W = np.asarray(feature_weights, dtype=np.float64)
            n = len(self.feature_names)
            if W.shape != (n, n):
                raise ConfigError(
                    f"feature_weights has shape {W.shape}; the loss features {list(self.feature_names)} need "
                    f"({n}, {n})"
                )
            if not np.all(np.isfinite(W)) or not np.allclose(W, W.T, rtol=1e-12, atol=1e-12):
                raise ConfigError("feature_weights must be a finite symmetric matrix")
            lowest = float(np.linalg.eigvalsh(W).min())
            if lowest < -1e-12 * max(1.0, float(np.abs(W).max())):
                raise ConfigError(
                    f"feature_weights must be positive semi-definite (an eigenvalue is {lowest:.3g})"
                )
            self.feature_weights = W
        # W = R R^T with R = W^1/2 (symmetric square root; exact for a diagonal W)
        vals, vecs = np.linalg.eigh(W)
        self._W = torch.as_tensor(W, dtype=torch.float64)  # at width 1, D~ x D~
        self._R = torch.as_tensor((vecs * np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T, dtype=torch.float64)
        self._c = [1.0 / v**2 for v in self.widths]  # the quadratic form's scale per width

    @classmethod
    def from_task(cls, task: Any, state_space: StateSpace) -> SaturatingLoss:
        """Build the loss of a task (anything with ``loss_target``, ``loss_weights`` and ``width``)."""
        return cls(state_space, task.loss_target(state_space), task.loss_weights(state_space), task.width)

    # ---------------------------------------------------------------------------------------------------
    def point(self, states: Tensor) -> Tensor:
        """Loss at exact states.

        Args:
            states: `... x S` states.

        Returns:
            `...` losses in ``[0, 1]``.
        """
        d = self.features.point(states) - self._z.to(states)
        quad = ((d @ self._W.to(states)) * d).sum(-1)
        return sum(-torch.expm1(-0.5 * c * quad) for c in self._c) / len(self._c)

    def moments(self, mean: Tensor, cov: Tensor, *, variance: bool = False) -> tuple[Tensor, Tensor | None]:
        """Exact expectation (and optionally variance) of the loss under ``x ~ N(mean, cov)``.

        The loss features are moment-matched exactly (sin/cos of Gaussian angles) and treated as Gaussian,
        as in pilco ``lossSat``; for a state without weighted angles the result is exact.

        Args:
            mean: `... x S` state mean.
            cov: `... x S x S` state covariance.
            variance: also return ``Var[L]``.

        Returns:
            ``(E[L] `...`, Var[L] `...` or None)``.
        """
        m, s, _ = self.features.moments(mean, cov)
        R = self._R.to(mean)
        d = (m - self._z.to(mean)) @ R  # W^1/2 (m - z)  (R symmetric)
        eye = torch.eye(R.shape[0], dtype=mean.dtype, device=mean.device)
        rs = R @ s @ R  # W^1/2 s W^1/2

        def q(scale: float) -> Tensor:  # E[exp(-1/2 scale (y - z)^T W (y - z))]
            B = eye + scale * rs
            L = torch.linalg.cholesky(B)
            y = torch.cholesky_solve(d.unsqueeze(-1), L).squeeze(-1)
            logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
            return torch.exp(-0.5 * logdet - 0.5 * scale * (d * y).sum(-1))

        n = len(self._c)
        q1 = sum(q(c) for c in self._c) / n  # E[1 - L]
        expected = 1.0 - q1
        if not variance:
            return expected, None
        q2 = sum(q(a + b) for a in self._c for b in self._c) / n**2  # E[(1 - L)^2]
        return expected, (q2 - q1 * q1).clamp_min(0.0)

    def expected(self, mean: Tensor, cov: Tensor) -> Tensor:
        """``E[L(x)]`` for ``x ~ N(mean, cov)``: `... x S`, `... x S x S` → `...`."""
        return self.moments(mean, cov)[0]

    def episode_cost(self, states: Any) -> float:
        """Actual cumulative loss of an episode, ``sum_{t=1..T} L(x_t)`` (the reset state is excluded).

        Args:
            states: `(T + 1) x S` states of one episode.
        """
        x = torch.as_tensor(np.array(states, dtype=np.float64))  # a copy: logs may be read-only
        if x.ndim != 2 or x.shape[1] != self.state_space.dim:
            raise ConfigError(
                f"episode states have shape {tuple(x.shape)}; expected (T+1, {self.state_space.dim})"
            )
        return float(self.point(x[1:]).sum())

    # ---------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (target, weights, width; the state space is stored by the caller)."""
        width = list(self.width) if isinstance(self.width, tuple) else self.width
        out = {"target": self.target.tolist(), "weights": self.weights.tolist(), "width": width}
        if self.feature_weights is not None:
            out["feature_weights"] = self.feature_weights.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], state_space: StateSpace) -> SaturatingLoss:
        """Inverse of :meth:`to_dict`."""
        return cls(state_space, data["target"], data["weights"], data["width"],
                   feature_weights=data.get("feature_weights"))

    def __repr__(self) -> str:
        return (
            f"SaturatingLoss(target={self.target.tolist()}, weights={self.weights.tolist()}, "
            f"width={self.width})"
        )
