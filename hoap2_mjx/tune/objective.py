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

from hoap2_mjx import metrics as Mt
from hoap2_mjx import rollout as R
from hoap2_mjx import scenario as S
from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.tune.config import _SCEN_KEYS, TuneConfig
from hoap2_mjx.tune.params import apply

Array = jax.Array


# =========================================================================== scenarios (pure)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """A batch of training/held-out cases: a Scenario of (N,) arrays and the swing descent (N,)."""

    scenario: S.Scenario
    descent: Array

    def __len__(self) -> int:
        return int(np.shape(self.descent)[0])

    def take(self, ids) -> "Batch":
        return jax.tree.map(lambda x: x[np.asarray(ids)], self)


def sample_scenarios(cfg: TuneConfig, n: int, seed: int) -> Batch:
    """n cases drawn uniformly from the config's ranges (other fields: the base scenario)."""
    rng = np.random.default_rng(seed)
    draw = {k: rng.uniform(*getattr(cfg, k), size=n) for k in _SCEN_KEYS}
    base = cfg.run.scenario
    fields = {f.name: np.full(n, getattr(base, f.name)) for f in dataclasses.fields(S.Scenario)}
    fields.update({k: draw[k] for k in ("obstacle_height", "obstacle_offset", "friction")})
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Batch(scenario=S.Scenario(**{k: f32(v) for k, v in fields.items()}), descent=f32(draw["descent"]))


def training_set(cfg: TuneConfig) -> Batch:
    return sample_scenarios(cfg, cfg.n_train, cfg.seed_train)


def heldout_set(cfg: TuneConfig) -> Batch:
    return sample_scenarios(cfg, cfg.n_heldout, cfg.seed_heldout)


def batch_to_dict(b: Batch) -> dict:
    return {"obstacle_height": np.asarray(b.scenario.obstacle_height).tolist(),
            "obstacle_offset": np.asarray(b.scenario.obstacle_offset).tolist(),
            "friction": np.asarray(b.scenario.friction).tolist(),
            "descent": np.asarray(b.descent).tolist()}


# =========================================================================== objective (pure)


@dataclasses.dataclass(frozen=True)
class Context:
    """Everything the objective needs besides u and the batch. A pytree: base params, fall
    criteria, weights and bounds are traced data (changing them does not recompile); the
    rollout spec, the transform and the masking switch are static."""

    base: ControllerParams          # schedule.tau = the training tau
    fall: Mt.FallCriteria
    weights: dict                   # term -> f32 weight (every SMOOTH_TERMS key)
    bounds: dict                    # name -> (lo, hi) f32
    spec: R.RolloutSpec
    transform: str = "none"         # φ of each case's cost: "none" | "log1p"
    mask_nonfinite: bool = True
    case_clip_norm: float = 0.0     # > 0: clip each case's gradient norm before the mean


jax.tree_util.register_dataclass(Context, data_fields=["base", "fall", "weights", "bounds"],
                                 meta_fields=["spec", "transform", "mask_nonfinite", "case_clip_norm"])


def _f32_tree(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)


def make_context(cfg: TuneConfig, spec: R.RolloutSpec | None = None, tau: float | None = None) -> Context:
    base = cfg.run.params
    sched = dataclasses.replace(base.schedule, tau=cfg.tau if tau is None else tau)
    return Context(base=_f32_tree(dataclasses.replace(base, schedule=sched)), fall=_f32_tree(cfg.run.fall),
                   weights={k: jnp.float32(cfg.weights[k]) for k in Mt.SMOOTH_TERMS},
                   bounds={n: (jnp.float32(lo), jnp.float32(hi)) for n, lo, hi in cfg.params.entries},
                   spec=spec if spec is not None else cfg.train_spec(), transform=cfg.transform,
                   mask_nonfinite=cfg.mask_nonfinite, case_clip_norm=cfg.case_clip_norm)


def _engine():
    """The process-wide `Engine` (model, index, mjx.Model, tables). Safe to call first inside a
    trace: the model is built eagerly (no tracer is cached)."""
    from hoap2_mjx.engine import Engine

    with jax.ensure_compile_time_eval():
        return Engine.get()


def scenario_metrics(schedule: GainSchedule, descent: Array, scenario: S.Scenario, ctx: Context) -> dict:
    """One rollout's metrics with the schedule and this case's swing descent (pure)."""
    eng = _engine()
    p = dataclasses.replace(ctx.base, schedule=schedule,
                            step=dataclasses.replace(ctx.base.step, descent=descent))
    return R.rollout(eng.mx, eng.idx, eng.tables, p, scenario, ctx.fall, ctx.spec)[0]


def weighted_cost(m: Mapping, weights: Mapping) -> Array:
    """Σ_k w_k cost_k per rollout (pure)."""
    return sum(weights[k] * m[f"cost_{k}"] for k in Mt.SMOOTH_TERMS)


def scenario_loss(u: Mapping[str, Array], descent: Array, scenario: S.Scenario, ctx: Context):
    """ℓ_i = φ(Σ_k w_k cost_k,i) of one case, φ = identity ("none") or log1p -> (ℓ_i, metrics)."""
    m = scenario_metrics(apply(u, ctx.base.schedule, ctx.bounds), descent, scenario, ctx)
    c = weighted_cost(m, ctx.weights)
    return (jnp.log1p(c) if ctx.transform == "log1p" else c), m


def _masked_mean(x: Array, ok: Array) -> Array:
    """Mean of x over ok (NaN when nothing is ok, so the host skips the step)."""
    n = jnp.sum(ok)
    return jnp.where(n > 0, jnp.sum(jnp.where(ok, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def _aux(per: Array, m: Mapping, ok: Array) -> dict:
    return {"survival": jnp.mean(jax.lax.stop_gradient(m["survived"]).astype(jnp.float32)),
            # not fallen within the horizon: the informative rate when the training horizon is
            # too short to settle (survival needs the robot settled at the end, DESIGN §6.6)
            "upright": jnp.mean(~jax.lax.stop_gradient(m["fallen"])).astype(jnp.float32),
            "terms": {k: _masked_mean(m[f"cost_{k}"], ok) for k in Mt.SMOOTH_TERMS},
            "per_scenario": per,
            "masked": jnp.sum(~ok).astype(jnp.int32),
            "diverged": jnp.sum(m["diverged"].astype(jnp.int32))}


def objective(u: Mapping[str, Array], batch: Batch, ctx: Context) -> tuple[Array, dict]:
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
    per, m = jax.vmap(scenario_loss, in_axes=(None, 0, 0, None))(u, batch.descent, batch.scenario, ctx)
    ok = jnp.isfinite(per) if ctx.mask_nonfinite else jnp.ones(per.shape, bool)
    return _masked_mean(per, ok), _aux(per, m, ok)


def objective_value_and_grad(u: Mapping[str, Array], batch: Batch, ctx: Context):
    """((L, aux), ∇_u L) with per-case gradients (vmap of value_and_grad over the batch; the same
    reverse pass as grad of the mean). With mask_nonfinite, a case whose ℓ_i or ∇ℓ_i is not
    finite is left out of both the mean and its gradient (counted in aux["masked"]). With
    case_clip_norm = c > 0, each ∇ℓ_i is scaled to norm ≤ c before the mean (per-case clipping:
    through contact a few chaotic cases carry gradients 10³–10⁶ × the others). aux adds
    case_grad_norm (N,) (pure)."""
    vg1 = jax.value_and_grad(scenario_loss, has_aux=True)
    (per, m), g = jax.vmap(vg1, in_axes=(None, 0, 0, None))(u, batch.descent, batch.scenario, ctx)
    ok = jnp.isfinite(per)
    for leaf in jax.tree.leaves(g):
        ok = ok & jnp.isfinite(leaf)
    if not ctx.mask_nonfinite:
        ok = jnp.ones(per.shape, bool)
    norms = jnp.sqrt(sum(jnp.square(x) for x in jax.tree.leaves(g)))  # (N,) per-case ‖∇ℓ_i‖
    if ctx.case_clip_norm > 0:  # each case's gradient clipped before the mean (one chaotic case
        scale = jnp.minimum(1.0, ctx.case_clip_norm / jnp.maximum(norms, 1e-30))  # cannot dominate)
        g = jax.tree.map(lambda x: jnp.where(ok, x * scale, 0.0), g)
    grads = jax.tree.map(lambda x: _masked_mean(x, ok), g)
    aux = _aux(per, m, ok)
    aux["case_grad_norm"] = norms
    return (_masked_mean(per, ok), aux), grads


# =========================================================================== compiled functions


TRACE_COUNT: dict[str, int] = {}  # name -> times traced (recompilation check; tests read it)


@functools.cache
def value_and_grad_fn(spec: R.RolloutSpec) -> Callable:
    """jit(objective_value_and_grad): (u, batch, ctx) -> ((loss, aux), grads). One per spec."""
    key = f"value_and_grad:{hash(spec)}"

    def f(u, batch, ctx):
        TRACE_COUNT[key] = TRACE_COUNT.get(key, 0) + 1
        return objective_value_and_grad(u, batch, ctx)

    g = jax.jit(f)
    g.trace_key = key  # type: ignore[attr-defined]
    return g


@functools.cache
def population_fn(spec: R.RolloutSpec) -> Callable:
    """jit(vmap over candidates of objective): (U[λ], batch, ctx) -> (loss[λ], aux[λ])."""
    return jax.jit(jax.vmap(objective, in_axes=(0, None, None)))


def _traces(fn) -> int:
    return TRACE_COUNT.get(fn.trace_key, 0)


def _cache_size(fn) -> int | None:
    try:
        return int(fn._cache_size())
    except Exception:  # noqa: BLE001  (private API; absent in some JAX versions)
        return None
