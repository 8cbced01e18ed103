"""Replicas: R rollouts per case under small, physically named perturbations, and the
survival probability of a case with its Wilson interval.

A binary outcome per case flips with float rounding near a survival boundary; a probability
over R perturbed rollouts does not depend on one rounding. Each replica r of a case perturbs:

  joint angles / speeds at the start   θ₀ + σ_θ n, θ̇₀ + σ_θ̇ n  (n ~ N(0, 1) per joint; encoder
                                       noise), drawn inside the rollout from the replica's
                                       `scenario.init_seed` (per-joint vectors are not case keys)
  the touchdown sensor                 a force offset ~ N(0, σ_F) on the swing sole's reading and,
                                       with probability p, one more step of latency
  the obstacle                         height (or a step's depth) + U(−a_h, a_h) (only where there
                                       is one) and rear edge + U(−a_x, a_x) (a manufacturing tolerance)
  friction                             μ (1 + U(−a_μ, a_μ))

Every draw is data (leaves of `Scenario`): a batch of replicas is a batch of cases, one
compiled function (no recompile per replica). Draws are seeded by (seed, cell key, replica):
the same cell, seed and replica give the same perturbation in any chunk, sweep or simulate; a
cell key shared by two cases (the same grid cell under two schedules) gives both the same
perturbations (paired comparison). Every size 0 leaves the case exactly as it was (bitwise:
the perturbed leaves are not written), so R = 1 without perturbation is the unperturbed run.

Host side (NumPy); the in-rollout part is `initial_noise` (pure JAX).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.fields import documented
from hoap2_mjx.plant.scenario import FLAT_THRESHOLD
from hoap2_mjx.sim.cases import Cases, base_value

WILSON_Z = 1.959964  # the normal quantile of a two-sided 95 % interval
SEED_RANGE = 2**24  # init_seed values: integers exact in float32


@dataclasses.dataclass(frozen=True)
class Perturb:
    """Sizes of the replica perturbations ([perturb] of a sweep file); 0 = not perturbed."""

    replicas: int = documented(8, '-', 'rollouts per cell (R); 1 with every size 0 = the unperturbed map')
    seed: int = documented(0, '-', 'seed of every draw (with the cell and the replica index)')
    joint_angle: float = documented(0.001, 'rad',
        'σ of each joint\'s initial angle (encoder-level: HOAP-2 resolves about 0.1°)')
    joint_speed: float = documented(0.01, 'rad/s', 'σ of each joint\'s initial speed (at rest: a velocity estimate\'s noise)')
    touchdown_force: float = documented(0.5, 'N',
        'σ of the touchdown sensor\'s force offset (the detector\'s threshold is 2 N)')
    touchdown_latency: float = documented(0.5, '-',
        'probability of one more step (1 ms) of touchdown-sensor latency')
    obstacle_height: float = documented(0.001, 'm',
        'half-width of the obstacle height tolerance (uniform; only where there is an obstacle)')
    obstacle_offset: float = documented(0.002, 'm',
        'half-width of the obstacle position tolerance along x (uniform)')
    friction: float = documented(0.1, '-', 'relative half-width of the friction coefficient (uniform)')

    def __post_init__(self):
        if self.replicas < 1:
            raise ValueError(f"replicas={self.replicas} must be >= 1")
        for f in SIZE_FIELDS:
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f}={v} must be a finite size >= 0")
        if self.touchdown_latency > 1:
            raise ValueError(f"touchdown_latency={self.touchdown_latency} is a probability (<= 1)")
        if self.friction >= 1:
            raise ValueError(f"friction={self.friction} must be < 1 (a relative half-width)")

    @property
    def is_zero(self) -> bool:
        return all(getattr(self, f) == 0 for f in SIZE_FIELDS)


SIZE_FIELDS = ("joint_angle", "joint_speed", "touchdown_force", "touchdown_latency", "obstacle_height",
               "obstacle_offset", "friction")
NONE = Perturb(replicas=1, **{f: 0.0 for f in SIZE_FIELDS})  # today's rollouts

# the Scenario leaves a replica writes (the draws results.nc keeps, one per rollout)
DRAW_KEYS = ("scenario.init_seed", "scenario.init_joint_angle", "scenario.init_joint_speed",
             "scenario.touchdown_force_offset", "scenario.touchdown_latency",
             "scenario.obstacle_height", "scenario.obstacle_offset", "scenario.friction")


def draws(perturb: Perturb, cell_keys, replica_ids) -> dict[str, np.ndarray]:
    """The standard draws of each row (cell_keys[i], replica_ids[i]): name -> (N,) float64, from
    a stream seeded by (seed, cell key, replica) only. Names: seed (integer in [1, 2^24)),
    force (N(0,1)), latency (U(0,1)), height, offset, friction (U(−1,1))."""
    out = {k: np.empty(len(cell_keys)) for k in ("seed", "force", "latency", "height", "offset", "friction")}
    for i, (c, r) in enumerate(zip(np.asarray(cell_keys), np.asarray(replica_ids))):
        g = np.random.default_rng([int(perturb.seed), int(c), int(r)])
        u = g.random(5)
        out["seed"][i] = 1 + g.integers(0, SEED_RANGE - 1)
        out["force"][i] = g.standard_normal()
        out["latency"][i], out["height"][i], out["offset"][i], out["friction"][i] = \
            u[0], 2 * u[1] - 1, 2 * u[2] - 1, 2 * u[3] - 1
    return out


def perturb_cases(cases: Cases, params, scenario, perturb: Perturb, cell_keys,
                  replica_ids) -> Cases:
    """`cases` (one row per rollout) with the replica perturbations of each row written in:
    cell_keys[i], replica_ids[i] seed row i's draws (`draws`). A size 0 writes nothing (the
    leaf keeps the case's value, bitwise)."""
    n = len(cases)
    cell_keys, replica_ids = np.broadcast_to(cell_keys, n), np.broadcast_to(replica_ids, n)
    if perturb.is_zero:
        return cases
    d = draws(perturb, cell_keys, replica_ids)
    vals = dict(cases.values)

    def value(key):  # the rows' value of a leaf: the case's, or the base's
        if key in vals:
            return np.asarray(vals[key], np.float64)
        return np.full(n, float(base_value(params, scenario, key)))

    f32 = lambda x: np.asarray(x, np.float32)
    p = perturb
    if p.joint_angle or p.joint_speed:
        vals["scenario.init_seed"] = f32(d["seed"])
    if p.joint_angle:
        vals["scenario.init_joint_angle"] = f32(np.full(n, p.joint_angle))
    if p.joint_speed:
        vals["scenario.init_joint_speed"] = f32(np.full(n, p.joint_speed))
    if p.touchdown_force:
        vals["scenario.touchdown_force_offset"] = f32(p.touchdown_force * d["force"])
    if p.touchdown_latency:
        vals["scenario.touchdown_latency"] = f32(d["latency"] < p.touchdown_latency)
    if p.obstacle_height:
        h = value("scenario.obstacle_height")
        # an obstacle's top or a step's depth moves by the tolerance (never across flat ground)
        dh = p.obstacle_height * d["height"]
        vals["scenario.obstacle_height"] = f32(np.where(
            h > FLAT_THRESHOLD, np.maximum(h + dh, 2 * FLAT_THRESHOLD),
            np.where(h < -FLAT_THRESHOLD, np.minimum(h + dh, -2 * FLAT_THRESHOLD), h)))
    if p.obstacle_offset:
        vals["scenario.obstacle_offset"] = f32(value("scenario.obstacle_offset") + p.obstacle_offset * d["offset"])
    if p.friction:
        vals["scenario.friction"] = f32(value("scenario.friction") * (1 + p.friction * d["friction"]))
    return Cases(vals)


def expand(cases: Cases, params, scenario, perturb: Perturb, replicas: int | None = None,
           seed: int | None = None, cell_keys=None) -> tuple[Cases, np.ndarray, np.ndarray]:
    """N cases -> N·R rollouts (case-major: row i·R + r is replica r of case i) with the
    perturbations written in; returns (cases, case index (N·R,), replica index (N·R,)).
    replicas / seed override `perturb`'s; cell_keys (N,): the draw key of each case (default its
    index; give two cases the same key to give them the same perturbations)."""
    perturb = dataclasses.replace(perturb, **{k: v for k, v in (("replicas", replicas), ("seed", seed))
                                               if v is not None})
    n, r = len(cases), perturb.replicas
    case_id = np.repeat(np.arange(n), r)
    rep = np.tile(np.arange(r), n)
    keys = np.arange(n) if cell_keys is None else np.asarray(cell_keys)
    rows = cases.take(case_id) if cases.values else Cases({})
    if not rows.values:  # no case keys: the base, N·R times (a Cases needs a leaf for its length)
        rows = Cases({"scenario.obstacle_height": np.full(n * r, scenario.obstacle_height, np.float32)})
    return perturb_cases(rows, params, scenario, perturb, keys[case_id], rep), case_id, rep


# --------------------------------------------------------------------------- in the rollout


def initial_noise(scenario, n_q: int, n_v: int, dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
    """(δθ (n_q,), δθ̇ (n_v,)) of a replica's start: σ_θ n, σ_θ̇ n' with n, n' ~ N(0, 1) from
    PRNGKey(init_seed). Pure JAX; a size 0 gives exact zeros (the start state is then bitwise
    the unperturbed one: `add_noise`)."""
    key = jax.random.PRNGKey(jnp.asarray(scenario.init_seed).astype(jnp.uint32))
    ka, kv = jax.random.split(key)
    dq = jnp.asarray(scenario.init_joint_angle, dtype) * jax.random.normal(ka, (n_q,), dtype)
    dv = jnp.asarray(scenario.init_joint_speed, dtype) * jax.random.normal(kv, (n_v,), dtype)
    return dq, dv


def add_noise(x: jax.Array, idx, noise: jax.Array, size) -> jax.Array:
    """x with noise added at idx where size > 0 (else x itself, bitwise)."""
    return jnp.where(jnp.asarray(size) > 0, x.at[idx].add(noise), x)


# --------------------------------------------------------------------------- probabilities


def wilson(k, n, z: float = WILSON_Z):
    """Survival probability p = k/n and its Wilson score interval [lo, hi] (arrays broadcast):
    centre (k + z²/2)/(n + z²), half-width z √(k(n − k)/n + z²/4)/(n + z²). n = 0: NaN."""
    k, n = np.asarray(k, float), np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        den = n + z * z
        centre = (k + z * z / 2) / den
        half = z * np.sqrt(np.maximum(k * (n - k) / n, 0.0) + z * z / 4) / den
    return p, np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def case_probability(survived, case_id, n_cases: int):
    """Per case of `expand`'s rows: (k survivors, p, lo, hi) of its replicas (Wilson, 95 %)."""
    surv = np.asarray(survived, float)
    ids = np.asarray(case_id)
    k = np.bincount(ids, weights=surv, minlength=n_cases)
    n = np.bincount(ids, minlength=n_cases)
    return (k, *wilson(k, n))


def separated(lo_a, hi_a, lo_b, hi_b) -> tuple[np.ndarray, np.ndarray]:
    """(a above b, a below b): where the intervals do not overlap."""
    return np.asarray(lo_a) > np.asarray(hi_b), np.asarray(hi_a) < np.asarray(lo_b)


def straddles(lo, hi, level: float = 0.5) -> np.ndarray:
    """Cells whose interval contains `level` (knife-edge: survival is a coin there)."""
    return (np.asarray(lo) <= level) & (np.asarray(hi) >= level)
