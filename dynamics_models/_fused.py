"""The fused Q-contraction kernel (``_qcontract.c``): build, load, and call it from torch.

The exact moment-matching step spends most of its time on the ``P`` output pairs' ``m x m`` exponent
matrices (see :class:`dynamics_models.moment_match._QContract`). Through torch ops each matrix makes
several passes through memory (a matmul, ``expm1``, two matrix-vector products; in the backward pass a
recomputed matmul, ``exp`` and two more matmuls); the C kernel forms a few rows at a time in registers and
the L1 cache and does all of it in one pass, with a vectorised ``expm1``. Same values to round-off. The
library also forms the contraction's operands (``left``/``right``, `P x m x (D + 2)` per step, from the
`E x m x D` scaled centres and each pair's `D x D` matrix) and their gradients in one pass each, which through
torch ops takes some fifteen passes and as many autograd nodes. For operands that move only with the
input distribution (fixed centres), the forward pass can also return the pieces of the gradient that do
not depend on the incoming gradient (:meth:`Kernel.forward` with ``gradient_parts``, then
:meth:`Kernel.pair_gradient_parts`), so that no backward pass over the `m x m` matrices is needed.

The kernel is compiled on first use with the system C compiler (``$CC``, else ``cc``/``gcc``/``clang``,
flags ``-O3 -march=native``) into a per-user cache (``$SWIMGAIT_CACHE`` or ``~/.cache/swimgait``), keyed by
the source, the compiler and the CPU; later processes load the cached library. Without a compiler, or with
``SWIMGAIT_FUSED=0`` in the environment, :func:`kernel` returns ``None`` and moment matching uses the torch
implementation (same results; the reason is logged once).

The vector width and the register tiles follow the host (8 doubles and 8-row tiles with AVX-512's 32
registers, 4 doubles and 4-row tiles with AVX2's 16, 2 with SSE2 / NEON): written for AVX-512 alone, the
kernel spilled its tiles on an AVX2 AMD EPYC and ran at 0.4-0.7x torch there; sized for AVX2 it is 2.5-3.6x
faster than torch on that CPU (``docs/speed.md``).

**The default is never the slower path.** So the first use on a machine
times one exact moment-matching step with its gradient (the swimmer's sizes, ``n`` = 200, at the process's
torch thread count) both ways and keeps the faster, recording the figures next to the library
(``<library>.choice.json``, one entry per thread count); later processes read the decision, and
processes that start together wait for the one that measures (a lock), so a machine takes one decision.
``SWIMGAIT_FUSED=1`` forces the kernel, ``0`` the torch path. Pairs are shared among OpenMP threads:
loaded into a torch process the library binds to torch's own ``libgomp.so.1``, so it uses torch's thread
pool and ``torch.set_num_threads`` (a second pool would compete with torch's spinning workers).
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
import platform
from pathlib import Path

import torch
from torch import Tensor

from sim._cbuild import build_library, compiler_version, load_library
from sim._cbuild import cache_dir as cache_dir
from sim._cbuild import compiler as _compiler

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("_qcontract.c")
_FLAGS = ["-O3", "-march=native", "-std=gnu11", "-fPIC", "-shared", "-fno-math-errno"]
_OPENMP = "-fopenmp"  # dropped (one thread) when the compiler cannot link OpenMP
_LIBS = ["-lm"]
MAX_K = 32
"""Largest augmented input width ``K = D + 2`` the backward kernel handles (larger: the torch path)."""
MAX_ANGLES = 64
"""Most angles the sin/cos moments kernel handles (more: the torch path)."""
MAX_COMMANDS = 32
"""Most entries the squash moments kernel handles (more: the torch path)."""

_D = ctypes.c_void_p
_I = ctypes.c_int64


def _cpu_id() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = next((ln for ln in text.splitlines() if ln.startswith(("flags", "Features"))), "")
        model = next((ln for ln in text.splitlines() if ln.startswith("model name")), "")
        return model + flags
    except OSError:
        return platform.processor()


VECTOR_WIDTHS = (2, 4, 8)
"""Vector widths (doubles) the kernel compiles for: by default the host's (8 with AVX-512, 4 with AVX2, 2
otherwise); any of them builds and runs on any host (a wider one in several registers)."""


def build(force: bool = False, vector_width: int | None = None) -> Path:
    """Compile the kernel for this machine (or find it in the cache); returns the shared library's path.

    Args:
        force: compile even when the cached library exists.
        vector_width: doubles per vector (one of :data:`VECTOR_WIDTHS`); None: the host's (the default
            and fastest; another width is for tests of the code every host runs).

    Raises:
        RuntimeError: no C compiler, or the compilation failed (with the compiler's message).
        ValueError: a vector width not in :data:`VECTOR_WIDTHS`.
    """
    if vector_width is not None and vector_width not in VECTOR_WIDTHS:
        raise ValueError(f"vector_width must be one of {VECTOR_WIDTHS} (doubles), got {vector_width!r}")
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found ($CC, cc, gcc or clang): the fused kernel cannot be built")
    flags = list(_FLAGS) + ([] if vector_width is None else [f"-DQC_VW={vector_width}"])
    key = (_SOURCE.read_bytes() + " ".join([*flags, _OPENMP, *_LIBS]).encode()
           + compiler_version(cc).encode() + _cpu_id().encode())

    def single_threaded(message: str) -> None:
        log.warning("compiling %s with OpenMP failed, building it single-threaded:\n%s", _SOURCE.name,
                    message)

    return build_library(
        cc, _SOURCE, "qcontract", key,
        [[*flags, _OPENMP, str(_SOURCE), *_LIBS], [*flags, str(_SOURCE), *_LIBS]],
        force=force, on_retry=single_threaded,
    )


class Kernel:
    """The loaded library: :meth:`forward` and :meth:`backward` over all pairs, on several threads."""

    def __init__(self, path: Path) -> None:
        lib = ctypes.CDLL(str(path))
        sig = [_I, _I, _I, _I, _I, _D, _D, _D, _D, _D, _I, ctypes.c_double, _D, _D, _D]
        lib.qc_forward.argtypes, lib.qc_forward.restype = [*sig, _D, _D], ctypes.c_int
        lib.qc_backward.argtypes, lib.qc_backward.restype = sig, ctypes.c_int
        lib.qc_vec_fn.argtypes, lib.qc_vec_fn.restype = [_I, _D, _D, _I], None
        lib.po_forward.argtypes, lib.po_forward.restype = [_I] * 5 + [_D] * 8, None
        lib.po_backward.argtypes, lib.po_backward.restype = [_I] * 5 + [_D] * 11, None
        lib.pc_parts.argtypes, lib.pc_parts.restype = [_I] * 5 + [_D] * 12, None
        lib.tm_forward.argtypes, lib.tm_forward.restype = [_I] * 3 + [_D] * 7, None
        lib.tm_backward.argtypes, lib.tm_backward.restype = [_I] * 3 + [_D] * 9, None
        lib.sq_forward.argtypes, lib.sq_forward.restype = [_I] * 2 + [_D] * 7, None
        lib.sq_backward.argtypes, lib.sq_backward.restype = [_I] * 2 + [_D] * 8, None
        lib.sip_forward.argtypes, lib.sip_forward.restype = [_I] * 2 + [_D] * 3, ctypes.c_int
        lib.mb_forward.argtypes, lib.mb_forward.restype = [_I] * 5 + [_D] * 16, ctypes.c_int
        lib.mb_backward.argtypes, lib.mb_backward.restype = [_I] * 5 + [_D] * 18, None
        self._lib, self.path = lib, path

    def set_threads(self, n: int) -> None:
        """Threads of the kernel's parallel regions: ``n > 0`` fixes them, 0 follows
        ``torch.get_num_threads()`` (the default)."""
        ctypes.c_int.in_dll(self._lib, "qc_threads").value = max(0, int(n))

    @property
    def vector_width(self) -> int:
        """Doubles per vector the library was compiled with (8: AVX-512, 4: AVX2, 2: SSE2 / NEON)."""
        return ctypes.c_int.in_dll(self._lib, "qc_vector_width").value

    @property
    def threads(self) -> int:
        """The kernel's own thread setting (0: torch's)."""
        return ctypes.c_int.in_dll(self._lib, "qc_threads").value

    @staticmethod
    def _check(code: int) -> None:
        if code != 0:
            why = {-1: "out of memory", -2: f"input width above {MAX_K}"}.get(code, "unknown")
            raise MemoryError(f"fused Q-contraction kernel failed (code {code}: {why})")

    def forward(self, left: Tensor, right: Tensor, wl: Tensor, wr: Tensor, Wc: Tensor | None, nd: int,
                cap: float, *, gradient_parts: bool = False) -> tuple[Tensor, ...]:
        """``val`` `N x P`, ``hr`` and ``hl`` `N x P x m` for contiguous `N x P x m x K` ``left``/``right``,
        `N x P x m` ``wl``/``wr`` and ``Wc`` `Nw x nd x m x m` (``Nw`` 1 or ``N``) or None.

        With ``gradient_parts`` also ``yl`` `N x P x m x K` (``yl_i = sum_j A_ij wr_j right_j``) and ``ca``
        `N x P x m` (``ca_j = sum_i wl_i A_ij``), ``A`` the derivative of the weighted ``expm1(X)`` (see the
        source), from the same pass."""
        N, P, m, K = left.shape
        val = left.new_empty(N, P)
        hr, hl = left.new_empty(N, P, m), left.new_empty(N, P, m)
        yl = left.new_empty(N, P, m, K) if gradient_parts else None
        ca = left.new_empty(N, P, m) if gradient_parts else None
        wc_ptr, wc_stride = _wc_args(Wc, nd, m)
        args = (P, nd, m, K, left.data_ptr(), right.data_ptr(), wl.data_ptr(), wr.data_ptr(), wc_ptr,
                wc_stride, cap, val.data_ptr(), hr.data_ptr(), hl.data_ptr(),
                None if yl is None else yl.data_ptr(), None if ca is None else ca.data_ptr())
        self._check(self._lib.qc_forward(N * P, *args))
        return (val, hr, hl, yl, ca) if gradient_parts else (val, hr, hl)

    def backward(self, left: Tensor, right: Tensor, wl: Tensor, wr: Tensor, Wc: Tensor | None, nd: int,
                 cap: float, g: Tensor) -> tuple[Tensor, Tensor]:
        """Gradients with respect to ``left`` and ``right`` (`N x P x m x K`) for incoming ``g`` `N x P`."""
        N, P, m, K = left.shape
        dleft, dright = torch.empty_like(left), torch.empty_like(right)
        g = g.contiguous()
        wc_ptr, wc_stride = _wc_args(Wc, nd, m)
        args = (P, nd, m, K, left.data_ptr(), right.data_ptr(), wl.data_ptr(), wr.data_ptr(), wc_ptr,
                wc_stride, cap, g.data_ptr(), dleft.data_ptr(), dright.data_ptr())
        self._check(self._lib.qc_backward(N * P, *args))
        return dleft, dright

    def pair_operands(self, u: Tensor, T: Tensor, g: Tensor, cst: Tensor, ia: Tensor, ib: Tensor
                      ) -> tuple[Tensor, Tensor]:
        """``left``, ``right`` `N x P x m x (D + 2)` of the pair exponents (see ``po_forward`` in the source)
        for contiguous ``u`` `N x E x m x D`, ``T`` `N x P x D x D`, ``g`` `N x E x m`, ``cst`` `N x P` and
        int64 pair indices ``ia``, ``ib`` `P`."""
        N, E, m, D = u.shape
        P = ia.shape[0]
        left, right = u.new_empty(N, P, m, D + 2), u.new_empty(N, P, m, D + 2)
        self._lib.po_forward(N, E, P, m, D, u.data_ptr(), T.data_ptr(), g.data_ptr(), cst.data_ptr(),
                             ia.data_ptr(), ib.data_ptr(), left.data_ptr(), right.data_ptr())
        return left, right

    def pair_operands_backward(self, u: Tensor, T: Tensor, ia: Tensor, ib: Tensor, left: Tensor,
                               dleft: Tensor, dright: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Gradients ``(du, dT, dg, dcst)`` of :meth:`pair_operands` for incoming ``dleft``, ``dright``."""
        N, E, m, D = u.shape
        P = ia.shape[0]
        du, dT = torch.empty_like(u), torch.empty_like(T)
        dg, dcst = u.new_empty(N, E, m), u.new_empty(N, P)
        dleft, dright = dleft.contiguous(), dright.contiguous()
        self._lib.po_backward(N, E, P, m, D, u.data_ptr(), T.data_ptr(), ia.data_ptr(), ib.data_ptr(),
                              left.data_ptr(), dleft.data_ptr(), dright.data_ptr(), du.data_ptr(),
                              dT.data_ptr(), dg.data_ptr(), dcst.data_ptr())
        return du, dT, dg, dcst

    def pair_gradient_parts(self, u: Tensor, ia: Tensor, ib: Tensor, wl: Tensor, wr: Tensor, yl: Tensor,
                            ca: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``(r, c, NT, uar, ubc)`` of the pairs' gradient (see ``pc_parts`` in the source) from
        :meth:`forward`'s ``yl`` `N x P x m x (D + 2)` and ``ca`` `N x P x m`, for contiguous ``u``
        `N x E x m x D` and ``wl``, ``wr`` `N x P x m`: ``r``, ``c`` `N x P x m`, ``NT`` `N x P x D x D`,
        ``uar``, ``ubc`` `N x P x D`."""
        N, E, m, D = u.shape
        P = ia.shape[0]
        r, c = u.new_empty(N, P, m), u.new_empty(N, P, m)
        NT, uar, ubc = u.new_empty(N, P, D, D), u.new_empty(N, P, D), u.new_empty(N, P, D)
        self._lib.pc_parts(N, E, P, m, D, u.data_ptr(), ia.data_ptr(), ib.data_ptr(), wl.data_ptr(),
                           wr.data_ptr(), yl.data_ptr(), ca.data_ptr(), r.data_ptr(), c.data_ptr(),
                           NT.data_ptr(), uar.data_ptr(), ubc.data_ptr())
        return r, c, NT, uar, ubc

    def trig_moments(self, mean: Tensor, cov: Tensor, it: Tensor, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``M`` `N x 2A`, ``S`` `N x 2A x 2A` and the angle rows of ``V`` `N x 2A` of the sin/cos features
        (``tm_forward`` in the source) for contiguous ``mean`` `N x D`, ``cov`` `N x D x D`, int64 angle
        indices ``it`` `A` (at most :data:`MAX_ANGLES`) and amplitudes ``e`` `A`."""
        N, D = mean.shape
        A = it.shape[0]
        M, S, Vb = mean.new_empty(N, 2 * A), mean.new_empty(N, 2 * A, 2 * A), mean.new_empty(N, 2 * A)
        self._lib.tm_forward(N, D, A, mean.data_ptr(), cov.data_ptr(), it.data_ptr(), e.data_ptr(),
                             M.data_ptr(), S.data_ptr(), Vb.data_ptr())
        return M, S, Vb

    def trig_moments_backward(self, mean: Tensor, cov: Tensor, it: Tensor, e: Tensor, gM: Tensor | None,
                              gS: Tensor | None, gVb: Tensor | None) -> tuple[Tensor, Tensor]:
        """Gradients `N x D` and `N x D x D` of :meth:`trig_moments` for incoming ``gM``, ``gS``, ``gVb``
        (contiguous, or None for zero)."""
        N, D = mean.shape
        gmean, gcov = torch.empty_like(mean), torch.empty_like(cov)
        ptr = [None if g is None else g.data_ptr() for g in (gM, gS, gVb)]
        self._lib.tm_backward(N, D, it.shape[0], mean.data_ptr(), cov.data_ptr(), it.data_ptr(), e.data_ptr(),
                              *ptr, gmean.data_ptr(), gcov.data_ptr())
        return gmean, gcov

    def mean_block(self, mean: Tensor, cov: Tensor, centres: Tensor, ell: Tensor, sf2: Tensor, beta: Tensor
                   ) -> tuple[Tensor, ...]:
        """The mean block of exact moment matching (``mb_forward`` in the source) for contiguous ``mean``
        `N x D`, ``cov`` `N x D x D`, ``centres`` `N x Ec x m x D` (``Ec`` 1 or ``E``), ``ell`` `N x E x D`,
        ``sf2`` `N x E` and ``beta`` `N x E x m` (``D`` at most 64): ``q``, ``w``, ``g`` `N x E x m`, ``M``,
        ``ld`` `N x E`, ``V`` `N x E x D`, ``u`` `N x E x m x D`, then ``B`` `N x E x D x D`, ``t`` and ``r``
        `N x E x m x D` for :meth:`mean_block_backward`.

        Raises:
            torch.linalg.LinAlgError: an ``I + A`` is not positive definite (names the entry).
        """
        N, Ec, m, D = centres.shape
        E = ell.shape[1]
        q, w, g = (mean.new_empty(N, E, m) for _ in range(3))
        M, ld = mean.new_empty(N, E), mean.new_empty(N, E)
        V = mean.new_empty(N, E, D)
        u, t, r = (mean.new_empty(N, E, m, D) for _ in range(3))
        B = mean.new_empty(N, E, D, D)
        code = self._lib.mb_forward(N, E, Ec, m, D, *(x.data_ptr() for x in (
            mean, cov, centres, ell, sf2, beta, q, w, M, V, g, ld, u, B, t, r)))
        if code != 0:
            raise torch.linalg.LinAlgError(
                f"moment matching: I + diag(1/ell) cov diag(1/ell) (input {(code - 1) // E}, output "
                f"{(code - 1) % E}) is not positive definite")
        return q, w, g, M, ld, V, u, B, t, r

    def mean_block_backward(self, mean: Tensor, centres: Tensor, ell: Tensor, beta: Tensor, q: Tensor,
                            w: Tensor, B: Tensor, t: Tensor, r: Tensor, gq: Tensor | None, gw: Tensor | None,
                            gg: Tensor | None, gM: Tensor | None, gld: Tensor | None, gV: Tensor | None
                            ) -> tuple[Tensor, Tensor]:
        """Gradients `N x D` and `N x D x D` (symmetric) of :meth:`mean_block` with respect to ``mean`` and
        ``cov`` for the incoming gradients of ``q``, ``w``, ``g``, ``M``, ``ld`` and ``V`` (contiguous, or
        None for zero)."""
        N, Ec, m, D = centres.shape
        E = ell.shape[1]
        gmean, gcov = mean.new_empty(N, D), mean.new_empty(N, D, D)
        work = mean.new_empty(N, E, D * D + D)
        ptr = [None if x is None else x.data_ptr() for x in (gq, gw, gg, gM, gld, gV)]
        saved = (mean, centres, ell, beta, q, w, B, t, r)
        self._lib.mb_backward(N, E, Ec, m, D, *(x.data_ptr() for x in saved), *ptr, gmean.data_ptr(),
                              gcov.data_ptr(), work.data_ptr())
        return gmean, gcov

    def inverse_i_plus(self, A: Tensor) -> tuple[Tensor, Tensor]:
        """``B = (I + A)^-1`` `N x D x D` and ``log det(I + A)`` `N` for contiguous symmetric PSD ``A``
        `N x D x D` (``D`` at most 64; ``sip_forward`` in the source).

        Raises:
            torch.linalg.LinAlgError: ``I + A`` is not positive definite (names the batch entry).
        """
        N, D = A.shape[0], A.shape[-1]
        B, ld = torch.empty_like(A), A.new_empty(N)
        code = self._lib.sip_forward(N, D, A.data_ptr(), B.data_ptr(), ld.data_ptr())
        if code != 0:
            raise torch.linalg.LinAlgError(
                f"inverse_i_plus: I + A (batch entry {code - 1} of {N}) is not positive definite")
        return B, ld

    def squash_moments(self, mean: Tensor, cov: Tensor, centre: Tensor, half: Tensor
                       ) -> tuple[Tensor, Tensor, Tensor]:
        """``M`` `N x F`, ``S`` `N x F x F` and the gain ``V`` `N x F x F` of the squash
        ``centre + half (9 sin x + sin 3x) / 8`` (``sq_forward`` in the source) for contiguous ``mean``
        `N x F`, ``cov`` `N x F x F`, ``centre`` and ``half`` `F` (at most :data:`MAX_COMMANDS`)."""
        N, F = mean.shape
        M, S, V = mean.new_empty(N, F), mean.new_empty(N, F, F), mean.new_empty(N, F, F)
        self._lib.sq_forward(N, F, mean.data_ptr(), cov.data_ptr(), centre.data_ptr(), half.data_ptr(),
                             M.data_ptr(), S.data_ptr(), V.data_ptr())
        return M, S, V

    def squash_moments_backward(self, mean: Tensor, cov: Tensor, half: Tensor, gM: Tensor | None,
                                gS: Tensor | None, gV: Tensor | None) -> tuple[Tensor, Tensor]:
        """Gradients `N x F` and `N x F x F` of :meth:`squash_moments` for incoming ``gM``, ``gS``, ``gV``
        (contiguous, or None for zero)."""
        N, F = mean.shape
        gmean, gcov = torch.empty_like(mean), torch.empty_like(cov)
        ptr = [None if g is None else g.data_ptr() for g in (gM, gS, gV)]
        self._lib.sq_backward(N, F, mean.data_ptr(), cov.data_ptr(), half.data_ptr(), *ptr, gmean.data_ptr(),
                              gcov.data_ptr())
        return gmean, gcov

    def elementwise(self, x: Tensor, which: str) -> Tensor:
        """The kernel's own ``expm1`` or ``exp`` (arguments clamped to [-700, 700]), for testing."""
        x = x.detach().to(torch.float64).contiguous()
        y = torch.empty_like(x)
        self._lib.qc_vec_fn(x.numel(), x.data_ptr(), y.data_ptr(), {"expm1": 0, "exp": 1}[which])
        return y


def _wc_args(Wc: Tensor | None, nd: int, m: int) -> tuple[int | None, int]:
    if Wc is None or nd == 0:
        return None, 0
    return Wc.data_ptr(), (0 if Wc.shape[0] == 1 else nd * m * m)


_MEASURING: list[Kernel | None] = []
"""While :func:`choose` times the two paths, the path :func:`kernel` hands out."""


def kernel() -> Kernel | None:
    """The fused kernel when it is the faster path here (built, and the choice measured, on first use);
    None when disabled (``SWIMGAIT_FUSED=0``), not buildable, or slower than torch on this machine."""
    if _MEASURING:
        return _MEASURING[-1]
    return _chosen_kernel()


@functools.cache
def built_kernel() -> Kernel | None:
    """The kernel itself, built and loaded (a damaged cached library is rebuilt), whichever path is faster
    here; None when it cannot be built (the reason is logged). Tests of the kernel use this."""
    try:
        return load_library(build, Kernel)
    except (RuntimeError, OSError) as exc:
        log.warning("fused Q-contraction kernel unavailable, using the torch implementation: %s", exc)
        return None


@functools.cache
def _chosen_kernel() -> Kernel | None:
    setting = os.environ.get("SWIMGAIT_FUSED", "").strip().lower()
    if setting in ("0", "false", "no", "off"):
        log.info("fused Q-contraction kernel disabled by SWIMGAIT_FUSED")
        return None
    k = built_kernel()
    if k is None:
        return None
    if setting in ("1", "true", "yes", "on"):
        return k
    choice = choose(k)
    if not choice["use_fused"]:
        log.warning(
            "the torch path is faster than the fused kernel on this CPU (%.1f ms against %.1f ms per step, "
            "%d thread(s)); using it (SWIMGAIT_FUSED=1 forces the kernel)",
            choice["torch_ms"], choice["fused_ms"], choice["threads"],
        )
        return None
    return k


def _clear_caches() -> None:
    built_kernel.cache_clear()
    _chosen_kernel.cache_clear()


kernel.cache_clear = _clear_caches  # type: ignore[attr-defined]


def choose(k: Kernel, *, remeasure: bool = False) -> dict:
    """Which path is faster here, at this process's torch thread count: the recorded decision, or (first
    time, or ``remeasure``) a measurement, recorded next to the library.

    Returns:
        ``{"use_fused", "fused_ms", "torch_ms", "threads", "cpu", "vector_width", "sizes"}``.
    """
    import fcntl
    import json

    threads = torch.get_num_threads()
    record = k.path.with_suffix(".choice.json")

    def recorded() -> dict:
        try:
            return json.loads(record.read_text()) if record.exists() else {}
        except ValueError:
            return {}

    known = recorded()
    if str(threads) in known and not remeasure:
        return known[str(threads)]
    # One process measures; the others wait and read its decision. Without the lock, study workers that
    # start together each timed the paths, and where the two are close they could choose differently (the
    # paths agree to round-off, not bit for bit, so one study's records would depend on a timing race).
    with open(record.with_suffix(".choice.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        known = recorded()
        if str(threads) in known and not remeasure:
            return known[str(threads)]
        fused_ms, torch_ms = (1e3 * t for t in _time_paths(k))
        entry = {"use_fused": fused_ms <= torch_ms, "fused_ms": round(fused_ms, 3),
                 "torch_ms": round(torch_ms, 3), "threads": threads, "cpu": _cpu_name(),
                 "vector_width": k.vector_width,
                 "sizes": "exact GP, n = 200, E = 9 outputs, D = 20 inputs"}
        known[str(threads)] = entry
        tmp = record.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(known, indent=1))
        os.replace(tmp, record)
    log.info("fused kernel %.1f ms, torch path %.1f ms per step here: using %s", fused_ms, torch_ms,
             "the kernel" if entry["use_fused"] else "torch")
    return entry


def _time_paths(
    k: Kernel, n: int = 200, E: int = 9, D: int = 20, repeats: int = 7
) -> tuple[float, float]:
    """Fastest of ``repeats`` timings of one exact moment-matching step with its gradient, through ``k`` and
    through torch (the minimum: the best estimate of the uncontended cost on a shared machine). Measured
    with gradients on whatever the caller's mode: the first moment-matching call of a process may come
    under ``torch.no_grad()`` (a prediction without a search)."""
    import time

    from dynamics_models.moment_match import GPMomentMatcher

    g = torch.Generator().manual_seed(0)
    dt = torch.float64
    X = torch.randn(n, D, generator=g, dtype=dt)
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=dt) / D**0.5)
    ell = 1.5 + 2.0 * torch.rand(E, D, generator=g, dtype=dt)
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=dt)
    mm = GPMomentMatcher(X, Y, ell, sf2, 0.01 * torch.ones(E, dtype=dt))
    A = torch.randn(D, D, generator=g, dtype=dt)
    mean = 0.1 * torch.randn(D, generator=g, dtype=dt)
    cov = 0.05 * A @ A.T / D + 0.01 * torch.eye(D, dtype=dt)

    def step() -> None:
        m, c = mean.clone().requires_grad_(True), cov.clone().requires_grad_(True)
        M, S, C = mm(m, c)
        (M.sum() + S.sum() + C.sum()).backward()

    out = []
    for path in (k, None):
        _MEASURING.append(path)
        try:
            with torch.enable_grad():
                step()  # warm-up
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    step()
                    times.append(time.perf_counter() - t0)
        finally:
            _MEASURING.pop()
        out.append(min(times))
    return out[0], out[1]


def _cpu_name() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    model = next((ln for ln in lines if ln.startswith("model name")), "")
    return model.split(":", 1)[1].strip() if ":" in model else platform.processor()
