"""Policies: RBF networks (paper eq. 2-3) and linear maps, squashed into the robot's command bounds.

A policy sees the state through :class:`TrigFeatures` (angles as sin/cos), computes an unbounded
*pre-command* ``p(x~)`` (`F`) and squashes it into ``[low, high]`` (:func:`squash`). Under a Gaussian
state, :meth:`BasePolicy.moments` returns the command's mean, covariance and ``Cov[x, u]``:

    x --(exact trig moments, gain G)--> x~ --(moment matching, gain V_p)--> p --(exact gSat, gain V_s)--> u

with ``Cov[x, u] = cov @ G @ V_p @ V_s`` (each gain is ``E[d output / d input]^T``, exact for a Gaussian
input by Stein's lemma; chaining them is the usual joint-Gaussian approximation of PILCO).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dynamics_models import shared_rbf_moments
from sim.errors import ConfigError
from sim.interface import CommandSpace, StateSpace
from transfer.pilco._features import TrigFeatures
from transfer.pilco._squash import squash, squash_moments_gain

DTYPE = torch.float64


def _space_to_dict(state_space: StateSpace, command_space: CommandSpace) -> dict[str, Any]:
    return {
        "state_space": {
            "names": list(state_space.names),
            "units": list(state_space.units),
            "angle_indices": list(state_space.angle_indices),
        },
        "command_space": {
            "names": list(command_space.names),
            "low": command_space.low.tolist(),
            "high": command_space.high.tolist(),
        },
    }


def _space_from_dict(data: dict[str, Any]) -> tuple[StateSpace, CommandSpace]:
    s, c = data["state_space"], data["command_space"]
    state_space = StateSpace(tuple(s["names"]), tuple(s["units"]), tuple(s["angle_indices"]))
    command_space = CommandSpace(tuple(c["names"]), np.asarray(c["low"]), np.asarray(c["high"]))
    return state_space, command_space


def policy_inputs(state_space: StateSpace, inputs: Sequence[str] | None) -> tuple[str, ...]:
    """The state entries a policy sees, validated, in the state's order (None: all of them).

    Raises:
        ConfigError: unknown or repeated names, or none at all.
    """
    names = tuple(state_space.names)
    if inputs is None:
        return names
    if isinstance(inputs, str):
        inputs = (inputs,)
    given = [str(n) for n in inputs]
    unknown = [n for n in given if n not in names]
    if unknown or not given or len(set(given)) != len(given):
        raise ConfigError(
            f"policy inputs {given}: must be distinct names of state entries ({', '.join(names)}), at least "
            f"one; unknown: {unknown}"
        )
    return tuple(n for n in names if n in given)


def _input_dims(state_space: StateSpace, inputs: tuple[str, ...]) -> list[int]:
    return [state_space.names.index(n) for n in inputs]


class BasePolicy(nn.Module):
    """A squashed state-feedback policy ``u = squash(p(features(x)))``; also a ``sim.interface.Policy``.

    Subclasses implement :meth:`pre_command` and :meth:`pre_moments`.

    Args:
        state_space: the robot's state layout (angles become sin/cos features).
        command_space: the robot's command layout and bounds.
        inputs: names of the state entries the policy sees (pilcoV0.9's ``poli``), in the state's order;
            None: all. The others do not enter its features, so the command cannot depend on them.
    """

    kind = "base"

    def __init__(
        self, state_space: StateSpace, command_space: CommandSpace, *, inputs: Sequence[str] | None = None
    ) -> None:
        super().__init__()
        self.state_space = state_space
        self.command_space = command_space
        self.inputs = policy_inputs(state_space, inputs)
        self.features = TrigFeatures(state_space.dim, state_space.angle_indices, _input_dims(state_space,
                                                                                         self.inputs))
        self.register_buffer("low", torch.as_tensor(command_space.low, dtype=DTYPE))
        self.register_buffer("high", torch.as_tensor(command_space.high, dtype=DTYPE))

    @property
    def feature_dim(self) -> int:
        """``D~``: number of policy inputs (non-angle state entries plus two per angle)."""
        return self.features.dim

    @property
    def command_dim(self) -> int:
        """``F``: number of command entries."""
        return self.command_space.dim

    # --- to implement ----------------------------------------------------------------------------------
    def pre_command(self, feats: Tensor) -> Tensor:
        """Pre-commands at exact features: `... x D~` → `... x F`."""
        raise NotImplementedError

    def pre_moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pre-command moments under Gaussian features.

        Args:
            mean: `... x D~` feature mean.
            cov: `... x D~ x D~` feature covariance.

        Returns:
            ``(M, S, V)``: mean `... x F`, covariance `... x F x F` and gain `... x D~ x F` with
            ``Cov[x~, p] = cov @ V``.
        """
        raise NotImplementedError

    # --- shared --------------------------------------------------------------------------------------
    def command(self, states: Tensor) -> Tensor:
        """Commands at exact states: `... x S` → `... x F` (command units, within bounds)."""
        return squash(self.pre_command(self.features.point(states)), self.low, self.high)

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Command moments under a Gaussian state.

        Args:
            mean: `... x S` state mean.
            cov: `... x S x S` state covariance.

        Returns:
            ``(M_u, S_u, C_xu)``: command mean `... x F`, covariance `... x F x F` and plain
            ``Cov[x, u]`` `... x S x F`.
        """
        fm, fs, G = self.features.moments(mean, cov)
        pm, ps, pv = self.pre_moments(fm, fs)
        um, us, sv = squash_moments_gain(pm, ps, self.low, self.high)
        return um, us, cov @ (G @ (pv @ sv))

    def __call__(self, state: Any, t: int = 0) -> np.ndarray:  # type: ignore[override]
        """Run the policy on one state (the ``sim.interface.Policy`` protocol).

        Args:
            state: `S` numpy state.
            t: control period index (unused: the policy is stationary).

        Returns:
            `F` float64 numpy command within the robot's bounds.
        """
        x = torch.as_tensor(np.asarray(state, dtype=np.float64))
        if x.shape != (self.state_space.dim,):
            raise ConfigError(
                f"policy got a state of shape {tuple(x.shape)}; expected ({self.state_space.dim},)"
            )
        with torch.no_grad():
            u = self.command(x).numpy()
        return np.clip(u, self.command_space.low, self.command_space.high)

    def get_params(self) -> np.ndarray:
        """All trainable parameters as one flat float64 vector (order of :meth:`parameters`)."""
        return torch.cat([p.detach().reshape(-1) for p in self.parameters()]).numpy().copy()

    def set_params(self, flat: Any) -> None:
        """Load a flat vector from :meth:`get_params`; raises on a wrong length or non-finite values."""
        v = torch.as_tensor(np.asarray(flat, dtype=np.float64).reshape(-1))
        n = sum(p.numel() for p in self.parameters())
        if v.numel() != n:
            raise ConfigError(f"{type(self).__name__} has {n} parameters; got a vector of {v.numel()}")
        if not torch.all(torch.isfinite(v)):
            raise ConfigError(f"{type(self).__name__}.set_params: parameters must be finite")
        i = 0
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(v[i : i + p.numel()].view_as(p))
                i += p.numel()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description: kind, spaces, sizes and parameters (round-trips exactly)."""
        out = {"kind": self.kind, **_space_to_dict(self.state_space, self.command_space), **self._sizes(),
               "params": self.get_params().tolist()}
        if self.inputs != tuple(self.state_space.names):  # older saves have no key: every state entry
            out["inputs"] = list(self.inputs)
        return out

    def _sizes(self) -> dict[str, Any]:
        return {}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BasePolicy:
        """Rebuild a policy saved by :meth:`to_dict` (dispatches on ``kind`` when called on the base)."""
        kinds = {"rbf": RBFPolicy, "rbf_linear": RBFLinearPolicy, "linear": LinearPolicy}
        if data.get("kind") not in kinds:
            raise ConfigError(f"unknown policy kind {data.get('kind')!r}; valid: {', '.join(kinds)}")
        target = kinds[data["kind"]]
        state_space, command_space = _space_from_dict(data)
        policy = target._empty(state_space, command_space, data)
        policy.set_params(data["params"])
        return policy

    @classmethod
    def _empty(cls, state_space: StateSpace, command_space: CommandSpace, data: dict[str, Any]) -> BasePolicy:
        raise NotImplementedError


def _rbf_moments(
    centres: Tensor, beta: Tensor, lengthscales: Tensor, mean: Tensor, cov: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Mean-only moment matching of the RBF network (``dynamics_models.shared_rbf_moments``: the outputs share
    the basis functions, so the pair matrix is formed once).

    Returns mean `... x F`, covariance `... x F x F` (with pilco ``gp2``'s ``1e-6`` diagonal jitter) and
    the gain ``V`` `... x D~ x F` with ``Cov[x~, p] = cov @ V`` (computed without inverting ``cov``).
    """
    return shared_rbf_moments(centres, beta, lengthscales, mean, cov)


class RBFPolicy(BasePolicy):
    """RBF network policy (paper eq. 2-3): ``p(x~) = sum_i t_i exp(-1/2 (x~ - c_i)^T Lambda^-1 (x~ - c_i))``.

    Centres ``c_i`` live in feature space (angles as sin/cos), targets ``t_i`` are pre-commands (squash
    units: ``±pi/2`` reaches the bounds), ``Lambda = diag(lengthscales^2)`` is shared by all outputs.
    The trainable parameters are ``centres`` (`n x D~`), ``targets`` (`n x F`) and ``log_lengthscales``
    (`D~`).

    Args:
        state_space: the robot's state layout.
        command_space: the robot's command layout and bounds.
        centres: `n x D~` initial centres in feature space.
        targets: `n x F` initial targets (pre-commands).
        lengthscales: `D~` initial widths in feature units (default 1 for non-angle features, 0.7 for
            sin/cos, as pilcoV0.9).
        inputs: the state entries it sees (:class:`BasePolicy`); ``D~`` counts only their features.
    """

    kind = "rbf"

    def __init__(
        self,
        state_space: StateSpace,
        command_space: CommandSpace,
        centres: Any,
        targets: Any,
        lengthscales: Any | None = None,
        *,
        inputs: Sequence[str] | None = None,
    ) -> None:
        super().__init__(state_space, command_space, inputs=inputs)
        c = torch.as_tensor(np.asarray(centres, dtype=np.float64))
        t = torch.as_tensor(np.asarray(targets, dtype=np.float64))
        D, F = self.feature_dim, self.command_dim
        if c.ndim != 2 or c.shape[1] != D or t.shape != (c.shape[0], F):
            raise ConfigError(
                f"RBFPolicy needs centres (n, {D}) and targets (n, {F}) for state inputs {list(self.inputs)} "
                f"(angles as sin/cos) and {F} commands; got {tuple(c.shape)} and {tuple(t.shape)}"
            )
        if lengthscales is None:
            n_lin, n_ang = len(self.features.linear_dims), len(self.features.angle_dims)
            ls = torch.tensor([1.0] * n_lin + [0.7] * 2 * n_ang, dtype=DTYPE)
        else:
            ls = torch.as_tensor(np.asarray(lengthscales, dtype=np.float64)).reshape(-1)
            if ls.shape != (D,) or not torch.all(ls > 0):
                raise ConfigError(f"RBFPolicy lengthscales must be {D} positive numbers; got {ls.tolist()}")
        self.centres = nn.Parameter(c.clone())
        self.targets = nn.Parameter(t.clone())
        self.log_lengthscales = nn.Parameter(torch.log(ls))

    @property
    def n_basis(self) -> int:
        """Number of basis functions ``n``."""
        return self.centres.shape[0]

    @classmethod
    def random(
        cls,
        state_space: StateSpace,
        command_space: CommandSpace,
        n_basis: int,
        *,
        seed: int | np.random.Generator | None = None,
        init_state_mean: Any = None,
        init_state_std: Any = None,
        target_scale: float = 1.0,
        inputs: Sequence[str] | None = None,
        centre_states: Any = None,
    ) -> RBFPolicy:
        """The paper's POLI-RAND: centres drawn around the initial state, random targets.

        Args:
            state_space: the robot's state layout.
            command_space: the robot's command layout and bounds.
            n_basis: number of basis functions.
            seed: int seed or ``numpy.random.Generator`` (None: fresh entropy).
            init_state_mean: `S` initial-state mean (default zeros).
            init_state_std: `S` (or scalar) initial-state standard deviation; centres are the features of
                states drawn from ``N(mean, diag(std^2))`` (default 0.1).
            target_scale: targets are uniform in ``±target_scale`` pre-command units (1 covers about 96 %
                of each command's range).
            inputs: the state entries the policy sees (None: all).
            centre_states: `n_basis x S` states whose features are the centres, instead of draws around
                the initial state (e.g. states the robot visited); None: the draws.
        """
        if n_basis < 1:
            raise ConfigError(f"n_basis must be >= 1, got {n_basis}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        S = state_space.dim
        if centre_states is not None:
            states = np.asarray(centre_states, dtype=np.float64)
            if states.shape != (n_basis, S):
                raise ConfigError(f"centre_states has shape {states.shape}; expected ({n_basis}, {S})")
        else:
            mean = np.zeros(S) if init_state_mean is None else np.asarray(init_state_mean, dtype=np.float64)
            std = np.full(S, 0.1) if init_state_std is None else np.broadcast_to(
                np.asarray(init_state_std, dtype=np.float64), (S,))
            if mean.shape != (S,):
                raise ConfigError(f"init_state_mean has shape {mean.shape}; expected ({S},)")
            states = mean + std * rng.standard_normal((n_basis, S))
        dims = _input_dims(state_space, policy_inputs(state_space, inputs))
        feats = TrigFeatures(S, state_space.angle_indices, dims).point(torch.as_tensor(states))
        targets = rng.uniform(-target_scale, target_scale, size=(n_basis, command_space.dim))
        return cls(state_space, command_space, feats.numpy(), targets, inputs=inputs)

    def pre_command(self, feats: Tensor) -> Tensor:
        """RBF network output at exact features: `... x D~` → `... x F`."""
        d = (feats.unsqueeze(-2) - self.centres) / torch.exp(self.log_lengthscales)  # ... x n x D
        return torch.exp(-0.5 * (d * d).sum(-1)) @ self.targets

    def pre_moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Mean-only moment matching of the RBF network (see :meth:`BasePolicy.pre_moments`)."""
        M, S, V = _rbf_moments(self.centres, self.targets, torch.exp(self.log_lengthscales), mean, cov)
        return M, 0.5 * (S + S.transpose(-1, -2)), V

    def _sizes(self) -> dict[str, Any]:
        return {"n_basis": self.n_basis}

    @classmethod
    def _empty(cls, state_space: StateSpace, command_space: CommandSpace, data: dict[str, Any]) -> RBFPolicy:
        n, inputs = int(data["n_basis"]), data.get("inputs")
        dims = _input_dims(state_space, policy_inputs(state_space, inputs))
        D = TrigFeatures(state_space.dim, state_space.angle_indices, dims).dim
        return cls(state_space, command_space, np.zeros((n, D)), np.zeros((n, command_space.dim)),
                   inputs=inputs)


def _linear_parameters(policy: BasePolicy, weight: Any, bias: Any) -> tuple[nn.Parameter, nn.Parameter]:
    """The gain `F x D~` and offset `F` of a policy's linear part (zeros where None), shape-checked."""
    D, F = policy.feature_dim, policy.command_dim
    w = torch.as_tensor(np.zeros((F, D)) if weight is None else np.asarray(weight, dtype=np.float64))
    b = torch.as_tensor(np.zeros(F) if bias is None else np.asarray(bias, dtype=np.float64))
    if w.shape != (F, D) or b.shape != (F,):
        raise ConfigError(
            f"{type(policy).__name__} needs weight ({F}, {D}) and bias ({F},); got {tuple(w.shape)} and "
            f"{tuple(b.shape)}"
        )
    return nn.Parameter(w.clone()), nn.Parameter(b.clone())


class RBFLinearPolicy(RBFPolicy):
    """RBF network plus a linear map on the same features: ``p(x~) = rbf(x~) + A x~ + b``, squashed.

    The RBF part (:class:`RBFPolicy`) shapes the commands where the state goes; the linear part is a
    feedback that acts everywhere, also where the real robot strays from the predicted path and the
    basis functions have faded. The moments stay exact:
    ``Cov[x~, rbf] = cov @ V`` gives the cross terms, so ``S = S_rbf + A cov A^T + A cov V + (A cov V)^T``
    and the gain is ``V + A^T``.

    Args:
        state_space, command_space, centres, targets, lengthscales: as :class:`RBFPolicy`.
        weight: `F x D~` initial linear gain, pre-command units per feature unit (default zeros).
        bias: `F` initial linear offset, pre-command units (default zeros).
    """

    kind = "rbf_linear"

    def __init__(
        self,
        state_space: StateSpace,
        command_space: CommandSpace,
        centres: Any,
        targets: Any,
        lengthscales: Any | None = None,
        weight: Any = None,
        bias: Any = None,
        *,
        inputs: Sequence[str] | None = None,
    ) -> None:
        super().__init__(state_space, command_space, centres, targets, lengthscales, inputs=inputs)
        self.weight, self.bias = _linear_parameters(self, weight, bias)

    def pre_command(self, feats: Tensor) -> Tensor:
        """``rbf(x~) + A x~ + b``: `... x D~` → `... x F`."""
        return super().pre_command(feats) + feats @ self.weight.T + self.bias

    def pre_moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of the sum (see the class docstring and :meth:`BasePolicy.pre_moments`)."""
        M, S, V = super().pre_moments(mean, cov)
        A = self.weight
        cross = A @ cov @ V  # ... x F x F: Cov[A x~, rbf]
        S = S + A @ cov @ A.T + cross + cross.transpose(-1, -2)
        return M + mean @ A.T + self.bias, 0.5 * (S + S.transpose(-1, -2)), V + A.T


class LinearPolicy(BasePolicy):
    """Linear policy on features, squashed: ``u = squash(A x~ + b)``.

    Args:
        state_space: the robot's state layout.
        command_space: the robot's command layout and bounds.
        weight: `F x D~` initial gain (default zeros).
        bias: `F` initial offset in pre-command units (default zeros: the centre of the bounds).
        inputs: the state entries it sees (:class:`BasePolicy`).
    """

    kind = "linear"

    def __init__(
        self,
        state_space: StateSpace,
        command_space: CommandSpace,
        weight: Any = None,
        bias: Any = None,
        *,
        inputs: Sequence[str] | None = None,
    ) -> None:
        super().__init__(state_space, command_space, inputs=inputs)
        self.weight, self.bias = _linear_parameters(self, weight, bias)

    @classmethod
    def random(
        cls,
        state_space: StateSpace,
        command_space: CommandSpace,
        *,
        seed: int | np.random.Generator | None = None,
        scale: float = 0.1,
        inputs: Sequence[str] | None = None,
    ) -> LinearPolicy:
        """A linear policy with ``N(0, scale^2)`` gains and offsets.

        Args:
            state_space: the robot's state layout.
            command_space: the robot's command layout and bounds.
            seed: int seed or ``numpy.random.Generator``.
            scale: standard deviation of every entry, pre-command units per feature unit.
            inputs: the state entries the policy sees (None: all).
        """
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        dims = _input_dims(state_space, policy_inputs(state_space, inputs))
        D = TrigFeatures(state_space.dim, state_space.angle_indices, dims).dim
        F = command_space.dim
        weight = scale * rng.standard_normal((F, D))
        return cls(state_space, command_space, weight, scale * rng.standard_normal(F), inputs=inputs)

    def pre_command(self, feats: Tensor) -> Tensor:
        """``A x~ + b``: `... x D~` → `... x F`."""
        return feats @ self.weight.T + self.bias

    def pre_moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of the linear map (gain ``A^T``)."""
        M = mean @ self.weight.T + self.bias
        S = self.weight @ cov @ self.weight.T
        V = self.weight.T.expand(*mean.shape[:-1], *self.weight.T.shape)
        return M, 0.5 * (S + S.transpose(-1, -2)), V

    @classmethod
    def _empty(
        cls, state_space: StateSpace, command_space: CommandSpace, data: dict[str, Any]
    ) -> LinearPolicy:
        return cls(state_space, command_space, inputs=data.get("inputs"))
