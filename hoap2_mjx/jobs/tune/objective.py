"""The tuning objective: scenario batches, the objective context, the smooth surrogate loss and
its compiled value-and-grad / population functions.

Pure (jit/vmap/grad-safe): sampling (seeded NumPy, deterministic), `objective`,
`objective_value_and_grad`. Host-side state: `TRACE_COUNT` (trace counter read by the
recompilation checks) and the `functools.cache` of the compiled functions (one per spec).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.sim import cases, metrics, rollout
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.plant.scenario import Scenario
from hoap2_mjx.config.tune import TuneConfig
from hoap2_mjx.jobs.tune.params import apply
from hoap2_mjx.jobs.tune import specs

Array = jax.Array


# =========================================================================== scenarios (pure)


def training_set(cfg: TuneConfig) -> Cases:
    """cfg.train.n cases drawn from the [scenarios] ranges (seed train.seed)."""
    return cases.sample(cfg.scenarios, cfg.train.n, cfg.train.seed)


def heldout_set(cfg: TuneConfig) -> Cases:
    """cfg.heldout.n cases from the same ranges, another seed (heldout.seed): the test split,
    judged once at the end, never used for a choice."""
    return cases.sample(cfg.scenarios, cfg.heldout.n, cfg.heldout.seed)


def validation_set(cfg: TuneConfig) -> Cases:
    """cfg.validation.n cases from the same ranges, a third seed (validation.seed): selects the
    iterate and stops early."""
    return cases.sample(cfg.scenarios, cfg.validation.n, cfg.validation.seed)


# =========================================================================== objective (pure)


@dataclasses.dataclass(frozen=True)
class Context:
    """Everything the objective needs besides u and the batch. A pytree: base params, fall
    criteria, weights and bounds are traced data (changing them does not recompile); the
    rollout spec, the transform and the masking switch are static."""

    base: ControllerParams          # schedule.tau = the training tau
    scenario: Scenario              # the base scenario (cases overwrite their keys)
    fall: metrics.FallCriteria
    weights: dict                   # term -> f32 weight (every metrics.LOSS_TERMS key)
    bounds: dict                    # name -> (lo, hi) f32
    spec: rollout.RolloutSpec
    transform: str = "none"         # φ of each case's cost: "none" | "log1p"
    mask_nonfinite: bool = True
    case_clip_norm: float = 0.0     # > 0: clip each case's gradient norm before the mean


jax.tree_util.register_dataclass(Context, data_fields=["base", "scenario", "fall", "weights", "bounds"],
                                 meta_fields=["spec", "transform", "mask_nonfinite", "case_clip_norm"])


def f32_tree(tree):
    """Every leaf as a float32 array (traced data of the compiled functions)."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)


def training_fall(cfg: TuneConfig) -> metrics.FallCriteria:
    """The fall criteria of the training loss: the base config's, with the blow-up torque bound
    lowered to `[objective] divergence_torque` when that is set. A closed loop that diverges
    doubles its arm torque about every millisecond on the way to the 10⁴ N m blow-up mark, and
    its derivative is amplified rounding by then; frozen at 100 N m (impacts peak below that) the
    case keeps the derivative of what came before (docs/tuning.md: 4 of 5 random schedules of
    tune_viability_cpu consistent with the loss's slope instead of 2). Validation and test
    judge survival with the base config's criteria."""
    tq = cfg.objective.divergence_torque
    return cfg.run.fall if tq <= 0 else dataclasses.replace(cfg.run.fall, blowup_torque=tq)


def make_context(cfg: TuneConfig, spec: rollout.RolloutSpec | None = None, tau: float | None = None,
                 judge: bool = False) -> Context:
    """The objective's context; judge=True: with the base config's fall criteria (survival as
    validation and test judge it), else the training loss's (`training_fall`)."""
    base = cfg.run.params
    sched = dataclasses.replace(base.schedule, tau=cfg.tau if tau is None else tau)
    ob = cfg.objective
    return Context(base=f32_tree(dataclasses.replace(base, schedule=sched)), scenario=f32_tree(cfg.run.scenario),
                   fall=f32_tree(cfg.run.fall if judge else training_fall(cfg)),
                   weights={k: jnp.float32(cfg.weights[k]) for k in metrics.LOSS_TERMS},
                   bounds={n: (jnp.float32(lo), jnp.float32(hi)) for n, lo, hi in cfg.params.entries},
                   spec=spec if spec is not None else specs.train_spec(cfg), transform=ob.transform,
                   mask_nonfinite=ob.mask_nonfinite, case_clip_norm=ob.case_clip_norm)


def engine(joints: str = "held"):
    """The process-wide `Engine` of a joint structure (model, index, mjx.Model, tables; the run
    config's sim.joints). Safe to call first inside a trace: the model is built eagerly (no
    tracer is cached)."""
    from hoap2_mjx.sim.engine import Engine

    with jax.ensure_compile_time_eval():
        return Engine.get(joints)


def scenario_metrics(schedule: GainSchedule, case: Cases, ctx: Context) -> dict:
    """One rollout's metrics with the schedule and this case's values (pure)."""
    eng = engine(ctx.spec.joints)
    p, sc = cases.apply(dataclasses.replace(ctx.base, schedule=schedule), ctx.scenario, case.values)
    return rollout.rollout(eng.mx, eng.idx, eng.tables, p, sc, ctx.fall, ctx.spec)[0]


def weighted_cost(m: Mapping, weights: Mapping) -> Array:
    """Σ_k w_k cost_k per rollout, the fall penalty among the terms (pure)."""
    return sum(weights[k] * m[f"cost_{k}"] for k in metrics.LOSS_TERMS)


def scenario_loss(u: Mapping[str, Array], case: Cases, ctx: Context):
    """ℓ_i = φ(Σ_k w_k cost_k,i) of one case, φ = identity ("none") or log1p -> (ℓ_i, metrics)."""
    m = scenario_metrics(apply(u, ctx.base.schedule, ctx.bounds), case, ctx)
    c = weighted_cost(m, ctx.weights)
    return (jnp.log1p(c) if ctx.transform == "log1p" else c), m


def masked_mean(x: Array, ok: Array) -> Array:
    """Mean of x over ok (NaN when nothing is ok, so the host skips the step)."""
    n = jnp.sum(ok)
    return jnp.where(n > 0, jnp.sum(jnp.where(ok, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def _aux(per: Array, m: Mapping, ok: Array) -> dict:
    return {"survival": jnp.mean(jax.lax.stop_gradient(m["survived"]).astype(jnp.float32)),
            # not fallen within the horizon: the informative rate when the training horizon is
            # too short to settle (survival needs the robot settled at the end, DESIGN §6.6)
            "upright": jnp.mean(~jax.lax.stop_gradient(m["fallen"])).astype(jnp.float32),
            "terms": {k: masked_mean(m[f"cost_{k}"], ok) for k in metrics.LOSS_TERMS},
            "per_scenario": per,
            "masked": jnp.sum(~ok).astype(jnp.int32),
            "diverged": jnp.sum(m["diverged"].astype(jnp.int32))}


def objective(u: Mapping[str, Array], batch: Cases, ctx: Context) -> tuple[Array, dict]:
    """L(u) = mean over the batch of ℓ_i = φ(Σ_k w_k cost_k,i) -> (L, aux)   (pure).

    The cost terms are the smooth surrogate's time integrals (metrics.smooth_terms); φ is the
    identity by default (``[objective] transform``). With ``mask_nonfinite`` (default) a case
    whose ℓ_i is not finite is left out of the mean and counted in aux["masked"]; if all are,
    L = NaN. aux: survival (training-batch survival rate, binary, reported only — never
    differentiated), upright (rate of no fall within the horizon, likewise), terms (means of each
    cost term), per_scenario ℓ (N,), masked, diverged.
    Use `value_and_grad_fn` for the gradient: it also masks cases whose gradient is not finite
    (a where() in front of a NaN rollout does not stop NaN in its backward pass).
    """
    per, m = jax.vmap(scenario_loss, in_axes=(None, 0, None))(u, batch, ctx)
    ok = jnp.isfinite(per) if ctx.mask_nonfinite else jnp.ones(per.shape, bool)
    return masked_mean(per, ok), _aux(per, m, ok)


def objective_value_and_grad(u: Mapping[str, Array], batch: Cases, ctx: Context):
    """((L, aux), ∇_u L) with per-case gradients (vmap of value_and_grad over the batch; the same
    reverse pass as grad of the mean). With mask_nonfinite, a case whose ℓ_i or ∇ℓ_i is not
    finite is left out of both the mean and its gradient (counted in aux["masked"]). With
    case_clip_norm = c > 0, each ∇ℓ_i is scaled to norm ≤ c before the mean (per-case clipping:
    through contact a few chaotic cases carry gradients 10³–10⁶ × the others). aux adds
    case_grad_norm (N,), case_grads (name -> (N,), unclipped) and case_ok (N,) (pure)."""
    vg1 = jax.value_and_grad(scenario_loss, has_aux=True)
    (per, m), g = jax.vmap(vg1, in_axes=(None, 0, None))(u, batch, ctx)
    ok = jnp.isfinite(per)
    for leaf in jax.tree.leaves(g):
        ok = ok & jnp.isfinite(leaf)
    if not ctx.mask_nonfinite:
        ok = jnp.ones(per.shape, bool)
    norms = jnp.sqrt(sum(jnp.square(x) for x in jax.tree.leaves(g)))  # (N,) per-case ‖∇ℓ_i‖
    g_mean = g
    if ctx.case_clip_norm > 0:  # each case's gradient clipped before the mean (one chaotic case
        scale = jnp.minimum(1.0, ctx.case_clip_norm / jnp.maximum(norms, 1e-30))  # cannot dominate)
        g_mean = jax.tree.map(lambda x: jnp.where(ok, x * scale, 0.0), g)
    grads = jax.tree.map(lambda x: masked_mean(x, ok), g_mean)
    aux = _aux(per, m, ok)
    aux["case_grad_norm"] = norms
    # name -> (N,) per-case gradients, unclipped (the blend weighs unbiased samples; masked
    # cases are 0 and flagged by case_ok)
    aux["case_grads"] = jax.tree.map(lambda x: jnp.where(ok, x, 0.0), g)
    aux["case_ok"] = ok
    return (masked_mean(per, ok), aux), grads


# =========================================================================== compiled functions


TRACE_COUNT: dict[str, int] = {}  # name -> times traced (recompilation check; tests read it)


def counted_jit(name: str, spec: rollout.RolloutSpec, fn: Callable) -> Callable:
    """jax.jit(fn) that counts its traces in TRACE_COUNT[f"{name}:{hash(spec)}"] (`traces`)."""
    key = f"{name}:{hash(spec)}"

    def f(*args):
        TRACE_COUNT[key] = TRACE_COUNT.get(key, 0) + 1
        return fn(*args)

    g = jax.jit(f)
    g.trace_key = key  # type: ignore[attr-defined]
    return g


@functools.cache
def value_and_grad_fn(spec: rollout.RolloutSpec) -> Callable:
    """jit(objective_value_and_grad): (u, batch, ctx) -> ((loss, aux), grads). One per spec."""
    return counted_jit("value_and_grad", spec, objective_value_and_grad)


def minibatch(train: Cases, size: int, rng: np.random.Generator) -> Cases:
    """`size` training cases drawn without replacement (in index order), or all of them when
    size >= len(train): the one minibatch draw of training and the race (host side, RNG)."""
    n = len(train)
    return train if size >= n else train.take(np.sort(rng.choice(n, size=size, replace=False)))


@functools.cache
def population_fn(spec: rollout.RolloutSpec) -> Callable:
    """jit(vmap over candidates of objective): (U[λ], batch, ctx) -> (loss[λ], aux[λ])."""
    return jax.jit(jax.vmap(objective, in_axes=(0, None, None)))


def case_losses(U: Mapping[str, Array], batch: Cases, ctx: Context) -> dict:
    """Per-candidate, per-case losses: U name -> (λ, N) (each case its own u) -> dict of (λ, N):
    loss ℓ, survived, fallen, t_fall, costs (term -> (λ, N)) (pure). The one forward function of the zeroth-order estimate
    (u ± σε per case), CMA-ES and random search (U broadcast over the cases)."""
    def one(u, case):
        loss, m = scenario_loss(u, case, ctx)
        return {"loss": loss, "survived": m["survived"], "fallen": m["fallen"], "t_fall": m["t_fall"],
                "costs": {k: m[f"cost_{k}"] for k in metrics.LOSS_TERMS}}

    per_case = jax.vmap(one, in_axes=(0, 0))
    return jax.vmap(per_case, in_axes=(0, None))(U, batch)


@functools.cache
def case_losses_fn(spec: rollout.RolloutSpec) -> Callable:
    """jit(case_losses): (U name -> (λ, N), batch[N], ctx) -> dict of (λ, N). One per spec."""
    return counted_jit("case_losses", spec, case_losses)


def traces(fn) -> int:
    """Times `fn` (a value_and_grad_fn) was traced (host-side counter)."""
    return TRACE_COUNT.get(fn.trace_key, 0)


def cache_size(fn) -> int | None:
    """Entries in `fn`'s jit cache, or None where JAX does not say."""
    try:
        return int(fn._cache_size())
    except Exception:  # noqa: BLE001  (private API; absent in some JAX versions)
        return None
