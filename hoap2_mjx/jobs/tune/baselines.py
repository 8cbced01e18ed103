"""Gradient-free baselines (CMA-ES, random search: `search`) at a rollout budget and the
equal-rollout comparison with the gradient run (host side, impure: NumPy RNG, timers, files).
Candidates are scored by `search.population_losses`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from hoap2_mjx.config import ConfigError
from hoap2_mjx.config.tune import TuneConfig, as_config
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.jobs.tune.figures import plot_compare
from hoap2_mjx.jobs.tune import search
from hoap2_mjx.jobs.tune.objective import Context, engine, heldout_set, make_context, training_set
from hoap2_mjx.jobs.tune.params import apply, from_vector, init_params, to_vector
from hoap2_mjx.outputs.json_io import write_json
from hoap2_mjx.jobs.tune.train import evaluate, finite_or_none, train
from hoap2_mjx.jobs.tune import specs


def _search(method: str, cfg: TuneConfig, budget_rollouts: float, batch: Cases | None, ctx: Context | None) -> dict:
    """`search.search` of CMA-ES or random search on the full training set within a rollout
    budget; trace: the best loss by rollouts spent (host side)."""
    cfg = as_config(cfg)
    batch = batch if batch is not None else training_set(cfg)
    ctx = ctx or make_context(cfg, specs.forward_spec(cfg, engine(cfg.run.joints).dt), tau=cfg.tau_final)
    x0 = to_vector(init_params(cfg.run.params.schedule, cfg.params), cfg.params)
    lam, n = cfg.baseline.popsize, len(batch)
    strategy = (search.cma_strategy(x0, cfg.baseline.sigma0, lam, cfg.baseline.seed + 1) if method == "cma"
                else search.random_strategy(x0, lam, np.random.default_rng(cfg.baseline.seed)))
    budget = search.RolloutBudget(budget_rollouts, lam * n)
    trace, timing = [], {"generations": 0, "wall_s": 0.0, "wall_rollouts": 0.0}

    def score(U):
        losses, dt = search.population_losses(cfg.params.names, U, batch, ctx)
        if timing["generations"]:  # the first generation includes the compile
            timing["wall_s"] += dt
            timing["wall_rollouts"] += lam * n
        timing["generations"] += 1
        return losses, dt, lam * n

    def record(U, losses, best):
        trace.append({"rollouts": budget.spent, "best_loss": best[0], "x": best[1].tolist()})

    loss, x = search.search(strategy, score, budget, x0, record)
    out = {"method": method, "budget": budget_rollouts, "spent": budget.spent, "loss": loss, "x": x.tolist(),
           "trace": trace}
    if method == "cma":
        out.update(wall_s=timing["wall_s"], wall_rollouts=timing["wall_rollouts"])
    return out


def cma_search(cfg: TuneConfig, budget_rollouts: float, batch: Cases | None = None,
               ctx: Context | None = None) -> dict:
    """CMA-ES (pycma) in u-space from the base schedule, candidates scored on the full
    training set; stops when the next generation would exceed the rollout budget (host side)."""
    return _search("cma", cfg, budget_rollouts, batch, ctx)


def random_search(cfg: TuneConfig, budget_rollouts: float, batch: Cases | None = None,
                  ctx: Context | None = None) -> dict:
    """Uniform random search in the bounded box (first candidate: the base schedule), in groups
    of `baseline.popsize` (one compiled function with CMA-ES), within the budget (host side)."""
    return _search("random", cfg, budget_rollouts, batch, ctx)


def _at_budget(trace: Sequence[Mapping], b: float):
    ok = [t for t in trace if t["rollouts"] <= b + 1e-9]
    return ok[-1] if ok else None


def compare_rollout_budget(cfg_path: TuneConfig | str | Path, out_dir: str | Path, *, progress: bool = True,
                           measured_factor: float | None = None, log: Callable = print) -> dict:
    """The pre-issue-13 comparison, kept for reference: gradient vs CMA-ES vs random search at
    equal *rollout* budget (a fixed cost factor per gradient step) and selection by training loss
    (host side, impure). `tune compare` runs `race.race` instead (equal device seconds).

    Needs out_dir/history.json from `train` (runs it if absent). Budget = the gradient run's
    steps × batch × grad_rollout_factor rollouts. Each method's best-so-far (by training loss)
    is evaluated on the held-out set (tau = 0, binary survival) at `eval_points` budget
    fractions. Writes compare.json, compare.md and compare.png (held-out survival vs rollouts).
    `measured_factor` (from `bench_grad_step` on the device that ran `train`) is recorded next
    to the configured `baseline.grad_rollout_factor`, which sets the budget.
    """
    cfg = as_config(cfg_path)
    search.require_cma(cfg.source, ("cma",))
    out = Path(out_dir)
    if not (out / "history.json").is_file():
        train(cfg, out, progress=progress, log=log)
    hist = json.loads((out / "history.json").read_text())["history"]
    if cfg.heldout.n < 1:
        raise ConfigError(f"{cfg.source}: 'heldout.n' must be >= 1 for compare")
    budget = len(hist) * cfg.train.batch * cfg.baseline.grad_rollout_factor
    eng = engine(cfg.run.joints)
    fctx = make_context(cfg, specs.forward_spec(cfg, eng.dt), tau=cfg.tau_final)  # the final objective
    train_b = training_set(cfg)
    log(f"compare: budget {budget:g} rollouts ({len(hist)} steps x {cfg.train.batch} x factor "
        f"{cfg.baseline.grad_rollout_factor:g})")
    t0 = time.perf_counter()
    res = {"cma": cma_search(cfg, budget, train_b, fctx), "random": random_search(cfg, budget, train_b, fctx)}
    search_s = time.perf_counter() - t0
    # gradient trace: best-so-far training loss by the rollouts spent when it was evaluated
    # (with an annealed tau: the current iterate, as optimizer.select = "last")
    best, gtrace = np.inf, []
    for r in hist:
        spent = (r["step"] + 1) * cfg.train.batch * cfg.baseline.grad_rollout_factor  # scoring u_k = step k's call
        annealed = cfg.tau_final != cfg.tau  # losses at different tau: follow the iterate ("last")
        if r["loss"] is not None and (annealed or r["loss"] < best):
            best, x = r["loss"], [r["u"][n] for n in cfg.params.names]
        if np.isfinite(best):
            gtrace.append({"rollouts": spent, "best_loss": best, "x": x})
    res["gradient"] = {"method": "gradient", "budget": budget, "spent": budget, "trace": gtrace,
                       "loss": best, "x": gtrace[-1]["x"] if gtrace else None}

    fracs = [(k + 1) / cfg.baseline.eval_points for k in range(cfg.baseline.eval_points)]
    ho = heldout_set(cfg)
    base = cfg.run.params.schedule
    to_sched = lambda x: jax.tree.map(float, apply(from_vector(x, cfg.params), base, cfg.params))
    ev_base = evaluate(cfg, {"base": base}, ho)["base"]["survival"]
    curves: dict[str, list] = {}
    for m in ("gradient", "cma", "random"):
        pts = [{"rollouts": 0.0, "heldout_survival": ev_base, "best_loss": None}]
        for f in fracs:
            t = _at_budget(res[m]["trace"], f * budget)
            if t is None:
                continue
            s = evaluate(cfg, {"x": to_sched(t["x"])}, ho)["x"]["survival"]
            pts.append({"rollouts": f * budget, "heldout_survival": s, "best_loss": t["best_loss"],
                        "params": {n: float(getattr(to_sched(t["x"]), n)) for n in cfg.params.names}})
        curves[m] = pts
    table = [{"method": m, "rollouts": budget, "spent": res[m]["spent"], "best_train_loss": finite_or_none(res[m]["loss"]),
              "heldout_survival": curves[m][-1]["heldout_survival"],
              "params": curves[m][-1].get("params")} for m in ("gradient", "cma", "random")]
    result = {"budget_rollouts": budget, "grad_rollout_factor_used": cfg.baseline.grad_rollout_factor,
              "grad_rollout_factor_measured": measured_factor, "heldout_n": cfg.heldout.n,
              "heldout_survival_base": ev_base, "table": table, "curves": curves, "search_s": search_s}
    write_json(out / "compare.json", result)
    md = ["| method | rollouts spent | best training loss | held-out survival |", "|---|---|---|---|",
          f"| base schedule | 0 | - | {ev_base:.3f} |"]
    fmt = lambda x: "-" if x is None else format(x, ".4g")
    md += [f"| {r['method']} | {r['spent']:g} | {fmt(r['best_train_loss'])} | {r['heldout_survival']:.3f} |"
           for r in table]
    md += ["", f"Budget: {budget:g} rollouts (1 rollout = 1 forward simulation of one training scenario "
               f"over {cfg.duration:g} s; a gradient step over B scenarios = B x {cfg.baseline.grad_rollout_factor:g}"
               + (f"; measured: {measured_factor:.2f}" if measured_factor else "")
               + f"). Held-out: {cfg.heldout.n} scenarios (seed "
               f"{cfg.heldout.seed}), {cfg.heldout.duration:g} s, tau = 0, binary survival."]
    (out / "compare.md").write_text("\n".join(md) + "\n")
    plot_compare(curves, ev_base, out / "compare.png")
    return result
