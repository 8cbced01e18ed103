"""Host-side measurement tools: `gradient_check` (central finite differences vs jax.grad) and
`bench_grad_step` (compile/step time, forward/gradient cost ratio, peak memory). Impure (timers,
NumPy RNG); they call the same compiled functions as training.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.config.tune import TuneConfig, as_config
from hoap2_mjx.sim import cases
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.jobs.tune.objective import Context, engine, make_context, population_fn, training_set, value_and_grad_fn
from hoap2_mjx.jobs.tune.params import init_params
from hoap2_mjx.jobs.tune import specs


def gradient_check(cfg: TuneConfig | str | Path, points: Sequence[Mapping], batch: Cases | None = None,
                   *, h: float = 1e-2, directions: str | Sequence[Mapping] = "random", seed: int = 0,
                   ctx: Context | None = None) -> list[dict]:
    """Central finite differences vs jax.grad (host side).

    For each point u (a dict like init_params gives) and each direction d (unit norm in u; "random":
    one random direction per point, "coords": every coordinate, or a list of dicts), compares
    D_fd = (L(u + h d) − L(u − h d)) / 2h with D_ad = ∇L(u)·d. L is evaluated by the same compiled
    value-and-grad function (one compile for everything). Returns records with fd, ad,
    rel_err = |fd − ad| / max(|fd|, |ad|, 1e-12), err_over_grad_norm = |fd − ad| / (‖∇L‖‖d‖)
    (robust when d happens to be nearly orthogonal to ∇L) and the loss values.
    """
    cfg = as_config(cfg)
    ctx = ctx or make_context(cfg)
    batch = batch if batch is not None else training_set(cfg)
    vg = value_and_grad_fn(ctx.spec)
    rng = np.random.default_rng(seed)
    names = list(points[0].keys())
    out = []
    for i, u in enumerate(points):
        u = {n: jnp.float32(u[n]) for n in names}
        (L0, aux), g = vg(u, batch, ctx)
        if directions == "random":
            v = rng.standard_normal(len(names))
            dirs = [dict(zip(names, v / np.linalg.norm(v)))]
        elif directions == "coords":
            dirs = [{n: float(n == m) for n in names} for m in names]
        else:
            dirs = list(directions)
        for d in dirs:
            ad = sum(float(g[n]) * float(d[n]) for n in names)
            up = {n: jnp.float32(float(u[n]) + h * float(d[n])) for n in names}
            dn = {n: jnp.float32(float(u[n]) - h * float(d[n])) for n in names}
            Lp = float(vg(up, batch, ctx)[0][0])
            Lm = float(vg(dn, batch, ctx)[0][0])
            fd = (Lp - Lm) / (2 * h)
            gnorm = math.sqrt(sum(float(g[n]) ** 2 for n in names))
            dnorm = math.sqrt(sum(float(d[n]) ** 2 for n in names))
            out.append({"point": i, "u": {n: float(u[n]) for n in names},
                        "direction": {n: float(d[n]) for n in names},
                        "loss": float(L0), "loss_plus": Lp, "loss_minus": Lm, "fd": fd, "ad": ad,
                        "abs_err": abs(fd - ad), "rel_err": abs(fd - ad) / max(abs(fd), abs(ad), 1e-12),
                        "err_over_grad_norm": abs(fd - ad) / max(gnorm * dnorm, 1e-12), "grad_norm": gnorm,
                        "h": h, "train_survival": float(aux["survival"])})
    return out


# =========================================================================== benchmark


def bench_grad_step(cfg_path: TuneConfig | str | Path, batch: int | None = None, repeats: int = 2,
                    log: Callable = print, full_tape: bool = False) -> dict:
    """Time one gradient step of a B-scenario objective over the training horizon (host side).

    The step is the training spec's: the untaped prefix up to objective.grad_from and the
    truncation windows (reported: grad_from_s / grad_from_steps / window_steps). Reports
    lowering+compile time separately from the step time (best of `repeats`), the same for a
    forward-only call on the same batch, their ratio (the gradient-rollout factor), the device
    (card) and the peak device memory (jax memory_stats where the backend has it; None on CPU).
    `full_tape` also times the step with grad_from = 0, window = 0 (one more compile).
    """
    cfg = as_config(cfg_path)
    eng = engine(cfg.run.joints)
    B = batch or cfg.train.batch
    b = cases.sample(cfg.scenarios, B, cfg.train.seed)
    u = init_params(cfg.run.params.schedule, cfg.params)
    ctx = make_context(cfg, specs.train_spec(cfg, eng.dt))
    fctx = make_context(cfg, specs.forward_spec(cfg, eng.dt))

    def timed(fn, *args):
        t0 = time.perf_counter()
        lowered = fn.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        best = np.inf
        for _ in range(max(repeats, 1)):
            t3 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            best = min(best, time.perf_counter() - t3)
        return t1 - t0, t2 - t1, best

    lo_g, co_g, t_g = timed(value_and_grad_fn(ctx.spec), u, b, ctx)
    U = jax.tree.map(lambda x: x[None], u)
    lo_f, co_f, t_f = timed(population_fn(fctx.spec), U, b, fctx)
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001
        stats = {}
    dev = jax.devices()[0]
    extra = {}
    if full_tape:
        fspec = dataclasses.replace(ctx.spec, grad_from=0, window=0)
        lo_0, co_0, t_0 = timed(value_and_grad_fn(fspec), u, b, dataclasses.replace(ctx, spec=fspec))
        extra = {"full_tape_step_s": t_0, "full_tape_compile_s": co_0, "split_speedup": t_0 / t_g}
    res = {"batch": B, "horizon": ctx.spec.horizon, "device": f"{dev.platform}:{dev.device_kind}",
           "grad_from_s": cfg.objective.grad_from, "grad_from_steps": ctx.spec.grad_from,
           "window_steps": ctx.spec.window, "estimator": cfg.objective.estimator, **extra,
           "lower_s": lo_g, "compile_s": co_g, "step_s": t_g,
           "forward_lower_s": lo_f, "forward_compile_s": co_f, "forward_s": t_f,
           "factor": t_g / t_f, "peak_bytes_in_use": stats.get("peak_bytes_in_use"),
           "bytes_limit": stats.get("bytes_limit"),
           "scenario_steps_per_s_grad": B * ctx.spec.horizon / t_g,
           "scenario_steps_per_s_forward": B * ctx.spec.horizon / t_f}
    log(f"bench_grad_step: B={B} horizon={ctx.spec.horizon} (untaped first {ctx.spec.grad_from} steps, window "
        f"{ctx.spec.window}) on {res['device']}: grad step {t_g:.2f} s "
        f"(lower {lo_g:.1f} s, compile {co_g:.1f} s), forward {t_f:.2f} s, factor {res['factor']:.2f}, "
        f"peak memory {res['peak_bytes_in_use']}")
    return res
