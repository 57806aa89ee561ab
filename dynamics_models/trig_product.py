"""A prior mean made of products of a Gaussian entry with the sine or cosine of another.

Each term is ``c * z_a * trig(z_b)`` with ``trig`` one of ``sin``, ``cos``, and each output sums its terms:
``h_j(z) = sum_{k in j} c_k z_{a_k} trig_k(z_{b_k})``. A rigid body's Euler-angle rates are such sums of its
body rates: at zero pitch ``d pitch / dt = q cos(roll) - r sin(roll)`` and ``d yaw / dt = q sin(roll) +
r cos(roll)``, so a heading change upside down is the same body yaw rate with the opposite sign.

For ``z ~ N(mean, cov)`` the moments below are exact. With ``trig(x) = Re(w e^{i x})`` (``w = 1`` for cos,
``-i`` for sin) they follow from the complex tilt of a Gaussian, ``E[g(z) e^{i s.z}] = E[e^{i s.z}]
E_{N(mean + i cov s, cov)}[g]`` with ``E[e^{i s.z}] = exp(i s.mean - s'cov s / 2)``:

- ``E[z_a e^{i z_b}] = E[e^{i z_b}] (mean_a + i cov_ab)``;
- ``E[z_p z_q e^{i theta}] = E[e^{i theta}] ((mean_p + i (cov s)_p)(mean_q + i (cov s)_q) + cov_pq)`` for
  ``theta = s.z``, and ``Re(x) Re(y) = (Re(x y) + Re(x conj(y))) / 2`` turns each product of two terms
  into two such expectations;
- ``Cov[z, h] = cov E[grad h]`` (Stein's lemma), so ``inv(cov) Cov[z, h]`` is ``G = E[grad h]`` without
  inverting ``cov``.

The covariance of ``h`` with another function of ``z`` (a GP's prediction) is taken through ``h``'s
expected linearisation, ``Cov[h, f] ~ G' Cov[z, f]``, as pilcoV0.9's ``propagate.m`` chains its sin/cos
features (exact when ``h`` is linear).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from sim.errors import ConfigError

__all__ = ["TrigProductMean", "parse_term"]

DT = torch.float64
_KINDS = {"cos": 1.0 + 0.0j, "sin": -1.0j}  # trig(x) = Re(w e^{i x})


def parse_term(term: Sequence[Any], what: str = "product_mean", first: str = "output") -> tuple[
        int, int, int, str, float]:
    """``(first, a, b, kind, c)`` of one term as ``(int, int, int, str, float)``, or a
    :class:`~sim.errors.ConfigError` saying what a term is (ranges are the caller's to check)."""
    try:
        j, a, b, kind, c = term
        return int(j), int(a), int(b), str(kind), float(c)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{what} term {term!r}: each is ({first}, factor index, angle index, 'sin' or 'cos', coefficient)"
        ) from None


class TrigProductMean:
    """Sums of ``c * z_a * trig(z_b)`` terms over a `D`-vector ``z``, their values and Gaussian moments.

    Args:
        terms: ``(output, a, b, kind, c)`` each: ``output`` in ``0..n_outputs-1``, ``a`` and ``b`` entries
            of ``z`` in ``0..D-1`` (``a == b`` is allowed), ``kind`` ``"sin"`` or ``"cos"``, ``c`` a finite
            coefficient.
        dim: ``D``.
        n_outputs: the number of outputs ``E`` (outputs without terms are 0).
        what: the option's name, in messages.

    Raises:
        ConfigError: a malformed term (it is named, with what is valid).
    """

    def __init__(self, terms: Sequence[Sequence[Any]], dim: int, n_outputs: int, *,
                 what: str = "product_mean") -> None:
        rows = []
        for term in terms:
            j, a, b, kind, c = parse_term(term, what)
            if not (0 <= j < n_outputs and 0 <= a < dim and 0 <= b < dim) or kind not in _KINDS:
                raise ConfigError(
                    f"{what} term {term!r}: the output must be in 0..{n_outputs - 1}, the factor and angle "
                    f"indices in 0..{dim - 1}, the kind 'sin' or 'cos'"
                )
            if not math.isfinite(c):
                raise ConfigError(f"{what} term {term!r}: the coefficient must be finite")
            rows.append((j, a, b, str(kind), c))
        if not rows:
            raise ConfigError(f"{what}: no terms")
        self.terms = rows
        self.dim, self.n_outputs = int(dim), int(n_outputs)
        self._a = torch.tensor([r[1] for r in rows], dtype=torch.long)
        self._b = torch.tensor([r[2] for r in rows], dtype=torch.long)
        self._w = torch.tensor([_KINDS[r[3]] for r in rows], dtype=torch.complex128)
        self._c = torch.tensor([r[4] for r in rows], dtype=DT)
        self._is_cos = torch.tensor([r[3] == "cos" for r in rows])
        # the moments work on the few entries the terms use: the U x U block of the covariance
        used = sorted({r[1] for r in rows} | {r[2] for r in rows})
        self._used = torch.tensor(used, dtype=torch.long)
        K, U = len(rows), len(used)
        self._la = torch.tensor([used.index(r[1]) for r in rows], dtype=torch.long)
        self._lb = torch.tensor([used.index(r[2]) for r in rows], dtype=torch.long)
        self._onehot_a = torch.zeros(U, K, dtype=DT)
        self._onehot_a[self._la, torch.arange(K)] = 1.0
        self._onehot_b = torch.zeros(U, K, dtype=DT)
        self._onehot_b[self._lb, torch.arange(K)] = 1.0
        self._embed = torch.zeros(dim, U, dtype=DT)  # used entries -> all D
        self._embed[self._used, torch.arange(U)] = 1.0
        self._pairs = (self._la[:, None].expand(K, K), self._la[None, :].expand(K, K),
                       self._lb[:, None].expand(K, K), self._lb[None, :].expand(K, K))
        self._cc = self._c[:, None] * self._c[None, :]
        P = torch.zeros(len(rows), n_outputs, dtype=DT)  # term -> output
        P[torch.arange(len(rows)), torch.tensor([r[0] for r in rows])] = 1.0
        self._P = P

    def __call__(self, z: Tensor) -> Tensor:
        """Values ``h(z)``: `... x E` for `... x D` points."""
        za, zb = z[..., self._a], z[..., self._b]
        trig = torch.where(self._is_cos.to(z.device), torch.cos(zb), torch.sin(zb))
        return (self._c * za * trig) @ self._P

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of ``h(z)`` for ``z ~ N(mean, cov)``.

        Args:
            mean: `... x D`; cov: `... x D x D` (symmetric PSD).

        Returns:
            ``M`` `... x E` mean; ``S`` `... x E x E` covariance; ``G`` `... x D x E` expected gradient
            ``E[grad h]``, so that ``Cov[z, h] = cov G`` (Stein's lemma).
        """
        w, c = self._w, self._c
        a, b = self._la, self._lb  # term indices into the entries the terms use
        used = self._used.to(mean.device)
        mu = mean[..., used].to(torch.complex128)  # ... x U
        cs = cov[..., used[:, None], used[None, :]]  # ... x U x U
        var_b = torch.diagonal(cs, dim1=-2, dim2=-1)[..., b]  # ... x K
        e1 = torch.exp(1j * mu[..., b] - 0.5 * var_b)  # E[e^{i z_b}]
        ez = e1 * (mu[..., a] + 1j * cs[..., a, b])  # E[z_a e^{i z_b}]
        mean_t = c * (w * ez).real  # ... x K: each term's mean
        # E[grad]: d/dz_a = c trig(z_b); d/dz_b = c z_a Re(i w e^{i z_b}); on the used entries, U x K
        G = self._onehot_a * (c * (w * e1).real)[..., None, :] + self._onehot_b * (
            c * (1j * w * ez).real)[..., None, :]
        # second moments of term pairs: E[z_ak z_al e^{i (z_bk +- z_bl)}], K x K
        ak, al, bk, bl = self._pairs
        c_pp = cs[..., ak, al]
        c_kk, c_ll, c_kl = cs[..., bk, bk], cs[..., bl, bl], cs[..., bk, bl]
        x_kk, x_kl, x_lk, x_ll = cs[..., ak, bk], cs[..., ak, bl], cs[..., al, bk], cs[..., al, bl]
        second = 0.0
        for sign, wl in ((1.0, w[None, :]), (-1.0, w.conj()[None, :])):
            et = torch.exp(1j * (mu[..., bk] + sign * mu[..., bl]) - 0.5 * (c_kk + c_ll + 2.0 * sign * c_kl))
            mk = mu[..., ak] + 1j * (x_kk + sign * x_kl)  # the tilted means of z_ak and z_al
            ml = mu[..., al] + 1j * (x_lk + sign * x_ll)
            second = second + 0.5 * (w[:, None] * wl * et * (mk * ml + c_pp)).real
        cov_t = self._cc * second - mean_t[..., :, None] * mean_t[..., None, :]
        P = self._P.to(mean.device)
        M = mean_t @ P
        S = P.T @ cov_t @ P
        return M, 0.5 * (S + S.transpose(-1, -2)), self._embed.to(mean.device) @ (G @ P)
