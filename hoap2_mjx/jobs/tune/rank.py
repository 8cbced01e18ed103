"""Does the surrogate rank schedules like binary survival? (host side, impure: files, RNG.)

S random schedules (uniform in the bounded u-box, the base schedule first) × the first N
training scenarios. For each schedule: the surrogate loss L_s = mean_i φ(Σ_k w_k cost_k,i) at the
training tau and horizon, and the survival rate at tau = 0 over the validation duration (binary,
the criterion every result uses), on the same scenarios. Agreement = Spearman's ρ between −L and
survival over the S schedules (average ranks for ties), with a bootstrap 95 % interval over
schedules. With [perturb] in the config, each scenario's survival is its probability over R
perturbed replicas (the validation split's), so ρ ranks against P. Surrogates compared, from
two sets of rollouts:

  before   the pre-issue-13 surrogate (RolloutSpec.after_fall: the fallen robot keeps being
           simulated and its costs keep integrating; no fall penalty)
  held     costs held at the detected fall, no penalty (weights.fall = 0)
  after    held + the terminal fall penalty w_fall (T − t*)/T, for each weight in `fall_weights`
           (the config's [weights] fall among them)

Survival and the "held"/"after" surrogates of one schedule differ only by host arithmetic, so the
weights are compared on identical rollouts.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.config.tune import TuneConfig, as_config
from hoap2_mjx.sim import metrics, replicas
from hoap2_mjx.jobs.tune.objective import case_losses_fn, engine, make_context, training_set
from hoap2_mjx.jobs.tune.params import INIT_MARGIN, init_params, to_vector
from hoap2_mjx.jobs.tune import specs
from hoap2_mjx.outputs.json_io import write_json

FALL_WEIGHTS = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share the mean rank)."""
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x), float)
    r[order] = np.arange(len(x), dtype=float)
    vals, inv = np.unique(x, return_inverse=True)
    sums = np.bincount(inv, weights=r)
    cnt = np.bincount(inv)
    return (sums / cnt)[inv]


def spearman(a, b) -> float:
    """Spearman's ρ of two 1-D samples (Pearson of average ranks; NaN if either is constant)."""
    ra, rb = _ranks(np.asarray(a, float)), _ranks(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _boot(a, b, rng, n=1000) -> tuple[float, float]:
    idx = rng.integers(0, len(a), size=(n, len(a)))
    vals = np.asarray([spearman(a[i], b[i]) for i in idx])
    vals = vals[np.isfinite(vals)]
    return (float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))) if len(vals) else (np.nan, np.nan)


def _loss(costs: dict, weights: dict, transform: str) -> np.ndarray:
    c = sum(weights[k] * np.asarray(costs[k], np.float64) for k in metrics.LOSS_TERMS)
    per = np.log1p(c) if transform == "log1p" else c
    fin = np.isfinite(per)
    return np.where(fin.any(axis=1), np.sum(np.where(fin, per, 0), axis=1) / np.maximum(fin.sum(axis=1), 1), np.inf)


def rank_agreement(cfg_path: TuneConfig | str | Path, out_dir: str | Path, *, schedules: int = 256,
                   scenarios: int = 8, chunk: int = 64, seed: int = 0, fall_weights=FALL_WEIGHTS,
                   log: Callable = print) -> dict:
    """Spearman ρ(−surrogate, survival) over random schedules, before/after (host side).

    `chunk` schedules per compiled call (each call: chunk × scenarios rollouts). Writes
    rank.json (ρ with bootstrap intervals, per-schedule losses and survival) and rank.png.
    """
    cfg = as_config(cfg_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    eng = engine(cfg.run.joints)
    batch = training_set(cfg)
    batch = batch.take(np.arange(min(scenarios, len(batch))))
    n = len(batch)
    rng = np.random.default_rng(seed)
    d = len(cfg.params.names)
    frac = rng.uniform(INIT_MARGIN, 1 - INIT_MARGIN, size=(schedules, d))
    X = np.log(frac / (1 - frac))
    X[0] = to_vector(init_params(cfg.run.params.schedule, cfg.params), cfg.params)
    fwd = specs.forward_spec(cfg, eng.dt)
    # survival: each scenario R = cfg.perturb.replicas times under [perturb] (the validation
    # split's replicas), so a schedule's rate is the mean of its scenarios' probabilities
    reps, _, _ = replicas.expand(batch, cfg.run.params, cfg.run.scenario, cfg.perturb)
    runs = {"after": (fwd, cfg.tau, batch), "before": (dataclasses.replace(fwd, after_fall=True), cfg.tau, batch),
            "survival": (specs.validation_spec(cfg, eng.dt), 0.0, reps)}
    chunk = min(chunk, schedules)
    got = {k: {"costs": {t: [] for t in metrics.LOSS_TERMS}, "survived": [], "fallen": []} for k in runs}
    timing = {}
    for key, (spec, tau, rows) in runs.items():
        ctx = make_context(cfg, spec, tau=tau, judge=key == "survival")
        fn = case_losses_fn(spec)
        t0 = time.perf_counter()
        for s0 in range(0, schedules, chunk):
            Xc = X[s0:s0 + chunk]
            if len(Xc) < chunk:  # pad to the compiled shape
                Xc = np.concatenate([Xc, np.repeat(Xc[-1:], chunk - len(Xc), 0)])
            U = {nm: jnp.asarray(np.repeat(Xc[:, j:j + 1], len(rows), axis=1), jnp.float32)
                 for j, nm in enumerate(cfg.params.names)}
            res = jax.device_get(fn(U, rows, ctx))
            m = min(chunk, schedules - s0)
            for t in metrics.LOSS_TERMS:
                got[key]["costs"][t].append(np.asarray(res["costs"][t])[:m])
            got[key]["survived"].append(np.asarray(res["survived"])[:m])
            got[key]["fallen"].append(np.asarray(res["fallen"])[:m])
            log(f"rank: {key} {s0 + m}/{schedules} schedules ({time.perf_counter() - t0:.0f} s)")
        timing[key] = time.perf_counter() - t0
        got[key] = {"costs": {t: np.concatenate(v) for t, v in got[key]["costs"].items()},
                    "survived": np.concatenate(got[key]["survived"]), "fallen": np.concatenate(got[key]["fallen"])}
    surv = got["survival"]["survived"].astype(float).mean(axis=1)
    w = dict(cfg.weights)
    tr = cfg.objective.transform
    losses = {"before": _loss(got["before"]["costs"], {**w, "fall": 0.0}, tr),
              "held": _loss(got["after"]["costs"], {**w, "fall": 0.0}, tr)}
    if any(w[t] for t in metrics.TERMINAL_TERMS):  # the same loss without its terminal viability terms
        losses["no_terminal"] = _loss(got["after"]["costs"], {**w, **{t: 0.0 for t in metrics.TERMINAL_TERMS}}, tr)
    for wf in sorted(set(fall_weights) | {float(cfg.weights["fall"])}):
        losses[f"after_fall{wf:g}"] = _loss(got["after"]["costs"], {**w, "fall": float(wf)}, tr)
    brng = np.random.default_rng(seed + 1)
    rho = {}
    for k, L in losses.items():
        ok = np.isfinite(L)
        rho[k] = {"rho": spearman(-L[ok], surv[ok]), "ci95": _boot(-L[ok], surv[ok], brng), "n": int(ok.sum())}
    upright = 1 - got["after"]["fallen"].astype(float).mean(axis=1)
    dev = jax.devices()[0]
    res = {"config": cfg.source, "device": f"{dev.platform}:{dev.device_kind}", "schedules": schedules,
           "scenarios": n, "tau_train": cfg.tau, "train_duration_s": cfg.duration,
           "survival_duration_s": cfg.validation.duration, "survival_replicas": cfg.perturb.replicas, "transform": tr, "weights": w,
           "spearman": rho, "survival_mean": float(surv.mean()), "timing_s": timing,
           "rho_upright_vs_survival": spearman(upright, surv),
           "per_schedule": {"x": X.tolist(), "survival": surv.tolist(),
                            **{f"loss_{k}": v.tolist() for k, v in losses.items()}}}
    write_json(out / "rank.json", res)
    # every term per schedule and case (S, N), for other weightings of the same rollouts
    np.savez_compressed(out / "rank_costs.npz", x=X, survived=got["survival"]["survived"],
                        **{f"{k}_{t}": v for k in ("after", "before") for t, v in got[k]["costs"].items()})
    _plot(losses, surv, rho, out / "rank.png", f"{res['device']}: {schedules} schedules x {n} scenarios")
    log("rank: " + ", ".join(f"{k} rho {v['rho']:.3f}" for k, v in rho.items()))
    return res


def _plot(losses, surv, rho, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["before", "held"] + [k for k in losses if k.startswith("after")]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    for a, k in zip(ax[:2], ("before", max((k for k in keys if k.startswith("after")),
                                          key=lambda k: np.nan_to_num(rho[k]["rho"], nan=-2)))):
        a.scatter(losses[k], surv + np.random.default_rng(0).uniform(-0.01, 0.01, len(surv)), s=6, alpha=0.6)
        a.set_xlabel(f"surrogate loss ({k})")
        a.set_ylabel("survival rate (tau = 0)")
        a.set_title(f"{k}: Spearman rho(-L, survival) = {rho[k]['rho']:.3f}", fontsize=9)
    r = [rho[k]["rho"] for k in keys]
    lo = [rho[k]["rho"] - rho[k]["ci95"][0] for k in keys]
    hi = [rho[k]["ci95"][1] - rho[k]["rho"] for k in keys]
    ax[2].bar(range(len(keys)), r, yerr=[lo, hi], color=["C3", "C1"] + ["C2"] * (len(keys) - 2), capsize=3)
    ax[2].set_xticks(range(len(keys)), [k.replace("after_", "") for k in keys], rotation=45, fontsize=8)
    ax[2].set_ylabel("Spearman rho (bootstrap 95 %)")
    ax[2].axhline(0, color="k", lw=0.5)
    ax[2].set_title("rank agreement: before / held / + fall penalty (weight)", fontsize=9)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
