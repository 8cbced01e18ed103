"""Gain-schedule tuning by gradient descent through the simulation, with gradient-free baselines.

DESIGN §3 ("differentiable schedule") and §6.12. The tuned quantities are fields of
`GainSchedule` (D_ω, damper delay/duration, post-impact gains, recovery length, ...), each a
sigmoid of an unconstrained float (``lo + (hi − lo)·σ(u)``), so Adam steps in u can never leave
the bounds. The objective is the smooth surrogate of the rollout (``metrics.smooth_terms``, time
integrals, weighted, each held at the detected fall, plus one terminal fall penalty
w_fall (T − t*)/T with t* the interpolated crossing time of the fall criterion), averaged over a
batch of training scenarios drawn from a distribution of obstacle heights/offsets, swing descent
times (hence impact speeds) and friction; the phase boundaries are smoothed with the gate
temperature ``tau`` (≥ 3 dt). The binary survival is never differentiated. Three disjoint
scenario splits (three seeds): training, validation (``tau = 0``, binary survival: selects the
iterate, stops early) and the test split ([heldout], judged once at the end, never used for a
choice), before (base schedule) and after.

Issue 13 (gradients that earn their place; Suh et al. ICML 2022, Metz et al. 2021, SHAC: Xu et
al. ICLR 2022, AHAC: Georgiev et al. ICML 2024, Onoda et al. 2026):
  - the honest surrogate: no term integrates a fallen robot (rollout: state and integrals frozen
    at the fall); the fall penalty's gradient is the event-time sensitivity dt*/dθ =
    −(∂m/∂θ)/(dm/dt) of the fired margin m (metrics.fall_time), the only smooth part of a latched
    fall time; the binary "fell or not" has no gradient (the zeroth-order estimate sees it);
  - the forward split ([objective] grad_from): no tape before the earliest possible touchdown
    (t_start + arm_time; the tuned fields act only after the latch, PRE_TOUCHDOWN_FIELDS are
    refused), exact (tests: equals the full tape); truncation windows (objective.window, SHAC):
    exact while the cuts precede touchdown, biased after (bias traded for variance);
  - estimators ([objective] estimator, sigma, n_pairs, directions): first order, antithetic
    zeroth order, their per-parameter cross-fitted minimum-variance blend (`estimators`);
  - `race` (`tune compare`): equal device seconds, validation selection, one test judgement;
  - `rank` (`tune rank`): Spearman agreement of the surrogate with binary survival.

The package exports its commands and what they take and return (`__all__`): `train` (`tune`),
`compare` (= `race`, `tune compare`), `rank_agreement` (`tune rank`), `diagnose` (`tune
diagnose`), `bench_grad_step` (`bench grad`), `gradient_check`; the config they take (`TuneConfig`, `parse_tune_config`,
`load_tune_config`) and the names of the files they write (`CHECKPOINT`, `TUNED`). Everything else
is imported from its module (``from hoap2_mjx.jobs.tune.objective import make_context``):

    specs      the RolloutSpecs tuning trains, validates and tests on (from a TuneConfig)
    params     the bounded sigmoid reparameterisation: init_params, bounded, apply, to/from_vector
    objective  training_set / heldout_set (`hoap2_mjx.sim.cases` sampled from [scenarios]), Context,
               objective, objective_value_and_grad, the compiled value_and_grad_fn / population_fn,
               minibatch (the one minibatch draw) and TRACE_COUNT
    train      optimizer, TrainState, train_step, checkpoints, select_params, validate,
               evaluate (held-out, through `hoap2_mjx.sim.batch`), train
    files      the tuned-schedule TOML (a run config)
    figures    learning curves, held-out survival map, comparison plot
    search     CMA-ES and random search in one loop within a budget (rollouts or device seconds),
               population_losses (the one population evaluator)
    baselines  cma_search, random_search, compare_rollout_budget (the equal-rollout comparison)
    estimators directions, zeroth_order, blend, estimate (first / zeroth order / blend)
    race       race (= compare: equal device seconds), wilson
    rank       rank_agreement, spearman
    diagnose   diagnose (`tune diagnose`): the derivative along the gradient against the slope of
               the loss, per case, at growing horizons; ls_slope, consistent, random_points
    checks     gradient_check (finite differences), bench_grad_step (timing with the forward
               split, rollout-cost factor, card)
(The config itself: `hoap2_mjx.config.tune`. The function `train` shadows its submodule as a
package attribute: reach the module with ``from hoap2_mjx.jobs.tune.train import ...``.)

Layout of a tune config (TOML; unknown keys are errors, messages are one line naming the key):

    name = "tune_default"
    description = "..."
    base = "paper_obstacle"       # run config (packaged name or path, relative to this file)
    tau = 0.005                   # gate temperature of the training rollouts [s] (>= 3 dt)
    tau_final = 0.003             # optional: anneal tau geometrically to this over the steps
                                  # (needs optimizer.select = "last"; baselines score at tau_final)
    duration = 1.0                # training horizon [s] (default: the base config's duration)
    [base_override]               # optional tables merged into the base run config
    [scenarios]                   # case keys (hoap2_mjx.sim.cases) -> [lo, hi] uniform (lo = hi: fixed);
                                  # any float leaf of the scenario or the controller parameters,
                                  # written in full or by an unambiguous last part; absent table:
                                  # tune.DEFAULT_SCENARIOS; keys not listed keep the base value
    obstacle_height = [0.005, 0.04]   # m   (scenario.obstacle_height)
    obstacle_offset = [-0.02, -0.005] # m
    descent = [0.07, 0.12]            # s (controller.step.descent, sets the impact speed)
    friction = [0.8, 1.2]
    [train]      n, seed, batch (minibatch per step; 0 = all n)
    [validation] n (0 = none), seed (!= train, heldout), every (steps), patience (0 = no early
                 stop), duration [s] (default heldout.duration)
    [heldout]    the test split: n (0 = skip), seed (!= train.seed), duration [s] (default base), chunk
    [weights]    tilt, height, lC_post, dcm_err, cop, torque, arm, fall   (absent = 0)
    [objective]  transform ("none" | "log1p" of each case's cost), mask_nonfinite (true),
                 case_clip_norm (0 = off: per-case gradient clip before the mean),
                 grad_from [s] (untaped prefix), window [s] (truncation, 0 = off),
                 estimator ("first_order" | "zeroth_order" | "blend"), sigma (in u), n_pairs,
                 directions ("orthogonal" | "gaussian")
    [params]     name = [lo, hi]  or  name = true (DEFAULT_BOUNDS)
    [optimizer]  lr, clip_norm, steps, select ("best" training loss, "last" iterate or
                 "validation")
    [checkpoint] every (steps; 0 = only at the end)
    [baseline]   popsize, sigma0, seed, grad_rollout_factor, eval_points
    [race]       methods, seeds, budget_s (device seconds per run), eval_points, cma_share

Purity: `objective`, `apply`, `init_params`, the scenario sampling and the compiled functions are
pure (jit/vmap/grad-safe). `train`, `compare`, `bench_grad_step` and `gradient_check` are
host-side loops (impure: files, timers, progress bars, NumPy RNG state), labelled as such.

Gradient quality (measured, float32, CPU; tests/test_tune.py): through contact the loss is
piecewise smooth with small jumps (MJX's Newton solve with 1 iteration ends in an early-exit line
search), amplified by the closed loop after impact. In the damper's stable range (D_ω ≤ 30) and
over ~40 ms after impact, central differences (h = 0.03 in u) agree with jax.grad to 0.4–26 %
(random directions) and 4–77 % (coordinates). At the paper's D_ω = 100 the replica's post-impact
loop is chaotic: the loss changes by ~0.5 % between two XLA compilations of the same rollout,
FD at h = 1e-3…1e-1 disagree with each other in sign, per-case gradient norms reach 1e2–1e9.
Hence the defaults: log1p of each case's cost, per-case masking of non-finite gradients, global
norm clipping before Adam, a per-case clip (``case_clip_norm``, 0.1 in the shipped configs;
0 = off), and the "best" iterate. Measured on the GPU study (docs/tuning.md): the
smoothed gates make training rollouts optimistic (survival 0.59 at tau = 5 ms vs 0.34 at tau = 0
for the same schedule and scenarios), and the surrogate loss does not rank schedules by held-out
survival (CMA-ES: higher loss, higher survival).

Budget of the race (`race`, `tune compare`): device seconds of the compiled training calls on
one card (wall clock, blocked until ready; compile excluded by one warm-up call of every compiled
function), the same for every method; the scenario rollouts simulated are reported beside them
(in the race a reverse pass counts as one rollout; `train`'s history charges it
grad_rollout_factor). The pre-issue-13 comparison
by rollouts with a fixed factor is `compare_rollout_budget`.
"""

from __future__ import annotations

from hoap2_mjx.config.tune import TuneConfig, load_tune_config, parse_tune_config
from hoap2_mjx.jobs.tune.train import CHECKPOINT, TUNED, train
from hoap2_mjx.jobs.tune.checks import bench_grad_step, gradient_check
from hoap2_mjx.jobs.tune.race import race
from hoap2_mjx.jobs.tune.rank import rank_agreement
from hoap2_mjx.jobs.tune.diagnose import diagnose

compare = race  # `tune compare`: the equal-device-seconds race

__all__ = ["TuneConfig", "load_tune_config", "parse_tune_config", "train", "compare", "race",
           "rank_agreement", "diagnose", "bench_grad_step", "gradient_check", "CHECKPOINT", "TUNED"]
