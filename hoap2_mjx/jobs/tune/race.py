"""The fair race (host side, impure: timers, files, NumPy RNG): every method gets the same DEVICE
SECONDS of compiled training calls on the same card, selects its result on the validation split
and is judged once on the test split.

Methods ([race] methods): "gradient" (Adam on the first-order estimate), "blend" (Adam on the
cross-fitted minimum-variance blend of first- and zeroth-order estimates, `estimators`), "cma" (CMA-ES,
pycma, in u), "random" (uniform in the bounded box, first candidate the base schedule),
"cma_gradient" (CMA-ES for race.cma_share of the budget, then Adam from CMA's best on the blend
if objective.estimator = "blend", else on the first-order estimate). "gradient" clips each
case's gradient to objective.case_clip_norm (the pre-issue-13 recipe); the blend does not clip
(its weights are the answer to chaotic cases: the race shows whether clipping is still needed). Each call of every method scores `train.batch` cases drawn (per call, seeded)
from the training split, so every method runs the same compiled shapes: one value-and-grad
(B cases) and one forward `case_losses` (λ × B, λ = baseline.popsize = 2 objective.n_pairs).

Budget: `race.budget_s` seconds of wall clock of the compiled training calls, blocked until
ready, after one warm-up call of each compiled function (compile time excluded and reported
apart). A run stops before a call that its previous call's time says would overrun. Validation
(tau = 0, binary survival on the validation split) runs at race.eval_points equal fractions of
the budget, is not charged to it and is the same for every method; the run's result is the
validated candidate with the highest validation survival (ties: the earliest). The test split
is evaluated only after the run's selection is final (and, for the figure, for each selection
so far; those numbers never feed back). Results are written per method × seed as they finish
(race/<method>_s<seed>.json) and skipped on a rerun: a cut device call resumes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from hoap2_mjx.config import ConfigError
from hoap2_mjx.config.tune import TuneConfig, as_config
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.jobs.tune.estimators import estimate, pool_stats
from hoap2_mjx.jobs.tune.figures import plot_race
from hoap2_mjx.jobs.tune import search
from hoap2_mjx.jobs.tune.objective import (engine, heldout_set, make_context, minibatch, training_set,
                                           validation_set, value_and_grad_fn)
from hoap2_mjx.jobs.tune.params import apply, from_vector, init_params, to_vector
from hoap2_mjx.jobs.tune.files import write_tuned_schedule
from hoap2_mjx.outputs.json_io import write_json
from hoap2_mjx.jobs.tune.train import BLEND_PRIOR_STEPS, evaluate, finite_or_none, forward_context, make_optimizer
from hoap2_mjx.jobs.tune import specs

RACE_DIR = "race"


# how a run's result is selected (recorded; a kept result must match): the validation argmax over
# the start and the budget marks, earliest on ties
SELECTION = "validation_argmax_with_start"


def wilson(k: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate k/n (95 % for z = 1.96): binomial for an integer k; for
    k = Σ P_i of n scenarios' survival probabilities, the interval over scenarios."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


class _Run:
    """One method × seed: training calls on the clock, validations at budget fractions."""

    def __init__(self, cfg: TuneConfig, method: str, seed: int, ctx, fctx, train_b: Cases, val: Cases, log,
                 memo: dict | None = None):
        self.cfg, self.method, self.seed, self.ctx, self.fctx = cfg, method, seed, ctx, fctx
        self.train_b, self.val, self.log = train_b, val, log
        self.memo = {} if memo is None else memo  # validation of the start, shared by the runs
        self.rng = np.random.default_rng([cfg.baseline.seed, seed, list(cfg.race.methods).index(method)])
        self.clock = search.DeviceSeconds(cfg.race.budget_s)
        self.marks = [cfg.race.budget_s * (k + 1) / cfg.race.eval_points for k in range(cfg.race.eval_points)]
        self.validation: list[dict] = []
        self.trace: list[dict] = []
        self.x0 = to_vector(init_params(cfg.run.params.schedule, cfg.params), cfg.params)

    def batch(self) -> Cases:
        return minibatch(self.train_b, self.cfg.train.batch, self.rng)

    def schedule(self, x):
        return jax.tree.map(float, apply(from_vector(x, self.cfg.params), self.cfg.run.params.schedule,
                                         self.cfg.params))

    def checkpoint(self, x, final: bool = False):
        """Validate the current candidate at each budget mark passed (and at the end)."""
        while self.marks and (self.clock.spent >= self.marks[0] - 1e-9 or final):
            mark = self.marks.pop(0)
            surv = evaluate(self.cfg, {"c": self.schedule(x)}, self.val,
                            spec=specs.validation_spec(self.cfg, engine(self.cfg.run.joints).dt))["c"]["survival"]
            self.validation.append({"mark_s": mark, "spent_s": self.clock.spent, "calls": self.clock.calls,
                                    "survival": surv, "x": [float(v) for v in x]})
            if not final:
                break

    def start_record(self) -> dict:
        """The starting schedule as a validation candidate (mark 0, nothing spent): a run never
        selects a schedule that validates worse than the one it started from, and keeps the
        start on ties (as `train` validates step 0). Validated once for all runs (memo)."""
        if "start" not in self.memo:
            self.memo["start"] = evaluate(self.cfg, {"c": self.schedule(self.x0)}, self.val,
                                          spec=specs.validation_spec(self.cfg, engine(self.cfg.run.joints).dt))["c"]["survival"]
        return {"mark_s": 0.0, "spent_s": 0.0, "calls": 0, "survival": self.memo["start"],
                "x": [float(v) for v in self.x0]}

    # ---------------------------------------------------------------- methods

    def gradient(self, estimator: str, x0=None, clip: float = 0.0):
        cfg = self.cfg
        u = from_vector(self.x0 if x0 is None else x0, cfg.params)
        opt, update = make_optimizer(cfg)
        opt_state = opt.init(u)
        stats = []  # the blend's per-case statistics of this run's steps (its weights' prior)
        while self.clock.fits():
            loss, aux, grads, info = estimate(cfg, u, self.batch(), self.ctx, self.fctx, self.rng, estimator,
                                              clip=clip, prior=pool_stats(stats[-BLEND_PRIOR_STEPS:]))
            stats.append(info.get("blend_stats"))
            self.clock.add(info["device_s"], info["rollouts"])
            gn = math.sqrt(sum(float(g) ** 2 for g in grads.values()))
            x = to_vector(u, cfg.params)
            self.trace.append({"spent_s": self.clock.spent, "loss": finite_or_none(loss), "grad_norm": finite_or_none(gn),
                               "w_fo": info.get("w_fo")})
            if math.isfinite(gn) and loss is not None and math.isfinite(float(loss)):
                u, opt_state = update(grads, opt_state, u)
            self.checkpoint(x)  # the iterate the call scored
        return to_vector(u, cfg.params)

    def _search(self, strategy, checkpoint_x):
        """search.search on the clock, each generation scored on a fresh minibatch; after each
        generation the best-so-far loss is traced and checkpoint_x(best) validated."""
        cfg = self.cfg

        def score(U):
            loss, dt = search.population_losses(cfg.params.names, U, self.batch(), self.fctx)
            return loss, dt, U.shape[0] * cfg.train.batch

        def record(U, losses, best):  # best on its minibatch (a noisy, same-for-all criterion)
            self.trace.append({"spent_s": self.clock.spent, "loss": finite_or_none(best[0])})
            self.checkpoint(checkpoint_x(best))

        return search.search(strategy, score, self.clock, self.x0, record)

    def cma(self, share: float = 1.0):
        cfg = self.cfg
        es = search.cma_strategy(self.x0, cfg.baseline.sigma0, cfg.baseline.popsize,
                                 cfg.baseline.seed + 1 + 1000 * self.seed)
        budget = self.clock.budget
        self.clock.budget = budget * share
        _, x = self._search(es, lambda best: es.favorite if share < 1.0 else best[1])
        self.clock.budget = budget
        return es.favorite if share < 1.0 else x

    def random(self):
        return self._search(search.random_strategy(self.x0, self.cfg.baseline.popsize, self.rng),
                            lambda best: best[1])[1]

    def run(self) -> dict:
        m, cfg = self.method, self.cfg
        t0 = time.perf_counter()
        self.validation.append(self.start_record())
        if m == "gradient":  # plain first order, per-case clipping as configured (objective.case_clip_norm)
            x = self.gradient("first_order", clip=cfg.objective.case_clip_norm)
        elif m == "blend":
            x = self.gradient("blend")
        elif m == "cma":
            x = self.cma()
        elif m == "random":
            x = self.random()
        elif m == "cma_gradient":
            x = self.cma(cfg.race.cma_share)
            est = "blend" if cfg.objective.estimator == "blend" else "first_order"
            x = self.gradient(est, x0=x, clip=0.0 if est == "blend" else cfg.objective.case_clip_norm)
        else:
            raise ConfigError(f"race: unknown method {m!r}")
        self.checkpoint(x, final=True)
        sel = max(self.validation, key=lambda r: (r["survival"], -r["spent_s"]))
        return {"method": m, "seed": self.seed, "budget_s": cfg.race.budget_s, "spent_s": self.clock.spent,
                "calls": self.clock.calls, "rollouts": self.clock.rollouts, "wall_s": time.perf_counter() - t0,
                "trace": self.trace, "validation": self.validation, "selected": sel,
                "params": {n: float(getattr(self.schedule(sel["x"]), n)) for n in cfg.params.names}}


def _warm(cfg, ctx, fctx, train_b: Cases, val: Cases, test: Cases, methods, log) -> dict:
    """One call of each compiled function the race uses (compile excluded from every budget)."""
    out = {}
    b = train_b.take(np.arange(min(cfg.train.batch, len(train_b))))
    u = init_params(cfg.run.params.schedule, cfg.params)
    x0 = to_vector(u, cfg.params)
    if {"gradient", "blend", "cma_gradient"} & set(methods):
        t0 = time.perf_counter()
        jax.block_until_ready(value_and_grad_fn(ctx.spec)(u, b, ctx))
        out["value_and_grad_s"] = time.perf_counter() - t0
    if {"blend", "cma", "random", "cma_gradient"} & set(methods) or cfg.objective.estimator != "first_order":
        t0 = time.perf_counter()
        search.population_losses(cfg.params.names, np.repeat(x0[None], cfg.baseline.popsize, 0), b, fctx)
        out["case_losses_s"] = time.perf_counter() - t0
    sched = cfg.run.params.schedule
    for name, cs in (("validation", val), ("test", test)):
        t0 = time.perf_counter()
        out[f"{name}_base_survival"] = evaluate(cfg, {"b": sched}, cs, spec=specs.validation_spec(cfg, engine(cfg.run.joints).dt)
                                                if name == "validation" else None)["b"]["survival"]
        out[f"{name}_first_s"] = time.perf_counter() - t0
    log(f"race: warm-up (compile + first calls) {json.dumps({k: round(v, 3) for k, v in out.items()})}")
    return out


def race(cfg_path: TuneConfig | str | Path, out_dir: str | Path, *, measured_factor: float | None = None,
         log: Callable = print) -> dict:
    """Run the race (host side, impure): every [race] method × seed at race.budget_s device
    seconds, selection on the validation split, one test judgement per run. Writes
    race/<method>_s<seed>.json as runs finish (kept on a rerun), compare.json, compare.md (table
    with Wilson 95 % intervals), compare.png (test survival vs device seconds, mean and range over
    seeds) and tuned_<method>.toml (the method's validation-best run, a run config)."""
    cfg = as_config(cfg_path)
    if cfg.heldout.n < 1 or cfg.validation.n < 1:
        raise ConfigError(f"{cfg.source}: the race needs 'validation.n' >= 1 and 'heldout.n' >= 1")
    search.require_cma(cfg.source, cfg.race.methods)
    if "blend" in cfg.race.methods and 2 * cfg.objective.n_pairs != cfg.baseline.popsize:
        log(f"race: note: 2 n_pairs = {2 * cfg.objective.n_pairs} != popsize {cfg.baseline.popsize}: "
            "the zeroth-order and population calls compile separately")
    out = Path(out_dir)
    (out / RACE_DIR).mkdir(parents=True, exist_ok=True)
    eng = engine(cfg.run.joints)
    # one compiled value-and-grad for every method: per-case clipping, where a method uses it, on the host
    ctx = dataclasses.replace(make_context(cfg, specs.train_spec(cfg, eng.dt)), case_clip_norm=0.0)
    fctx = forward_context(cfg, ctx)
    train_b, val, test = training_set(cfg), validation_set(cfg), heldout_set(cfg)
    dev = jax.devices()[0]
    device = f"{dev.platform}:{dev.device_kind}"
    warm = None
    test_cache: dict[tuple, float] = {}
    start_memo: dict = {}

    def judge(x) -> dict:
        """Test survival of a selected candidate (memoised; never read by any selection)."""
        key = tuple(np.round(np.asarray(x, float), 7))
        if key not in test_cache:
            sched = jax.tree.map(float, apply(from_vector(x, cfg.params), cfg.run.params.schedule, cfg.params))
            ev = evaluate(cfg, {"t": sched}, test)["t"]
            test_cache[key] = ev["survival"]
        return test_cache[key]

    results = []
    for method in cfg.race.methods:
        for seed in range(cfg.race.seeds):
            path = out / RACE_DIR / f"{method}_s{seed}.json"
            if path.is_file():
                rec = json.loads(path.read_text())
                if (rec.get("digest") == cfg.digest() and rec.get("budget_s") == cfg.race.budget_s
                        and rec.get("selection") == SELECTION):
                    log(f"race: {method} seed {seed}: kept {path}")
                    results.append(rec)
                    continue
            if warm is None:
                warm = _warm(cfg, ctx, fctx, train_b, val, test, cfg.race.methods, log)
            rec = _Run(cfg, method, seed, ctx, fctx, train_b, val, log, start_memo).run()
            # the selection is final: now (and only now) the test split judges it
            s = judge(rec["selected"]["x"])
            # k = Σ_i P_i over the test scenarios (an integer count with R = 1): the Wilson interval
            # of n = scenarios, not rollouts, since the R replicas of a scenario are not independent
            # draws of the distribution (conservative: Var P_i <= p(1 − p))
            k = s * len(test)
            rec["test"] = {"survival": s, "k": k, "n": len(test), "replicas": cfg.perturb.replicas,
                           "wilson95": wilson(k, len(test))}
            seen, curve = -1.0, []
            for i, v in enumerate(rec["validation"]):  # test of the selection-so-far at each mark
                sel = max(rec["validation"][:i + 1], key=lambda r: (r["survival"], -r["spent_s"]))
                curve.append({"mark_s": v["mark_s"], "spent_s": v["spent_s"], "test_survival": judge(sel["x"])})
            rec["curve"] = curve
            rec.update(digest=cfg.digest(), device=device, selection=SELECTION)
            write_json(path, rec)
            log(f"race: {method} seed {seed}: {rec['calls']} calls, {rec['spent_s']:.1f} device s, "
                f"validation {rec['selected']['survival']:.3f}, test {s:.3f}")
            results.append(rec)
    base = judge(to_vector(init_params(cfg.run.params.schedule, cfg.params), cfg.params))
    table = []
    for method in cfg.race.methods:
        runs = [r for r in results if r["method"] == method]
        s = np.asarray([r["test"]["survival"] for r in runs])
        k, n = sum(r["test"]["k"] for r in runs), sum(r["test"]["n"] for r in runs)
        best = max(runs, key=lambda r: (r["selected"]["survival"], -r["seed"]))  # by validation
        write_tuned_schedule(out / f"tuned_{method}.toml", cfg, from_vector(best["selected"]["x"], cfg.params),
                             note=f" (race: {method}, seed {best['seed']}, the validation-best of "
                                  f"{len(runs)} seeds)")
        table.append({"method": method, "seeds": len(runs), "test_mean": float(s.mean()), "test_std": float(s.std()),
                      "test_min": float(s.min()), "test_max": float(s.max()),
                      "test_pooled_wilson95": wilson(k, n), "test_per_seed": s.tolist(),
                      "per_seed_wilson95": [r["test"]["wilson95"] for r in runs],
                      "validation_mean": float(np.mean([r["selected"]["survival"] for r in runs])),
                      "spent_s_mean": float(np.mean([r["spent_s"] for r in runs])),
                      "calls_mean": float(np.mean([r["calls"] for r in runs])),
                      "rollouts_mean": float(np.mean([r["rollouts"] for r in runs])),
                      "shipped": {"seed": best["seed"], "file": f"tuned_{method}.toml", "params": best["params"]}})
    kb = base * len(test)
    res = {"device": device, "budget_s": cfg.race.budget_s, "test_n": len(test), "validation_n": len(val),
           "train_batch": cfg.train.batch, "train_n": len(train_b), "test_base": base,
           "test_base_wilson95": wilson(kb, len(test)), "warm_up": warm, "table": table,
           "grad_rollout_factor_measured": measured_factor, "runs": [f"{r['method']}_s{r['seed']}" for r in results]}
    write_json(out / "compare.json", res)
    md = [f"Device: {device}. Budget: {cfg.race.budget_s:g} device seconds of compiled training calls per run "
          f"(compile excluded), {cfg.race.seeds} seeds per method; calls score {cfg.train.batch} of "
          f"{len(train_b)} training scenarios; selection by validation ({len(val)} scenarios, tau = 0, "
          f"binary survival); test: {len(test)} held-out scenarios, judged once per run.", "",
          "| method | test survival, mean over seeds (min-max) | pooled Wilson 95 % | validation (selected) | calls | rollouts | device s |",
          "|---|---|---|---|---|---|---|",
          f"| base schedule | {base:.3f} | {wilson(kb, len(test))[0]:.3f}-{wilson(kb, len(test))[1]:.3f} | - | 0 | 0 | 0 |"]
    for r in table:
        lo, hi = r["test_pooled_wilson95"]
        md.append(f"| {r['method']} | {r['test_mean']:.3f} ({r['test_min']:.3f}-{r['test_max']:.3f}) | {lo:.3f}-{hi:.3f} "
                  f"| {r['validation_mean']:.3f} | {r['calls_mean']:.1f} | {r['rollouts_mean']:.0f} | {r['spent_s_mean']:.1f} |")
    (out / "compare.md").write_text("\n".join(md) + "\n")
    plot_race(results, base, out / "compare.png", title=f"{device}, {len(test)} test scenarios")
    return res
