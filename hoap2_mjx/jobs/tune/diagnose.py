"""Where the tuning gradient goes wrong: the derivative of the loss against its slope, per case,
at growing horizons (`hoap2-mjx tune diagnose`).

At a schedule u (the start, or random schedules of the tuning box) and along the direction
d = ḡ/‖ḡ‖ of the reverse-mode batch gradient ḡ = ∇_u L (what training descends), for every
training case i and every horizon H of HORIZONS:

    AD      D_i,H  = d/ds ℓ_i,H(u + s d) at s = 0          (forward mode, jax.jvp; one pass)
    slope   b_i,H  = least-squares slope of ℓ_i,H(u + s d) over s ∈ SCAN (13 points, ±0.3 in u),
            with its standard error se_i,H = sqrt(RSS/(n − 2) / Σ(s − s̄)²)

and the same for the batch loss L_H = mean_i ℓ_i,H (the reverse-mode derivative ḡ·d = ‖ḡ‖ of
the full loss beside its forward-mode value: two modes of one derivative). "The slope" is a
slope at a scale, with an error bar: the loss is rough at u-scales under ~0.1 (contact events
flip), so a derivative is judged consistent with it when it is within SLOPE_RTOL of it or within
SLOPE_SE standard errors, with the same sign.

The truncated losses ℓ_i,H are read from one rollout (`RolloutSpec.cost_cuts`): the surrogate's
integrals up to H = t_td + c and the fall penalty (H − t*)/H of a fall before H, i.e. the loss a
rollout of horizon H would have. HORIZONS: the impact (c = 0), +20, +50, +100, +200 ms, the fall
(the integrals without the fall penalty: the state and the integrals are frozen at a fall) and
the end (the training loss). Cases are split by outcome over the training horizon: survives
(upright), falls, numerical blow-up (diverged).

With `blend` the point also gets the training estimators' view (`estimators.estimate`, "blend"):
first- and zeroth-order batch means per parameter with their standard errors, and the blend's
first-order weight.

Host side (impure: NumPy, files); the compiled functions are pure and cached per spec.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.config.tune import TuneConfig, as_config
from hoap2_mjx.sim import metrics
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.jobs.tune import specs
from hoap2_mjx.jobs.tune.objective import (Context, make_context, scenario_metrics, training_set,
                                           value_and_grad_fn)
from hoap2_mjx.jobs.tune.params import apply, init_params
from hoap2_mjx.outputs.json_io import write_json

CUTS = (0.0, 0.02, 0.05, 0.1, 0.2)  # s after the latched touchdown
HORIZONS = ("impact", "+20 ms", "+50 ms", "+100 ms", "+200 ms", "fall", "end")
SCAN = tuple(float(s) for s in np.linspace(-0.3, 0.3, 13))  # steps in u along d
SLOPE_RTOL = 0.3  # a derivative within 30 % of the slope ...
SLOPE_SE = 3.0  # ... or within 3 standard errors of it (and of the same sign) is consistent
# Below this both are zero to the float32 resolution of a loss of O(0.1-1) over the scan's
# ±0.3 (its points are rows of one batch and round by row position: seen 6.5e-8)
ZERO_ATOL = 1e-6
BOX_MARGIN = 0.05  # random schedules: each field uniform in the inner 90 % of its bounds
OUTCOMES = ("survives", "falls", "blow-up")


def diagnose_spec(cfg: TuneConfig) -> "specs.RolloutSpec":
    """The training spec, forward (no remat) and with the truncated losses of CUTS."""
    return dataclasses.replace(specs.train_spec(cfg), remat=False, window=0, cost_cuts=CUTS)


def _phi(x, transform: str):
    return jnp.log1p(x) if transform == "log1p" else x


def horizon_losses(u: Mapping, batch: Cases, ctx: Context) -> dict:
    """Per case the loss truncated at each of HORIZONS -> {"loss": (N, H), "survived", "fallen",
    "cause", "t_td", "t_fall": (N,)} (pure; ctx.spec has cost_cuts = CUTS)."""
    def one(case):
        m = scenario_metrics(apply(u, ctx.base.schedule, ctx.bounds), case, ctx)
        w = ctx.weights
        cut = sum(w[k] * m[f"cost_cut_{k}"] for k in metrics.COST_TERMS)  # (K,)
        at_fall = sum(w[k] * m[f"cost_{k}"] for k in metrics.SMOOTH_TERMS)
        # the whole loss: with its fall penalty and terminal viability terms (the config's cut:
        # the cut horizons past it read the integrals up to it)
        end = at_fall + w["fall"] * m["cost_fall"] + sum(w[k] * m[f"cost_{k}"] for k in metrics.TERMINAL_TERMS)
        loss = _phi(jnp.concatenate([cut, jnp.stack([at_fall, end])]), ctx.transform)
        return {"loss": loss, "survived": m["survived"], "fallen": m["fallen"], "cause": m["cause"],
                "t_td": m["t_td"], "t_fall": m["t_fall"]}

    return jax.vmap(one)(batch)


@functools.cache
def _jvp_fn(spec) -> Callable:
    """jit: (u, d, batch, ctx) -> (horizon losses at u, their derivative along d)."""
    def f(u, d, batch, ctx):
        out, tangent = jax.jvp(lambda v: horizon_losses(v, batch, ctx)["loss"], (u,), (d,))
        return horizon_losses(u, batch, ctx) | {"loss": out}, tangent
    return jax.jit(f)


@functools.cache
def _scan_fn(spec) -> Callable:
    """jit: (u, d, s (S,), batch, ctx) -> horizon losses (S, N, H) at u + s d."""
    def f(u, d, s, batch, ctx):
        shifted = lambda si: horizon_losses({k: u[k] + si * d[k] for k in u}, batch, ctx)["loss"]
        return jax.vmap(shifted)(s)
    return jax.jit(f)


def ls_slope(s: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y(s) and its standard error (non-finite points left out; NaN when
    fewer than 3 remain)."""
    ok = np.isfinite(y)
    s, y = np.asarray(s, float)[ok], np.asarray(y, float)[ok]
    if len(s) < 3:
        return math.nan, math.nan
    sc = s - s.mean()
    sxx = float(sc @ sc)
    b = float(sc @ (y - y.mean()) / sxx)
    rss = float(np.sum((y - y.mean() - b * sc) ** 2))
    return b, math.sqrt(rss / (len(s) - 2) / sxx)


def consistent(ad: float, slope: float, se: float) -> bool:
    """The derivative agrees with the slope at the scan's scale: within SLOPE_RTOL of it or
    SLOPE_SE standard errors of it, and of the same sign; or both zero (under ZERO_ATOL)."""
    if not (math.isfinite(ad) and math.isfinite(slope) and math.isfinite(se)):
        return False
    if max(abs(ad), abs(slope)) <= ZERO_ATOL:
        return True
    close = abs(ad - slope) <= max(SLOPE_RTOL * abs(slope), SLOPE_SE * se)
    return bool(close and np.sign(ad) == np.sign(slope))


def random_points(cfg: TuneConfig, n: int, seed: int) -> list[dict]:
    """n schedules of the tuning box (each field uniform in the inner 1 − 2·BOX_MARGIN of its
    bounds, seeded) as u."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        u = {}
        for name, lo, hi in cfg.params.entries:
            frac = rng.uniform(BOX_MARGIN, 1 - BOX_MARGIN)
            u[name] = jnp.float32(math.log(frac / (1 - frac)))
        out.append(u)
    return out


def _outcome(r: dict, i: int) -> str:
    """survives (no fall within the training horizon), blow-up (NaN or a blowup_* magnitude:
    metrics.Cause.DIVERGED / BLOWUP) or falls (every other fall cause)."""
    if int(r["cause"][i]) in (metrics.Cause.DIVERGED, metrics.Cause.BLOWUP):
        return "blow-up"
    return "falls" if r["fallen"][i] else "survives"


def diagnose_point(cfg: TuneConfig, u: Mapping, batch: Cases, *, blend: bool = False,
                   seed: int = 0) -> dict:
    """The record of one schedule u (module docstring): gradient, direction, batch and per-case
    derivatives against slopes at every horizon, and (blend) the estimators' view."""
    names = list(cfg.params.names)
    ctx = make_context(cfg)
    (L, aux), g = value_and_grad_fn(ctx.spec)(u, batch, ctx)
    ok = np.asarray(aux["case_ok"], bool)
    G = np.stack([np.asarray(aux["case_grads"][n], np.float64) for n in names], 1)  # (N, p)
    gbar = G[ok].mean(0) if ok.any() else np.full(len(names), np.nan)
    gnorm = float(np.linalg.norm(gbar))
    dvec = gbar / gnorm if gnorm > 0 and np.isfinite(gnorm) else np.eye(len(names))[0]
    d = {n: jnp.float32(dvec[j]) for j, n in enumerate(names)}
    dctx = make_context(cfg, diagnose_spec(cfg))
    prim, tan = _jvp_fn(dctx.spec)(u, d, batch, dctx)
    prim = jax.tree.map(np.asarray, prim)
    tan = np.asarray(tan, np.float64)  # (N, H)
    scan = np.asarray(_scan_fn(dctx.spec)(u, d, jnp.asarray(SCAN, jnp.float32), batch, dctx), np.float64)
    s = np.asarray(SCAN)
    n_cases = len(batch)
    per_case = []
    for i in range(n_cases):
        rows = {}
        for h, name in enumerate(HORIZONS):
            b, se = ls_slope(s, scan[:, i, h])
            rows[name] = {"ad": float(tan[i, h]), "slope": b, "se": se, "consistent": consistent(float(tan[i, h]), b, se)}
        per_case.append({"case": i, "outcome": _outcome(prim, i), "cause": metrics.Cause(int(prim["cause"][i])).name,
                         "t_td": float(prim["t_td"][i]),
                         "t_fall": float(prim["t_fall"][i]), "ad_reverse_end": float(G[i] @ dvec),
                         "grad_norm": float(np.linalg.norm(G[i])), "horizons": rows,
                         "scan_end": [float(x) for x in scan[:, i, -1]]})
    fin = np.all(np.isfinite(scan), axis=(0, 2)) & np.all(np.isfinite(tan), axis=1)
    batch_rows = {}
    for h, name in enumerate(HORIZONS):
        y = scan[:, fin, h].mean(1) if fin.any() else np.full(len(s), np.nan)
        b, se = ls_slope(s, y)
        ad = float(tan[fin, h].mean()) if fin.any() else math.nan
        batch_rows[name] = {"ad": ad, "slope": b, "se": se, "consistent": consistent(ad, b, se),
                            "ratio": ad / b if b else math.nan, "scan": [float(x) for x in y]}
    rec = {"u": {n: float(u[n]) for n in names},
           "values": {n: float(v) for n, v in zip(names, _values(u, ctx))},
           "loss": float(L), "grad": {n: float(gbar[j]) for j, n in enumerate(names)}, "grad_norm": gnorm,
           "direction": {n: float(dvec[j]) for j, n in enumerate(names)},
           "ad_reverse": float(gbar @ dvec), "batch": batch_rows, "cases": per_case,
           "cases_used": int(fin.sum()), "masked_reverse": int((~ok).sum())}
    if blend:
        rec["estimators"] = _estimators(cfg, u, batch, ctx, seed)
    return rec


def _values(u, ctx) -> list[float]:
    sched = apply(u, ctx.base.schedule, ctx.bounds)
    return [float(getattr(sched, n)) for n in u]


def _estimators(cfg, u, batch, ctx, seed) -> dict:
    """First- and zeroth-order batch means with standard errors and the blend weight."""
    from hoap2_mjx.jobs.tune.estimators import estimate

    fctx = make_context(cfg, specs.forward_spec(cfg))
    _, _, _, info = estimate(cfg, u, batch, ctx, fctx, np.random.default_rng(seed), "blend")
    fo, zo = np.asarray(info["mean_fo"]), np.asarray(info["mean_zo"])
    se = np.sqrt(np.asarray(info["var_fo"]) + np.asarray(info["var_zo"]))
    return {"names": list(cfg.params.names), "mean_fo": fo.tolist(), "mean_zo": zo.tolist(),
            "se_fo": np.sqrt(info["var_fo"]).tolist(), "se_zo": np.sqrt(info["var_zo"]).tolist(),
            "w_fo": info["w_fo"], "agree_2se": (np.abs(fo - zo) <= 2 * se).tolist()}


def diagnose(cfg_path: TuneConfig | str | Path, out_dir: str | Path, *, points: int = 5, seed: int = 0,
             start: bool = True, cases: int | None = None, blend: bool = False, log=print) -> dict:
    """`tune diagnose`: the start schedule (start=True) and `points` random schedules of the box
    on the first `cases` training scenarios (all: None); diagnose.json and diagnose.png."""
    cfg = as_config(cfg_path)
    batch = training_set(cfg)
    if cases is not None:
        if cases < 1:
            raise ValueError(f"cases={cases} must be >= 1")
        batch = batch.take(np.arange(min(cases, len(batch))))
    us = ([init_params(cfg.run.params.schedule, cfg.params)] if start else []) + random_points(cfg, points, seed)
    if not us:
        raise ValueError("nothing to diagnose: points = 0 and no start")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"config": cfg.name, "horizons": list(HORIZONS), "cuts_s": list(CUTS), "scan": list(SCAN),
               "slope_rtol": SLOPE_RTOL, "slope_se": SLOPE_SE, "iterations": specs.train_spec(cfg).iterations,
               "device": jax.devices()[0].device_kind, "points": []}
    for k, u in enumerate(us):
        t0 = time.perf_counter()
        r = diagnose_point(cfg, u, batch, blend=blend, seed=seed + k)
        r["label"] = "start" if start and k == 0 else f"random {k - int(start)}"
        r["wall_s"] = time.perf_counter() - t0
        b = r["batch"]["end"]
        log(f"{r['label']} ({r['wall_s']:.0f} s): dL/ds AD {b['ad']:.4g} (reverse {r['ad_reverse']:.4g}) vs "
            f"slope {b['slope']:.4g} ± {b['se']:.2g}: {'consistent' if b['consistent'] else 'NOT consistent'}")
        summary["points"].append(r)
        _tally(summary)
        write_json(out / "diagnose.json", summary)  # after every point: a stopped run keeps what it measured
    summary["figure"] = str(_figure(summary, out / "diagnose.png"))
    return summary


def _tally(summary: dict) -> None:
    recs = summary["points"]
    end = [r["batch"]["end"] for r in recs]
    summary["consistent_end"] = sum(b["consistent"] for b in end)
    summary["same_sign_end"] = sum(bool(np.sign(b["ad"]) == np.sign(b["slope"])) for b in end)


def _figure(summary: dict, path: Path) -> Path:
    """Top: the batch loss over the scan with its LS line and the AD tangent, per point.
    Bottom: per case and horizon, AD over slope (symlog), coloured by outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = summary["points"]
    s = np.asarray(summary["scan"])
    fig, axes = plt.subplots(2, len(recs), figsize=(3.2 * len(recs), 6.0), squeeze=False)
    colours = {"survives": "tab:green", "falls": "tab:red", "blow-up": "black"}
    for k, r in enumerate(recs):
        ax = axes[0, k]
        b = r["batch"]["end"]
        y = np.asarray(b["scan"])
        ax.plot(s, y, "o", ms=3, color="tab:blue")
        if math.isfinite(b["slope"]):
            ax.plot(s, y.mean() + b["slope"] * (s - s.mean()), "-", color="tab:blue", lw=1, label="LS slope")
        y0 = y[len(s) // 2]
        ax.plot(s, y0 + b["ad"] * s, "--", color="tab:orange", lw=1, label="AD")
        ax.set_title(f"{r['label']}: {'ok' if b['consistent'] else 'NOT consistent'}", fontsize=9)
        ax.set_xlabel("s (step in u along d)")
        if k == 0:
            ax.set_ylabel("training loss L")
            ax.legend(fontsize=7)
        ax = axes[1, k]
        for c in r["cases"]:
            ratio = [c["horizons"][h]["ad"] / c["horizons"][h]["slope"] if c["horizons"][h]["slope"] else np.nan
                     for h in summary["horizons"]]
            ax.plot(range(len(ratio)), ratio, "o-", ms=3, lw=0.5, color=colours[c["outcome"]], alpha=0.7)
        ax.axhline(1.0, color="grey", lw=0.5)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xticks(range(len(summary["horizons"])), summary["horizons"], rotation=60, fontsize=7)
        if k == 0:
            ax.set_ylabel("AD / slope per case")
    fig.suptitle(f"{summary['config']}: derivative along the gradient vs LS slope over ±0.3 in u "
                 f"({summary['iterations']} solver iterations; green survives, red falls, black blow-up)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
