"""Benchmark one step of PILCO moment-matching propagation (forward + backward) on the CPU.

Run: ``python bench/bench_propagation.py [--threads N] [--repeats R] [--sizes 100 300 600]
[--configs issue swimmer] [--baseline path/to/other/moment_match.py] [--no-torch-path]``.

Setups (``--configs``): ``issue``: ``E = 10`` outputs (state dims), ``F = 8`` commands, ``D = 18`` raw GP
inputs; ``swimmer``: the swimmer's own sizes, ``E = 9`` outputs and ``D = 20`` GP inputs (6 non-angle state
dims, among them the two flipper encoders, + 6 sin/cos features + 8 commands). A random Gaussian input
with a full covariance, and a GP whose
hyperparameters are fixed (as during policy search). One "step" is :class:`dynamics_models.GPMomentMatcher`
evaluated at ``(mean, cov)`` followed by ``backward()`` of a scalar of all outputs to ``mean`` and ``cov``
(the cost inside L-BFGS policy optimisation). Exact GP at ``n`` points, and FITC with ``m`` pseudo-inputs.
The ``m x m`` pair contractions run in the fused C kernel (``dynamics_models/_fused.py``) when it builds;
the "torch path" column times the same step with the kernel switched off (the pure torch implementation,
the fallback without a C compiler), in the same process. ``--baseline`` times another implementation (a
file defining ``GPMomentMatcher``, e.g. an older ``moment_match.py``) on the same problems in the same
process, for before/after ratios under equal load.

Useful FLOPs (forward), counted per step for ``c`` centres (``n`` exact, ``m`` sparse) and
``p = E (E + 1) / 2`` output pairs; a multiply-add is 2 flops, ``exp``/``expm1`` 1 flop:

- mean and cross-covariance, per output: ``2 c D²`` (solve ``B^-1`` for ``c`` right-hand sides) + ``8 c D``;
- output covariance, per pair: ``2 c² (D + 2)`` (one augmented matmul forming the ``c x c`` exponent) +
  ``3 c²`` (``expm1`` and the ``c x c`` matrix-vector product) + ``4 c D²`` + ``6 c D`` (quadratic forms);
- model-uncertainty term, per output: ``3 c²`` (trace term) + ``c²`` per triangular factor (1 exact, 2 FITC).

Forward + backward is counted as 3 x forward (backward of matmul-dominated code costs two forward
passes). GFLOP/s = useful flops / measured seconds, compared with a float64 ``1024 x 1024`` matmul
measured in the same run. When ``torchrl`` is importable, the same step through TorchRL's
``GPWorldModel.uncertain_forward`` (given identical hyperparameters, ``beta`` and ``inv(K)``; its
"observation" is the first ``E`` inputs, its "action" the other ``D - E``) is timed and checked against
ours; its ``E x E x n x n x D`` intermediates limit it to sizes under ``--torchrl-mem-gb`` (default: half
the available memory). Times are medians (``min`` in brackets when the machine is shared: the minimum is
the better estimate of the uncontended cost).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import statistics
import sys
import time

import torch
from _machine import cpu_model

from dynamics_models import GPMomentMatcher, _fused

DT = torch.float64
CONFIGS = {  # name: (E outputs, D inputs)
    "issue": (10, 18),  # E = 10 state dims, F = 8 commands
    "swimmer": (9, 20),  # 6 non-angle state dims + 6 sin/cos + 8 commands in, 9 state differences out
}




def available_gb() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable"):
                    return int(line.split()[1]) / 1e6
    except OSError:
        pass
    return 4.0


def useful_flops(c: int, sparse: bool, E: int = 10, D: int = 18) -> float:
    """Forward useful flops of one propagation step with ``c`` centres (see module docstring)."""
    p = E * (E + 1) / 2
    mean = E * (2 * c * D**2 + 8 * c * D)
    pairs = p * (2 * c * c * (D + 2) + 3 * c * c + 4 * c * D**2 + 6 * c * D)
    var = E * (3 * c * c + (2 if sparse else 1) * c * c)
    return mean + pairs + var


def matmul_gflops(size: int = 1024, repeats: int = 5) -> float:
    a = torch.randn(size, size, dtype=DT)
    b = torch.randn(size, size, dtype=DT)
    a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * size**3 / min(times) / 1e9


def make_problem(n: int, seed: int = 0, E: int = 10, D: int = 18):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, D, generator=g, dtype=DT)
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=DT) / D**0.5)
    Y = Y + 0.05 * torch.randn(n, E, generator=g, dtype=DT)
    ell = 1.5 + torch.rand(E, D, generator=g, dtype=DT) * 2.0
    sf2 = 0.5 + torch.rand(E, generator=g, dtype=DT)
    sn2 = 0.01 * torch.ones(E, dtype=DT)
    mean = 0.1 * torch.randn(D, generator=g, dtype=DT)
    A = torch.randn(D, D, generator=g, dtype=DT)
    cov = 0.05 * A @ A.T / D + 0.01 * torch.eye(D, dtype=DT)
    return X, Y, ell, sf2, sn2, mean, cov


def time_step(fn, repeats: int) -> tuple[float, float]:
    """Median and minimum seconds of ``fn()`` over ``repeats`` runs after one warm-up."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def ours_step(mm, mean: torch.Tensor, cov: torch.Tensor):
    def run():
        m = mean.clone().requires_grad_(True)
        c = cov.clone().requires_grad_(True)
        M, S, C = mm(m, c)
        (M.sum() + S.sum() + C.sum()).backward()
        return M, S, C

    return run


def torchrl_setup(X, ell, sf2, sn2, mm: GPMomentMatcher, E: int, D: int):
    from torchrl.modules import GPWorldModel

    model = GPWorldModel(obs_dim=E, action_dim=D - E).to(DT)
    model.X_tilde_train = X.clone()
    model.ell = ell.clone()
    model.alpha_sq = sf2[:, None].clone()
    model.sigma_sq_eps = sn2.clone()
    model._cached_inv_K_noisy = mm._unc[0].iK.detach().clone()
    model._cached_beta = mm._beta.detach().clone()
    return model


def torchrl_step(model, mean: torch.Tensor, cov: torch.Tensor, E: int):
    from tensordict import TensorDict

    def run():
        mx = mean[:E].clone().requires_grad_(True)
        mu = mean[E:].clone().requires_grad_(True)
        Sx = cov[:E, :E].clone().requires_grad_(True)
        Su = cov[E:, E:].clone().requires_grad_(True)
        # cov(x, u) = Sx @ C_xu  ->  C_xu = inv(Sx) cov(x, u)
        Cxu = torch.linalg.solve(cov[:E, :E], cov[:E, E:]).requires_grad_(True)
        td = TensorDict(
            {
                ("observation", "mean"): mx,
                ("observation", "var"): Sx,
                ("action", "mean"): mu,
                ("action", "var"): Su,
                ("action", "cross_covariance"): Cxu,
            },
            batch_size=[],
        )
        out = model.uncertain_forward(td)
        m_t, s_t = out[("next", "observation", "mean")], out[("next", "observation", "var")]
        (m_t.sum() + s_t.sum()).backward()
        return m_t.detach(), s_t.detach()

    return run


def load_baseline(path: str):
    spec = importlib.util.spec_from_file_location("_baseline_moment_match", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.GPMomentMatcher


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 600])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--inducing", type=int, default=100, help="FITC pseudo-inputs m")
    ap.add_argument(
        "--torchrl-mem-gb", type=float, default=None, help="skip TorchRL above this estimate (default: half "
        "the available memory)"
    )
    ap.add_argument("--torchrl-repeats", type=int, default=2, help="timed TorchRL runs (each can take ~10 s)")
    ap.add_argument("--no-torchrl", action="store_true", help="skip the TorchRL comparison")
    ap.add_argument("--baseline", default=None, help="file with another GPMomentMatcher to time alongside")
    ap.add_argument("--no-torch-path", action="store_true", help="skip timing the pure torch contraction")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    mem_gb = args.torchrl_mem_gb if args.torchrl_mem_gb is not None else 0.5 * available_gb()

    print(
        f"machine: {cpu_model()} | {platform.machine()} | torch {torch.__version__} | "
        f"threads {torch.get_num_threads()} | python {platform.python_version()}"
    )
    try:
        print(
            f"load average (1 min): {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs "
            "(a shared machine skews timings)"
        )
    except OSError:
        pass
    ref = matmul_gflops()
    print(f"reference: float64 1024x1024 matmul {ref:.1f} GFLOP/s")
    have_torchrl = False
    if not args.no_torchrl:
        try:
            import torchrl

            have_torchrl = True
            print(f"torchrl {torchrl.__version__} found: timing GPWorldModel.uncertain_forward too "
                  f"(up to an estimated {mem_gb:.1f} GB)")
        except ImportError as exc:
            print(f"torchrl not importable ({exc}); skipping the TorchRL comparison")
    Base = load_baseline(args.baseline) if args.baseline else None
    kern = _fused.built_kernel()  # the kernel itself, whichever path is this machine's default
    print(f"fused Q-contraction kernel: {kern.path if kern else 'unavailable (torch path only)'}"
          + (f" ({kern.vector_width}-double vectors)" if kern else ""))
    if kern is not None:
        choice = _fused.choose(kern)
        print(f"default path here ({choice['threads']} thread(s), measured once and recorded): "
              f"{'fused kernel' if choice['use_fused'] else 'torch'} (fused {choice['fused_ms']} ms, torch "
              f"{choice['torch_ms']} ms per step at {choice['sizes']})")

    def kernel_fn():
        return kern

    _fused.kernel = kernel_fn  # the "ms/step" column: through the kernel
    torch_path = kern is not None and not args.no_torch_path
    print("one step = moment matching + backward to (mean, cov); times: median [min] ms\n")
    header = f"{'config':<9}{'model':<12}{'n':>5}{'c':>5}{'ms/step':>17}{'GFLOP/s':>9}{'% matmul':>9}"
    header += f"{'torchrl ms':>12}{'ratio':>8}"
    if torch_path:
        header += f"{'torch-path ms':>15}{'fused x':>9}"
    if Base is not None:
        header += f"{'base ms':>10}{'speedup':>9}"
    print(header)
    print("-" * len(header))
    for cfg in args.configs:
        E, D = CONFIGS[cfg]
        for n in args.sizes:
            X, Y, ell, sf2, sn2, mean, cov = make_problem(n, E=E, D=D)
            for sparse in (False, True):
                if sparse and args.inducing >= n:
                    continue
                perm = torch.randperm(n, generator=torch.Generator().manual_seed(1))
                Z = X[perm[: args.inducing]] if sparse else None
                mm = GPMomentMatcher(X, Y, ell, sf2, sn2, inducing=Z)
                c = args.inducing if sparse else n
                t, t_min = time_step(ours_step(mm, mean, cov), args.repeats)
                gf = 3 * useful_flops(c, sparse, E, D) / t / 1e9
                tr_ms, ratio = "", ""
                if have_torchrl and not sparse:
                    need_gb = 4 * E * E * n * n * D * 8 / 1e9
                    if need_gb > mem_gb:
                        tr_ms = f"skip({need_gb:.0f}GB)"
                    else:
                        model = torchrl_setup(X, ell, sf2, sn2, mm, E, D)
                        run_tr = torchrl_step(model, mean, cov, E)
                        t_tr, _ = time_step(run_tr, args.torchrl_repeats)
                        m_t, s_t = run_tr()
                        M, Sd, C = mm(mean, cov)
                        ours_t = cov[:E, :E] + Sd + C[:E] + C[:E].T + torch.diag(sn2)
                        ours_t = ours_t + 1e-8 * torch.eye(E, dtype=DT)
                        err_m = float((m_t - (mean[:E] + M)).abs().max())
                        err_s = float((s_t - ours_t).abs().max() / ours_t.abs().max())
                        tr_ms, ratio = f"{t_tr * 1e3:.0f}", f"{t_tr / t:.0f}x"
                        print(
                            f"  ({cfg} n = {n}: torchrl vs ours max |mean diff| {err_m:.1e}, "
                            f"max |cov diff| / max |cov| {err_s:.1e})"
                        )
                        del model, run_tr
                name = f"FITC m={args.inducing}" if sparse else "exact"
                ms = f"{t * 1e3:.1f} [{t_min * 1e3:.1f}]"
                row = f"{cfg:<9}{name:<12}{n:>5}{c:>5}{ms:>17}{gf:>9.2f}{100 * gf / ref:>9.1f}"
                row += f"{tr_ms:>12}{ratio:>8}"
                if torch_path:
                    _fused.kernel = lambda: None  # the pure torch contraction, same process and load
                    try:
                        tp, _ = time_step(ours_step(mm, mean, cov), args.repeats)
                    finally:
                        _fused.kernel = kernel_fn
                    row += f"{tp * 1e3:>15.1f}{tp / t:>8.2f}x"
                if Base is not None:
                    base = Base(X, Y, ell, sf2, sn2, inducing=Z)
                    tb, _ = time_step(ours_step(base, mean, cov), args.repeats)
                    t2, _ = time_step(ours_step(mm, mean, cov), args.repeats)  # again, same load
                    row += f"{tb * 1e3:>10.1f}{tb / min(t, t2):>8.2f}x"
                print(row, flush=True)
    print(
        "\nratio = TorchRL time / ours (> 1: ours faster). GFLOP/s counts useful flops (fwd + bwd = 3 x fwd)."
    )


if __name__ == "__main__":
    main()
