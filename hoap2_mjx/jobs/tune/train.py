"""The training loop (host side, impure): optax Adam with NaN-step skipping, checkpoints,
parameter selection, validation and held-out evaluation (the files it writes: jobs/tune/files).

Only the jitted optimizer update is pure; everything else touches files, timers, progress bars
or NumPy RNG state.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.sim import batch as chunked, replicas
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.config import ConfigError, load_config
from hoap2_mjx.sim.rollout import RolloutSpec
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.config.tune import TuneConfig, as_config
from hoap2_mjx.jobs.tune.figures import plot_heldout_map, plot_learning_curves
from hoap2_mjx.jobs.tune.estimators import estimate, pool_stats
from hoap2_mjx.jobs.tune.objective import (Context, cache_size, engine, f32_tree, heldout_set, make_context, minibatch, traces,
                                      training_set, validation_set, value_and_grad_fn)
from hoap2_mjx.jobs.tune.files import write_tuned_schedule
from hoap2_mjx.outputs.json_io import write_json
from hoap2_mjx.jobs.tune.params import apply, bounded, init_params
from hoap2_mjx.jobs.tune import specs

CHECKPOINT = "checkpoint.npz"
TUNED = "tuned_schedule.toml"
# the blend's weights pool the per-case statistics of the last this-many steps (their records,
# so a resumed run keeps them) with the other fold of the current batch (estimators.blend)
BLEND_PRIOR_STEPS = 10


# =========================================================================== optimizer


@functools.cache
def _update_fn(lr: float, clip_norm: float):
    import optax

    opt = optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr))

    @jax.jit
    def update(grads, opt_state, u):
        updates, opt_state = opt.update(grads, opt_state, u)
        return optax.apply_updates(u, updates), opt_state

    return opt, update


def make_optimizer(cfg: TuneConfig):
    """optax.chain(clip_by_global_norm(clip_norm), adam(lr)) and its jitted update."""
    return _update_fn(float(cfg.optimizer.lr), float(cfg.optimizer.clip_norm))


# =========================================================================== training (host side, impure)


@dataclasses.dataclass
class TrainState:
    u: dict
    opt_state: Any
    step: int = 0
    nan_skips: int = 0
    rng: np.random.Generator = dataclasses.field(default_factory=np.random.default_rng)
    history: list = dataclasses.field(default_factory=list)
    validation: list = dataclasses.field(default_factory=list)  # {step, survival, u} per validation
    stopped: bool = False  # early stop (validation.patience)


def init_state(cfg: TuneConfig) -> TrainState:
    u = init_params(cfg.run.params.schedule, cfg.params)
    opt, _ = make_optimizer(cfg)
    return TrainState(u=u, opt_state=opt.init(u), rng=np.random.default_rng([cfg.train.seed, 7919]))


def finite_or_none(x) -> float | None:
    """float(x), or None where it is not finite (JSON has no NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _global_norm(tree) -> float:
    return float(np.sqrt(sum(float(np.sum(np.square(np.asarray(x, np.float64)))) for x in jax.tree.leaves(tree))))


def forward_context(cfg: TuneConfig, ctx: Context) -> Context:
    """The zeroth-order context: ctx's data (tau included) on the forward spec (no tape)."""
    return dataclasses.replace(ctx, spec=specs.forward_spec(cfg, engine(cfg.run.joints).dt))


def train_step(cfg: TuneConfig, state: TrainState, batch: Cases, ctx: Context | None = None,
               estimator: str | None = None) -> dict:
    """One Adam step on `batch` (host side, impure: mutates `state`). Returns the history record.

    The gradient comes from `estimators.estimate` (cfg.objective.estimator unless `estimator`).
    A non-finite loss or gradient is detected on the host, the update is skipped (params and
    optimizer state unchanged), `state.nan_skips` is incremented; nothing non-finite is ever
    applied. (`train` checks that the value-and-grad function is not traced again between steps.)
    """
    ctx = ctx if ctx is not None else make_context(cfg)
    t0 = time.perf_counter()
    prior = pool_stats([r.get("blend_stats") for r in state.history[-BLEND_PRIOR_STEPS:]])
    loss, aux, grads, info = estimate(cfg, state.u, batch, ctx, forward_context(cfg, ctx), state.rng, estimator,
                                      prior=prior)
    wall = time.perf_counter() - t0
    gnorm = _global_norm(grads)
    finite = math.isfinite(gnorm) and math.isfinite(float(loss))
    u_before = {n: float(v) for n, v in state.u.items()}
    prev = state.history[-1] if state.history else {"rollouts": 0.0, "device_s": 0.0}
    fo = info["estimator"] in ("first_order", "blend")
    rollouts = len(batch) * cfg.baseline.grad_rollout_factor * fo + (info["rollouts"] - len(batch) * fo)
    if finite:
        _, update = make_optimizer(cfg)
        state.u, state.opt_state = update(grads, state.opt_state, state.u)
    else:
        state.nan_skips += 1
    rec = {"step": state.step, "loss": finite_or_none(loss), "grad_norm": finite_or_none(gnorm),
           "train_survival": float(aux["survival"]), "train_upright": float(aux["upright"]),
           "tau": float(ctx.base.schedule.tau),
           "skipped": not finite,
           "diverged": int(aux["diverged"]), "masked": int(aux["masked"]),
           "case_grad_norm": [finite_or_none(x) for x in np.asarray(aux["case_grad_norm"])],
           "terms": {k: finite_or_none(v) for k, v in aux["terms"].items()},
           "u": u_before, "params": {n: float(v) for n, v in bounded(u_before, cfg.params).items()},
           "grad": {n: finite_or_none(g) for n, g in grads.items()}, "wall_s": wall,
           "estimator": info["estimator"], "step_device_s": info["device_s"],
           "device_s": prev.get("device_s", 0.0) + info["device_s"],
           "rollouts": prev.get("rollouts", 0.0) + rollouts,
           **{k: info[k] for k in ("w_fo", "var_fo", "var_zo", "cov", "mean_fo", "mean_zo", "zo_masked", "blend_stats")
              if k in info}}
    state.step += 1
    state.history.append(rec)
    return rec


def save_checkpoint(path: str | Path, state: TrainState, cfg: TuneConfig) -> Path:
    """params + optax state + step + rng + history + nan count, written atomically (tmp + rename)."""
    path = Path(path)
    arrays = {f"u__{n}": np.asarray(state.u[n]) for n in cfg.params.names}
    for i, leaf in enumerate(jax.tree.leaves(state.opt_state)):
        arrays[f"opt__{i}"] = np.asarray(leaf)
    meta = {"step": state.step, "nan_skips": state.nan_skips, "rng": state.rng.bit_generator.state,
            "history": state.history, "digest": cfg.digest(), "names": list(cfg.params.names),
            "validation": state.validation, "stopped": state.stopped}
    arrays["meta"] = np.asarray(json.dumps(meta))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, cfg: TuneConfig) -> TrainState:
    """Inverse of save_checkpoint (the optax state's structure comes from the config)."""
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta["digest"] != cfg.digest() or meta["names"] != list(cfg.params.names):
            raise ConfigError(f"{path}: checkpoint was written for a different tune config "
                              "(scenarios, weights, params, optimizer or base changed); start afresh "
                              "without --resume")
        template = init_state(cfg)
        u = {n: jnp.asarray(z[f"u__{n}"]) for n in cfg.params.names}
        leaves, treedef = jax.tree.flatten(template.opt_state)
        opt_leaves = [jnp.asarray(z[f"opt__{i}"], dtype=np.asarray(l).dtype) for i, l in enumerate(leaves)]
    rng = np.random.default_rng()
    rng.bit_generator.state = meta["rng"]
    return TrainState(u=u, opt_state=jax.tree.unflatten(treedef, opt_leaves), step=int(meta["step"]),
                      nan_skips=int(meta["nan_skips"]), rng=rng, history=list(meta["history"]),
                      validation=list(meta.get("validation", [])), stopped=bool(meta.get("stopped", False)))


def select_params(cfg: TuneConfig, state: TrainState) -> tuple[dict, int]:
    """(u, step) of the result: the best validation survival ("validation": tau = 0, binary, on
    the validation split; ties -> the earliest iterate), the best training loss seen ("best") or
    the last iterate. The test split never enters.

    "best" compares the loss recorded at each iterate (with minibatches: a noisy estimate); the
    final iterate u_K has no recorded loss and is chosen only by "last".
    """
    if cfg.optimizer.select == "validation":
        if not state.validation:
            return state.u, state.step
        top = max(state.validation, key=lambda r: (r["survival"], -r["step"]))
        return {n: jnp.float32(v) for n, v in top["u"].items()}, top["step"]
    if cfg.optimizer.select == "last" or not state.history:
        return state.u, state.step
    ok = [r for r in state.history if r["loss"] is not None]
    if not ok:
        return state.u, state.step
    best = min(ok, key=lambda r: r["loss"])
    return {n: jnp.float32(v) for n, v in best["u"].items()}, best["step"]


# --------------------------------------------------------------------------- held-out evaluation


def evaluate(cfg: TuneConfig, schedules: Mapping[str, GainSchedule], batch: Cases,
             spec: RolloutSpec | None = None) -> dict:
    """Survival of each schedule on the cases at tau = 0 (host side).

    Each case runs R = cfg.perturb.replicas times under the replica perturbations of [perturb]
    (`sim.replicas`; keyed by the case's index, so every schedule meets the same perturbed
    rollouts: a paired comparison), through the shared padded chunk evaluator (the sweep's
    compiled forward rollout), spec = specs.heldout_spec(cfg) by default. Returns name ->
    {survival: the mean of the cases' survival probabilities, probability[N] (k/R), survived[N·R]
    (case-major), cause, t_fall, ...}; with R = 1 and no perturbation probability is the
    binary survival of each case.
    """
    eng = engine(cfg.run.joints)
    run = chunked.evaluator(dataclasses.replace(spec or specs.heldout_spec(cfg, eng.dt), outputs="survival"), f32_tree(cfg.run.fall), eng)
    n = len(batch)
    out = {}
    for name, sched in schedules.items():
        sched = dataclasses.replace(jax.tree.map(float, sched), tau=0.0)
        params = dataclasses.replace(cfg.run.params, schedule=sched)
        rows, case_id, _ = replicas.expand(batch, params, cfg.run.scenario, cfg.perturb)
        m = chunked.evaluate(run, lambda ids: rows.take(ids).inputs(params, cfg.run.scenario), len(rows),
                             min(cfg.heldout.chunk, len(rows)))
        _, p, _, _ = replicas.case_probability(m["survived"], case_id, n)
        out[name] = {"survival": float(np.mean(p)), "probability": p.tolist(), "replicas": cfg.perturb.replicas,
                     "survived": m["survived"].tolist(),
                     "cause": m["cause"].tolist(), "t_fall": m["t_fall"].tolist(),
                     "peak_lC": m["peak_lC"].tolist(), "impact_speed": m["impact_speed"].tolist(),
                     "schedule": {k: float(v) for k, v in dataclasses.asdict(sched).items()}}
    return out


# --------------------------------------------------------------------------- validation


def validate(cfg: TuneConfig, state: TrainState, val: Cases) -> dict:
    """Binary survival of the current iterate on the validation split (tau = 0, validation
    duration), appended to state.validation (host side, impure). Validated once per step."""
    if state.validation and state.validation[-1]["step"] == state.step:
        return state.validation[-1]
    sched = apply(state.u, cfg.run.params.schedule, cfg.params)
    t0 = time.perf_counter()
    ev = evaluate(cfg, {"it": sched}, val, spec=specs.validation_spec(cfg, engine(cfg.run.joints).dt))["it"]
    rec = {"step": state.step, "survival": ev["survival"], "u": {n: float(v) for n, v in state.u.items()},
           "wall_s": time.perf_counter() - t0}
    state.validation.append(rec)
    return rec


def early_stop(cfg: TuneConfig, state: TrainState) -> bool:
    """True after validation.patience validations without a gain over the best before them."""
    k = cfg.validation.patience
    if k <= 0 or len(state.validation) <= k:
        return False
    best_before = max(r["survival"] for r in state.validation[:-k])
    return all(r["survival"] <= best_before for r in state.validation[-k:])


# --------------------------------------------------------------------------- train


def train(cfg_path: TuneConfig | str | Path, out_dir: str | Path, resume: bool = False, *,
          progress: bool = True, max_new_steps: int | None = None, log: Callable = print) -> dict:
    """Tune the schedule (host-side loop, impure). Returns a summary dict.

    Writes to out_dir: checkpoint.npz (every `checkpoint.every` steps and at the end; atomic),
    history.json, learning_curves.png, tuned_schedule.toml (a run config `load_config` accepts),
    heldout.json + heldout_map.png (survival before/after at tau = 0 on n_heldout scenarios drawn with another
    seed), summary.json. `resume=True` continues from out_dir/checkpoint.npz if it exists.
    `max_new_steps` stops after that many steps of this call without the final outputs (an
    interruption, for tests).
    """
    from tqdm import tqdm

    cfg = as_config(cfg_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ck = out / CHECKPOINT
    eng = engine(cfg.run.joints)
    ctx = make_context(cfg, specs.train_spec(cfg, eng.dt))
    train_b = training_set(cfg)
    resumed_from = None
    if resume and ck.is_file():
        state = load_checkpoint(ck, cfg)
        resumed_from = state.step
        log(f"tune: resuming from {ck} at step {state.step}")
    else:
        state = init_state(cfg)
    vg = value_and_grad_fn(ctx.spec)
    traces0 = traces(vg)
    t_start = time.perf_counter()
    compile_s = None
    bar = tqdm(total=cfg.optimizer.steps, initial=min(state.step, cfg.optimizer.steps), unit="step", disable=not progress,
               desc=f"tune {cfg.name}")
    new = 0
    val = validation_set(cfg) if cfg.validation.n > 0 else None
    try:
        while (state.step < cfg.optimizer.steps and not state.stopped
               and (max_new_steps is None or new < max_new_steps)):
            if val is not None and state.step % cfg.validation.every == 0:
                validate(cfg, state, val)
                if early_stop(cfg, state):
                    state.stopped = True
                    log(f"tune: early stop at step {state.step} (validation.patience {cfg.validation.patience})")
                    break
            t0 = time.perf_counter()
            if cfg.tau_final != cfg.tau:  # annealed gate temperature: new data, same compile
                ctx = make_context(cfg, ctx.spec, tau=cfg.tau_at(state.step))
            rec = train_step(cfg, state, minibatch(train_b, cfg.train.batch, state.rng), ctx)
            if compile_s is None:
                compile_s = time.perf_counter() - t0
                traces1, cache1 = traces(vg), cache_size(vg)
            elif traces(vg) != traces1:
                raise RuntimeError("tune: the value-and-grad function was recompiled between steps")
            new += 1
            bar.update(1)
            nan = float("nan")
            bar.set_postfix(loss=f"{rec['loss'] if rec['loss'] is not None else nan:.4g}",
                            surv=f"{rec['train_survival']:.2f}", up=f"{rec['train_upright']:.2f}",
                            gnorm=f"{rec['grad_norm'] if rec['grad_norm'] is not None else nan:.3g}",
                            skipped=state.nan_skips, masked=rec["masked"])
            if cfg.checkpoint.every and state.step % cfg.checkpoint.every == 0:
                save_checkpoint(ck, state, cfg)
    finally:
        bar.close()
    if new > 1:  # no recompilation across steps (also checked after every step above)
        assert traces(vg) == traces1, "value_and_grad recompiled across steps"
        c = cache_size(vg)
        assert c is None or cache1 is None or c == cache1, "value_and_grad recompiled across steps"
    done = state.step >= cfg.optimizer.steps or state.stopped
    if val is not None and done:
        validate(cfg, state, val)  # the final iterate u_K
    save_checkpoint(ck, state, cfg)
    summary = {"name": cfg.name, "out_dir": str(out), "steps": state.step, "new_steps": new,
               "resumed_from": resumed_from, "nan_skips": state.nan_skips,
               "first_call_s": compile_s, "wall_s": time.perf_counter() - t_start,
               "traces": traces(vg) - traces0, "checkpoint": str(ck)}
    if not done:
        summary["interrupted"] = True
        return summary

    u_sel, step_sel = select_params(cfg, state)
    write_json(out / "history.json", {"config": cfg.raw, "digest": cfg.digest(),
                                       "grad_rollout_factor": cfg.baseline.grad_rollout_factor,
                                       "nan_skips": state.nan_skips, "history": state.history,
                                       "validation": state.validation, "stopped": state.stopped,
                                       "final_u": {n: float(v) for n, v in state.u.items()},
                                       "selected": {"step": step_sel, "rule": cfg.optimizer.select,
                                                    "u": {n: float(v) for n, v in u_sel.items()}}})
    if state.history:
        plot_learning_curves(state.history, out / "learning_curves.png")
    write_tuned_schedule(out / TUNED, cfg, u_sel, note=f" (step {step_sel}, rule {cfg.optimizer.select})")
    tuned = load_config(out / TUNED).params.schedule
    summary.update(tuned_schedule=str(out / TUNED),
                   tuned={n: float(getattr(tuned, n)) for n in cfg.params.names},
                   selected_step=step_sel, select_rule=cfg.optimizer.select,
                   validation_survival={r["step"]: r["survival"] for r in state.validation},
                   final_loss=state.history[-1]["loss"] if state.history else None)
    if cfg.heldout.n > 0:
        t0 = time.perf_counter()
        ho = heldout_set(cfg)
        ev = evaluate(cfg, {"before": cfg.run.params.schedule, "after": tuned}, ho)
        heldout = {
            "n": cfg.heldout.n, "seed": cfg.heldout.seed, "duration_s": cfg.heldout.duration, "tau": 0.0,
            "criterion": "binary survival (metrics.FallCriteria, DESIGN §6.6)",
            "fall": dataclasses.asdict(cfg.run.fall), "scenarios": ho.to_dict(),
            "before": {"label": f"base schedule ({cfg.base})", **ev["before"]},
            "after": {"label": f"tuned ({TUNED})", **ev["after"]}}
        write_json(out / "heldout.json", heldout)
        plot_heldout_map(heldout, out / "heldout_map.png")
        summary.update(heldout_survival_before=ev["before"]["survival"],
                       heldout_survival_after=ev["after"]["survival"], heldout_s=time.perf_counter() - t0)
        log(f"tune: held-out survival {ev['before']['survival']:.3f} (base) -> "
            f"{ev['after']['survival']:.3f} (tuned) on {cfg.heldout.n} scenarios")
    else:
        write_json(out / "heldout.json", {"n": 0, "skipped": "heldout.n = 0"})
    from hoap2_mjx.sim.engine import provenance

    summary["run_config"] = cfg.run.to_dict()  # the base run with its options (solver, ...)
    summary["provenance"] = provenance()
    write_json(out / "summary.json", summary)
    return summary
