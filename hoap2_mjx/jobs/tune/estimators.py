"""Gradient estimators of the tuning objective: first order (reverse mode through the rollout),
zeroth order (antithetic Gaussian smoothing) and their per-parameter minimum-variance blend.

L(u) = mean_i ℓ_i(u) over the batch. Per case i, on the same scenarios:

  first order   g_i^FO = ∇ℓ_i(u)                          (reverse mode, `value_and_grad_fn`)
  zeroth order  g_i^ZO = (1/P) Σ_p [ℓ_i(u + σε_ip) − ℓ_i(u − σε_ip)] / (2σ) · ε_ip
                an unbiased estimate of ∇ of the smoothed ℓ_i^σ(u) = E_ε ℓ_i(u + σε), ε ~ N(0, I)
                (Nesterov & Spokoiny 2017); "orthogonal" directions draw each block of d
                directions orthogonal with Gaussian norms (Choromanski et al. 2018), which keeps
                the marginals and removes the cross terms: for a linear ℓ and P = d it is exact.
  blend         ĝ_j = w_j ḡ_j^FO + (1 − w_j) ḡ_j^ZO,  w_j = (v_j^ZO − c_j) / (v_j^FO + v_j^ZO − 2c_j),
                v_j^E = Var_i(g_ij^E) / n, c_j = Cov_i(g_ij^FO, g_ij^ZO) / n (the variance of
                each batch mean and their covariance: the minimum-variance combination of two
                correlated estimates, per parameter), cross-fitted: the weights of one half of
                the cases are measured on the other half (`blend`), pooled with the per-case
                statistics of earlier batches (the training loop's prior, `pool_stats`), so a
                chaotic case cannot lower the weight of the very mean it inflates (same-sample
                bias) and a small fold still sees the chaos it is weighted against. Through stiff
                contact the first-order estimate is high-variance (chaotic cases: per-case norms
                1e2–1e9) and the weight moves to the bounded zeroth-order estimate (log1p losses),
                the α-order idea of Suh et al. ICML 2022 ("Do Differentiable Simulators Give
                Better Policy Gradients?") with α chosen per parameter from the measured variances.

The two estimate different things where the loss is rough (the local slope vs the σ-smoothed
slope; at u-scales below ~0.3 they differ by 2x or more); the blend trusts the local
slope only where it is consistent across cases. Cases with a non-finite loss or gradient leave
the estimator that saw it (counted). The pure parts (`directions`, `zeroth_order`, `blend`) are
NumPy on the host (d ≤ 9 parameters); `estimate` calls the compiled functions (host side, impure).
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.config.tune import TuneConfig
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.jobs.tune.objective import Context, case_losses_fn, value_and_grad_fn

Array = jax.Array


def directions(rng: np.random.Generator, n_cases: int, n_pairs: int, dim: int,
               kind: str = "orthogonal") -> np.ndarray:
    """(N, P, d) smoothing directions, ε ~ N(0, I) per case ("gaussian"), or in blocks of d
    mutually orthogonal rows with chi-distributed norms ("orthogonal")."""
    eps = rng.standard_normal((n_cases, n_pairs, dim))
    if kind == "gaussian":
        return eps
    out = np.empty_like(eps)
    for i in range(n_cases):
        for b in range(0, n_pairs, dim):
            blk = eps[i, b:b + dim]  # (k ≤ d, d)
            q, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
            out[i, b:b + dim] = q[:len(blk)] * np.linalg.norm(blk, axis=1, keepdims=True)
    return out


def zeroth_order(loss_plus: np.ndarray, loss_minus: np.ndarray, eps: np.ndarray, sigma: float):
    """Per-case antithetic estimates (N, d) and the finite mask (N,) from ℓ(u ± σε) of shape (N, P)."""
    ok = np.all(np.isfinite(loss_plus) & np.isfinite(loss_minus), axis=1)
    diff = np.where(ok[:, None], loss_plus - loss_minus, 0.0) / (2.0 * sigma)  # (N, P)
    return np.einsum("np,npd->nd", diff, eps) / eps.shape[1], ok


def _mean_var(g: np.ndarray, ok: np.ndarray):
    """Batch mean over ok cases and the variance of that mean (NaN where < 2 cases)."""
    n = int(ok.sum())
    if n == 0:
        return np.full(g.shape[1], np.nan), np.full(g.shape[1], np.nan)
    x = g[ok]
    var = x.var(axis=0, ddof=1) / n if n >= 2 else np.full(g.shape[1], np.nan)
    return x.mean(axis=0), var


def case_stats(g_fo: np.ndarray, g_zo: np.ndarray, ok: np.ndarray) -> dict | None:
    """Per-case statistics of the two estimates over the cases in ok (both finite): n, the
    per-case variances s_fo, s_zo and covariance c (d,), or None for fewer than 2 cases."""
    n = int(ok.sum())
    if n < 2:
        return None
    x, y = g_fo[ok], g_zo[ok]
    return {"n": n, "s_fo": x.var(axis=0, ddof=1), "s_zo": y.var(axis=0, ddof=1),
            "c": np.sum((x - x.mean(0)) * (y - y.mean(0)), axis=0) / (n - 1)}


def pool_stats(stats: list) -> dict | None:
    """Pooled per-case statistics (weights n − 1: the pooled-variance estimate) of several
    batches' `case_stats` (None entries skipped); None if there are none."""
    stats = [s for s in stats if s is not None]
    if not stats:
        return None
    dof = np.asarray([s["n"] - 1 for s in stats], float)
    pool = lambda k: np.sum([w * np.asarray(s[k], float) for w, s in zip(dof, stats)], axis=0) / dof.sum()
    return {"n": int(dof.sum()) + 1, "s_fo": pool("s_fo"), "s_zo": pool("s_zo"), "c": pool("c")}


def blend_weights(g_fo: np.ndarray, g_zo: np.ndarray, ok: np.ndarray, prior: dict | None = None) -> np.ndarray:
    """Variance-minimising weight of the first-order mean per parameter (d,), from the cases in
    ok where both estimates are finite (pooled with `prior`, per-case statistics of earlier,
    independent batches):  w_FO = (s_ZO − c) / (s_FO + s_ZO − 2c),  clipped to [0, 1], s_E the
    per-case variances and c their covariance (the two estimators see the same cases, so their
    errors are correlated; over the same n cases the 1/n of each mean's variance cancels). 1/2
    where fewer than 2 cases or a degenerate denominator leave it undefined."""
    st = pool_stats([case_stats(g_fo, g_zo, ok), prior])
    if st is None:
        return np.full(g_fo.shape[1], 0.5)
    s_fo, s_zo, c = st["s_fo"], st["s_zo"], st["c"]
    den = s_fo + s_zo - 2.0 * c
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        w = np.where(np.isfinite(den) & (den > 0), (s_zo - c) / den, 0.5)
    return np.clip(np.where(np.isfinite(w), w, 0.5), 0.0, 1.0)


def _fold_mean(g: np.ndarray, ok: np.ndarray) -> np.ndarray:
    return g[ok].mean(axis=0) if ok.any() else np.full(g.shape[1], np.nan)


def blend(g_fo: np.ndarray, ok_fo: np.ndarray, g_zo: np.ndarray, ok_zo: np.ndarray,
          folds: int = 2, prior: dict | None = None) -> dict:
    """Cross-fitted, covariance-aware blend per parameter of the two estimators (module docstring).

    g_*: (N, d) per-case estimates (the first order unclipped), ok_*: (N,) masks. The cases are
    split into `folds` folds by index (i mod folds); each fold's two means are combined with
    the weights `blend_weights` measures on the *other* folds (pooled with `prior`: earlier
    batches' per-case statistics, `pool_stats`), and the fold estimates are averaged (weighted
    by their case counts). A weight estimated on the same cases as the means is correlated with
    them (a chaotic case raises both its mean and its variance), which biases the blend; across
    folds and batches it is independent of them. With few cases per fold a chaotic case the
    other fold has not seen gets the other fold's first-order weight: the prior (the training
    loop's recent steps) is what makes the weights reliable there. In a fold where one estimator
    has no finite case the other is used. Returns grad (d,), w_fo (d,: the mean of the fold
    weights), mean_fo, mean_zo, var_fo, var_zo, cov (d,: of the batch means, over all cases)
    and stats (this batch's `case_stats`, for the next steps' prior).
    """
    n, d = g_fo.shape
    both = ok_fo & ok_zo
    fold = np.arange(n) % folds
    est, counts, ws = [], [], []
    for k in range(folds):
        own = fold == k
        if not (own & (ok_fo | ok_zo)).any():
            continue
        w = blend_weights(g_fo, g_zo, both & ~own, prior)
        m_fo, m_zo = _fold_mean(g_fo, ok_fo & own), _fold_mean(g_zo, ok_zo & own)
        w = np.where(~np.isfinite(m_zo), 1.0, np.where(~np.isfinite(m_fo), 0.0, w))
        est.append(w * np.nan_to_num(m_fo) + (1 - w) * np.nan_to_num(m_zo))
        counts.append(int((own & (ok_fo | ok_zo)).sum()))
        ws.append(w)
    m_fo, v_fo = _mean_var(g_fo, ok_fo)
    m_zo, v_zo = _mean_var(g_zo, ok_zo)
    stats = case_stats(g_fo, g_zo, both)
    cov = stats["c"] / stats["n"] if stats is not None else np.full(d, np.nan)
    if est:
        grad = np.average(np.stack(est), axis=0, weights=np.asarray(counts, float))
        w_fo = np.mean(np.stack(ws), axis=0)
    else:
        grad, w_fo = np.full(d, np.nan), np.full(d, 0.5)
    return {"grad": grad, "w_fo": w_fo, "mean_fo": m_fo, "mean_zo": m_zo, "var_fo": v_fo,
            "var_zo": v_zo, "cov": cov, "stats": stats}


def zo_candidates(u: Mapping[str, Array], eps: np.ndarray, sigma: float, names) -> dict:
    """U name -> (2P, N): rows 0..P-1 are u + σε_p, rows P..2P-1 are u − σε_p (per case)."""
    x = np.asarray([float(u[n]) for n in names])  # (d,)
    plus = x[None, None] + sigma * eps.transpose(1, 0, 2)  # (P, N, d)
    minus = x[None, None] - sigma * eps.transpose(1, 0, 2)
    both = np.concatenate([plus, minus], axis=0)
    return {n: jnp.asarray(both[..., j], jnp.float32) for j, n in enumerate(names)}


def clipped_mean(g: np.ndarray, ok: np.ndarray, clip: float) -> np.ndarray:
    """Mean over ok cases of the per-case gradients (N, d), each scaled to norm <= clip (> 0)."""
    x = g[ok]
    if len(x) == 0:
        return np.full(g.shape[1], np.nan)
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    return np.mean(x * np.minimum(1.0, clip / np.maximum(norms, 1e-30)), axis=0)


def estimate(cfg: TuneConfig, u: Mapping[str, Array], batch: Cases, ctx: Context, fctx: Context,
             rng: np.random.Generator, estimator: str | None = None, eps: np.ndarray | None = None,
             clip: float | None = None, prior: dict | None = None):
    """One gradient estimate of L at u on the batch (host side, impure: timers, RNG).

    estimator ("first_order" | "zeroth_order" | "blend", default cfg.objective.estimator):
    first order through `value_and_grad_fn(ctx.spec)` (the forward split and truncation of the
    training spec, per-case masking and clipping as configured); zeroth order through
    `case_losses_fn(fctx.spec)` on 2 n_pairs candidates per case (no tape). `eps` (N, P, d)
    overrides the random directions (tests). Returns (loss, aux, grads (name -> f32), info) with
    info: estimator, device_s (wall time of the compiled calls), rollouts (forward-equivalent
    scenario rollouts: a reverse pass counts 1, the ZO candidates 2P per case) and, for the
    blend, the weights, variances and covariances per parameter. `clip` > 0 clips each case's
    first-order gradient on the host for the first-order estimate (the race: one compiled
    function, ctx.case_clip_norm = 0, with and without clipping); None keeps what the compiled
    function did (ctx.case_clip_norm). The blend always weighs the unclipped samples (clipping
    biases them). `prior`: pooled per-case statistics of earlier batches for the blend's
    weights (`pool_stats` of earlier info["blend_stats"]); the blend's info has this batch's.
    """
    est = estimator or cfg.objective.estimator
    names = list(cfg.params.names)
    n = len(batch)
    info = {"estimator": est, "device_s": 0.0, "rollouts": 0}
    loss = aux = None
    if est in ("first_order", "blend"):
        vg = value_and_grad_fn(ctx.spec)
        t0 = time.perf_counter()
        (loss, aux), grads = vg(u, batch, ctx)
        grads = jax.block_until_ready(grads)
        info["device_s"] += time.perf_counter() - t0
        info["rollouts"] += n
        # (N, d) unclipped per-case gradients (0 where masked)
        g_fo = np.stack([np.asarray(aux["case_grads"][nm], np.float64) for nm in names], axis=1)
        ok_fo = np.asarray(aux["case_ok"], bool)
        if est == "first_order":
            if clip is not None and clip > 0:
                mean = clipped_mean(g_fo, ok_fo, clip)
                grads = {nm: jnp.float32(mean[j]) for j, nm in enumerate(names)}
            return loss, aux, grads, info
    ob = cfg.objective
    if eps is None:
        eps = directions(rng, n, ob.n_pairs, len(names), ob.directions)
    U = zo_candidates(u, eps, ob.sigma, names)
    fn = case_losses_fn(fctx.spec)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(U, batch, fctx))
    info["device_s"] += time.perf_counter() - t0
    P = eps.shape[1]
    info["rollouts"] += 2 * P * n
    lp, lm = np.asarray(out["loss"][:P], np.float64).T, np.asarray(out["loss"][P:], np.float64).T  # (N, P)
    g_zo, ok_zo = zeroth_order(lp, lm, eps, ob.sigma)
    info["zo_masked"] = int((~ok_zo).sum())
    if est == "zeroth_order":
        mean, _ = _mean_var(g_zo, ok_zo)
        grads = {nm: jnp.float32(mean[j]) for j, nm in enumerate(names)}
        both = np.concatenate([lp, lm], axis=1)
        fin = np.isfinite(both)
        loss = float(np.sum(np.where(fin, both, 0)) / max(fin.sum(), 1)) if fin.any() else float("nan")
        surv = np.asarray(out["survived"], float)
        aux = {"survival": float(surv.mean()), "upright": float(1 - np.asarray(out["fallen"], float).mean()),
               "terms": {}, "masked": info["zo_masked"], "diverged": 0,
               "case_grad_norm": np.linalg.norm(g_zo, axis=1)}
        return loss, aux, grads, info
    b = blend(g_fo, ok_fo, g_zo, ok_zo, prior=prior)
    info.update({k: [float(x) for x in b[k]] for k in ("w_fo", "mean_fo", "mean_zo", "var_fo", "var_zo", "cov")})
    st = b["stats"]
    info["blend_stats"] = None if st is None else {
        "n": st["n"], **{k: [float(x) for x in st[k]] for k in ("s_fo", "s_zo", "c")}}
    grads = {nm: jnp.float32(b["grad"][j]) for j, nm in enumerate(names)}
    return loss, aux, grads, info
