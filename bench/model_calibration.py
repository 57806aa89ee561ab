"""How well the dynamics model's predicted spread covers what the robot did, for the policies a run ran.

Run: ``python bench/model_calibration.py RESULTS [RESULTS ...] [--setup REAL-RAND/RAND] [--tasks 3 4]
[--prior K N]``.

For every learning episode ``k >= 1`` of a results directory's runs of one setup, this takes the GP that
iteration's search used (``units/<unit>/gp/iter_KKK.json``: its data and hyperparameters, so nothing is
refitted), the policy that ran (the record's parameters), and predicts the episode again from the search's
start distribution under several ways of propagating the model's noise:

- ``as searched``: the search's own process noise (the study's ``process_noise``, its held-out deficit
  with ``held_out_process_noise``, its ``disturbance_std``), without ``recalibrate``'s factors: it
  reproduces the unit's ``predictions/`` for a study without ``recalibrate`` (the largest relative
  difference of the predicted sd is printed);
- ``process noise: all``: the GP's noise variance added to every state entry's difference at every step
  (``LearnerConfig.process_noise=True``), i.e. the unexplained variation treated as process noise;
- ``... + measured``: as the previous, and the angles compared as *measured*: the GP noise variance added to
  the predicted marginal variance (the robot's readings are noisy; the prediction is of the latent state);
- ``... + held-out deficit``: the GP noise plus the variance earlier models failed to predict on the policy
  episodes they had not seen (``LearnerConfig.held_out_process_noise``), from the second iteration on;
- ``... incl. bootstrap``: that deficit also counting the random bootstrap episodes, each left out of the
  first model in closed form (``GPDynamicsModel.held_out_residuals``), so it exists from the first iteration;
- ``... prior K x noise over N steps`` (``--prior K N``, repeatable): the held-out deficit starting at K times
  the GP's noise variance, weighted as N held-out steps;
- ``recalibrated: mean z^2``: the held-out deficit's prediction with each angle's variance times the mean
  z^2 of the earlier policy episodes against their own such predictions (``LearnerConfig.recalibrate``
  does this inside the search); ``recalibrated: 90 % of max |z|``: the factor that would have put 90 % of
  those episodes' largest |z| within 3; ``median |z| / 0.674`` and ``mean z^2 of the lower 90 % of
  steps``: robust estimates of the same factor.

For each it prints the fraction of episodes whose largest ``|z|`` per angle (roll, pitch, yaw; steps
``t >= 1``) is at most 3 (issue 18's goal: 90 %), and the factor by which the predicted sd would have to
grow for 90 %. A second table gives the GP's one-step calibration on the same episodes: ``|z|`` of every
observed state difference against the GP's point prediction at the observed state and command (noise
included): for a calibrated GP about 99.7 % lie within 3. A third table gives the first table's fraction per
band of learning iterations (1, 2, 3-4, 5 on).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402

from dynamics_models import GPDynamicsModel  # noqa: E402
from transfer.pilco._propagate import rollout  # noqa: E402
from transfer.plots import target_episodes  # noqa: E402
from transfer.study import ResultsStore  # noqa: E402
from transfer.study._config import Setup  # noqa: E402
from transfer.study._units import Unit  # noqa: E402
from transfer.study._worker import build_source_robot, load_learner  # noqa: E402

ANGLES = ("roll", "pitch", "yaw")


def prior_name(scale: float, steps: int) -> str:
    """The variant name of a held-out deficit with a prior (see :func:`variants`)."""
    return f"process noise: all + held-out deficit, prior {scale:g} x noise over {steps} steps"


def variants(
    sn2: torch.Tensor, searched: torch.Tensor | None, deficit: torch.Tensor | None,
    with_bootstrap: torch.Tensor | None, resid: list[np.ndarray] | None = None,
    priors: list[tuple[float, int]] = (),
) -> dict[str, tuple]:
    """name -> (process noise `S` or None, extra variance of the measured state `S` or None).

    ``priors``: ``(K, N)`` pairs, each a variant whose held-out deficit starts at ``K`` times the GP's noise
    variance, weighted as ``N`` held-out steps, and moves to the measured one as policy episodes come in:
    ``(N K sn2 + sum of (r^2 - var)) / (N + steps)``, clipped at 0 (``resid``: the earlier policy episodes'
    one-step ``r^2 - var``, `steps x S` each).
    """
    out = {
        "as searched": (searched, None),
        "process noise: all": (sn2, None),
        "process noise: all + measured": (sn2, sn2),
    }
    if deficit is not None:
        out["process noise: all + held-out deficit"] = (sn2 + deficit, None)
    if with_bootstrap is not None:
        out["process noise: all + held-out deficit incl. bootstrap"] = (sn2 + with_bootstrap, None)
    held = np.concatenate(resid) if resid else np.zeros((0, sn2.shape[0]))
    for scale, steps in priors:
        total = steps * scale * sn2.numpy() + held.sum(0)
        deficit_k = torch.as_tensor(np.maximum(total / (steps + len(held)), 0.0))
        out[prior_name(scale, steps)] = (sn2 + deficit_k, None)
    return out


def _trimmed_mean(z2: np.ndarray) -> np.ndarray:
    """Per column, the mean of the lower 90 % of ``z2``'s entries."""
    low = np.sort(z2, axis=0)
    return low[: max(1, int(round(0.9 * len(low))))].mean(0)


RECAL_FACTORS = {
    "mean z^2": lambda zz, worst: (zz**2).mean(0),
    "90 % of max |z|": lambda zz, worst: (np.quantile(worst, 0.9, axis=0) / 3.0) ** 2,
    "median |z| / 0.674": lambda zz, worst: (np.median(np.abs(zz), 0) / 0.6745) ** 2,
    "mean z^2 of the lower 90 % of steps": lambda zz, worst: _trimmed_mean(zz**2),
}
"""Ways to estimate a variance factor `S` from the earlier episodes' z (`steps x S`, all steps) and their
largest |z| (`episodes x S`)."""


def recal_factors(z_hist: list[np.ndarray], dim: int) -> dict[str, np.ndarray]:
    """``"recalibrated: <name>"`` -> variance factors `S` (>= 1; 1 before any episode) of each of
    :data:`RECAL_FACTORS`, from earlier episodes' z-scores under the adopted prediction."""
    if not z_hist:
        return {f"recalibrated: {name}": np.ones(dim) for name in RECAL_FACTORS}
    zz = np.concatenate(z_hist)
    worst = np.stack([np.abs(z).max(0) for z in z_hist])  # episodes x S
    return {f"recalibrated: {name}": np.maximum(1.0, f(zz, worst)) for name, f in RECAL_FACTORS.items()}


def bootstrap_residuals(folder: Path, experience: list) -> list[np.ndarray]:
    """Per bootstrap episode, the one-step ``r^2 - predicted var`` of the first model with that episode
    left out in closed form (``GPDynamicsModel.held_out_residuals``): held-out data before any policy ran."""
    path = folder / "gp" / "iter_001.json"
    if not path.exists():
        return []
    first = GPDynamicsModel.from_dict(json.loads(path.read_text()))
    if first.sparse:
        return []
    sizes, total = [], 0
    for ep in experience:
        if total >= first.num_data:
            break
        sizes.append(ep.length)
        total += ep.length
    residual, var = first.held_out_residuals(sizes)
    out, start = [], 0
    for ep, k in zip(experience, sizes, strict=False):
        if ep.metadata.get("kind") == "bootstrap":
            out.append((residual[start:start + k] ** 2 - var[start:start + k]).numpy())
        start += k
    return out


def prediction_mismatch(folder: Path, k: int, names: list[str], mean: np.ndarray, var: np.ndarray) -> float:
    """The largest relative difference between the predicted sd ``sqrt(var)`` `(T + 1) x S` and the one the
    search saved for iteration ``k`` (``predictions/iter_KKK.parquet``), over steps ``t >= 1`` and the entries
    it predicted with spread; nan when the unit kept no predictions."""
    path = folder / "predictions" / f"iter_{k:03d}.parquet"
    if not path.exists():
        return float("nan")
    saved = pd.read_parquet(path)
    saved = saved[saved["step"] >= 1]
    sd = np.sqrt(np.maximum(var, 0.0))
    mine = sd[saved["step"].to_numpy(), [names.index(e) for e in saved["entry"]]]
    keep = saved["sd"].to_numpy() > 1e-4
    if not keep.any():
        return float("nan")
    return float(np.max(np.abs(mine[keep] - saved["sd"].to_numpy()[keep]) / saved["sd"].to_numpy()[keep]))


def run_episodes(
    results: Path, setup: str, tasks: list[int] | None, priors: list[tuple[float, int]] = ()
) -> tuple[pd.DataFrame, pd.DataFrame]:
    store = ResultsStore(results)
    study = store.study()
    robot = build_source_robot(study)
    chosen = Setup.model_validate(setup)
    rows, steps = [], []
    mismatch: list[float] = []  # per episode: "as searched" against the unit's predictions/ (nan: none)
    recal = False
    for task in study.tasks:
        if tasks and task not in tasks:
            continue
        for seed in study.seeds:
            unit = Unit("target", task, seed, chosen).id
            folder = store.unit_dir(unit)
            if not (folder / "learner.ckpt").exists():
                continue
            try:
                episodes = target_episodes(results, task, setup, seed)
            except FileNotFoundError:
                continue
            learner = load_learner(folder / "learner.ckpt", robot)
            names = list(robot.state_space.names)
            cfg = learner.config
            recal = bool(cfg.recalibrate)
            resid: list[np.ndarray] = []  # one-step (r^2 - predicted var) of earlier policy episodes
            z_hist: list[np.ndarray] = []  # the adopted variant's z of earlier policy episodes, steps x S
            boot = bootstrap_residuals(folder, learner.experience)
            for rec in learner.records:
                k = int(rec.iteration)
                gp_path = folder / "gp" / f"iter_{k:03d}.json"
                if k < 1 or k not in episodes or not gp_path.exists():
                    continue

                model = GPDynamicsModel.from_dict(json.loads(gp_path.read_text()))
                learner.model = model
                policy = learner.policy
                policy.set_params(np.asarray(rec.policy_params))
                sn2 = model.noise_variances().detach()
                pn = cfg.process_noise
                if isinstance(pn, bool):
                    searched = sn2 if pn else None
                else:
                    keep = torch.zeros_like(sn2)
                    keep[[names.index(n) for n in pn]] = 1.0
                    searched = sn2 * keep
                m0, s0 = learner._search_start()
                actual = episodes[k].states
                deficit = with_boot = None
                if resid:
                    deficit = torch.as_tensor(np.maximum(np.concatenate(resid).mean(0), 0.0))
                # the search's own process noise (transfer.pilco.PILCOLearner._noises): the GP's noise as
                # configured, the held-out deficit of the earlier policy episodes, the disturbances
                if cfg.held_out_process_noise and deficit is not None:
                    searched = deficit if searched is None else searched + deficit
                if cfg.disturbance_std:
                    extra = torch.zeros_like(sn2)
                    for entry, std in cfg.disturbance_std.items():
                        extra[names.index(entry)] = std**2
                    searched = extra if searched is None else searched + extra
                if boot:
                    with_boot = torch.as_tensor(np.maximum(np.concatenate(boot + resid).mean(0), 0.0))
                adopted = "process noise: all" + (" + held-out deficit" if deficit is not None else "")
                for name, (process, measured) in variants(sn2, searched, deficit, with_boot, resid,
                                                          priors).items():
                    with torch.no_grad():
                        r = rollout(
                            policy,
                            model,
                            learner.loss,
                            m0,
                            s0,
                            cfg.horizon,
                            0.5 * sn2 if cfg.noisy_policy_input else None,
                            process,
                        )
                    mean = torch.stack(list(r.means)).numpy()
                    var = torch.diagonal(torch.stack(list(r.covs)), dim1=-2, dim2=-1).numpy().copy()
                    if measured is not None:
                        var = var + measured.numpy()
                    n = min(len(mean), len(actual))
                    if name == "as searched":
                        mismatch.append(prediction_mismatch(folder, k, names, mean, var))
                    z_all = (actual[1:n] - mean[1:n]) / np.sqrt(np.maximum(var[1:n], 1e-24))
                    scored = [(name, z_all)]
                    if name == adopted:  # recalibrated: the adopted variance x the earlier episodes' factors
                        for rname, factors in recal_factors(z_hist, len(names)).items():
                            scored.append((rname, z_all / np.sqrt(factors)))
                        z_hist.append(z_all)
                    for vname, zz in scored:
                        for angle in ANGLES:
                            worst = float(np.abs(zz[:, names.index(angle)]).max())
                            rows.append({"task": task, "seed": seed, "iteration": k, "variant": vname,
                                         "angle": angle, "max_abs_z": worst})
                # one-step: the GP at the observed states and commands
                x, u = actual[:-1], episodes[k].commands
                mu, var1 = model.predict(
                    torch.as_tensor(x.copy()), torch.as_tensor(u.copy()), include_noise=True
                )
                r1 = actual[1:] - x - mu.numpy()
                dz = r1 / np.sqrt(np.maximum(var1.numpy(), 1e-24))  # exact entries: r1 = var1 = 0
                resid.append(r1**2 - var1.numpy())
                for angle in ANGLES:
                    i = names.index(angle)
                    steps.append(
                        {
                            "task": task,
                            "angle": angle,
                            "within3": float(np.mean(np.abs(dz[:, i]) <= 3)),
                            "n": len(dz),
                        }
                    )
            print(f"  {unit}: {len(learner.records)} iterations", flush=True)
    robot.close()
    known = [v for v in mismatch if np.isfinite(v)]
    if known:
        note = " (recalibrate: the factors are not in it)" if recal else ""
        print(f"  'as searched' against the units' predictions/: largest relative sd difference "
              f"{max(known):.2e} over {len(known)} episodes{note}")
    return pd.DataFrame(rows), pd.DataFrame(steps)


def needed_factor(z: pd.Series, goal: float = 0.9) -> float:
    """The factor on the predicted sd that puts ``goal`` of the largest |z| within 3."""
    return float(max(1.0, np.quantile(z.to_numpy(), goal) / 3.0))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path, nargs="+")
    parser.add_argument("--setup", default="REAL-RAND/RAND")
    parser.add_argument("--tasks", type=int, nargs="*", default=None)
    parser.add_argument("--prior", type=float, nargs=2, action="append", default=[], metavar=("K", "N"),
                        help="also a held-out deficit with a prior: K x the GP noise, weighted as N steps")
    args = parser.parse_args()
    priors = [(float(k), int(n)) for k, n in args.prior]
    torch.set_num_threads(1)
    print(f"machine: {cpu_model()}, 1 thread")
    frames = [run_episodes(r, args.setup, args.tasks, priors) for r in args.results]
    rows = pd.concat([f[0] for f in frames], ignore_index=True)
    steps = pd.concat([f[1] for f in frames], ignore_index=True)
    if rows.empty:
        raise SystemExit(
            f"no learning episode of setup {args.setup} with its GP and episode log under "
            f"{', '.join(map(str, args.results))}: this needs the units' episodes/ and gp/ folders "
            "(committed results keep only records)"
        )
    n_ep = rows.groupby(["task", "seed", "iteration"]).ngroups
    print(
        f"\n{n_ep} learning episodes: fraction with the largest |z| <= 3 (goal 0.90), and the sd factor that "
        "would give 0.90"
    )
    table = (
        rows.groupby(["variant", "angle"])["max_abs_z"]
        .agg(within3=lambda s: float((s <= 3).mean()), median="median", factor=needed_factor)
        .unstack("angle")
    )
    with pd.option_context("display.width", 200, "display.precision", 2, "display.max_columns", 20):
        print(table.to_string())
        print("\nper task (process noise: all + held-out deficit):")
        sub = rows[rows["variant"] == "process noise: all + held-out deficit"]
        print(sub.groupby(["task", "angle"])["max_abs_z"].apply(lambda s: float((s <= 3).mean())).unstack())
        print("\nper learning iteration, fraction with the largest |z| <= 3 (roll / pitch / yaw):")
        bands = pd.cut(rows["iteration"], [0, 1, 2, 4, 10**6], labels=["1", "2", "3-4", "5+"])
        per = rows.assign(band=bands).groupby(["variant", "band", "angle"], observed=True)["max_abs_z"]
        within = per.apply(lambda s: float((s <= 3).mean())).unstack("angle")[list(ANGLES)]
        print(within.apply(lambda r: " / ".join(f"{v:.2f}" for v in r), axis=1).unstack("band").to_string())
        print("\none-step calibration of the GP (fraction of steps with |z| <= 3; 0.997 if calibrated):")
        w = steps.assign(k=steps["within3"] * steps["n"])
        g = w.groupby(["task", "angle"])[["k", "n"]].sum()
        print((g["k"] / g["n"]).unstack())


if __name__ == "__main__":
    main()
