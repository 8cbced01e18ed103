"""Closed-loop rollouts: the paper's step in the replica, batching, divergence, gradients.

The tests read their rows from one compiled batched rollout of 5 scenarios x 2.5 s
(tests/paper_batch.py: flat, obstacle without / with the damper, a torque-limited fall, a NaN
friction), shared with test_rollout_outputs.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fused_interpreted import as_on_one_gpu, interpreted_kernels
from paper_batch import FLAT, HORIZON, NO_DAMPING, PAPER, POISONED, WEAK

from hoap2_mjx.sim import metrics as Mt
from hoap2_mjx.sim import rollout as R
from hoap2_mjx.plant import scenario as S
from hoap2_mjx.controller import params as P
from hoap2_mjx.controller import schedule as Sch

# Paper (Table 2): impact at 0.761 s with ~1.045 m/s onto the 0.02 m obstacle. Ours is the
# *detected* touchdown (2 N threshold, one-step sensor latency) and the sole-centre speed
# at the last step before the first contact; the desired trajectory alone gives 0.760 s /
# 1.038 m/s (DESIGN §6.4), tracking error and contact softness add a few ms / cm/s.
T_IMPACT_PAPER, T_IMPACT_TOL = 0.761, 0.004
V_IMPACT_PAPER, V_IMPACT_TOL = 1.045, 0.05
T_FLAT_TD = 0.8  # flat floor: the trajectory ends at 0.8 s; detection comes slightly before

# batched vs single programs round differently in float32; through the impact the difference grows
# (peak |l_C| after touchdown: 1.8e-4 relative measured on the default body at the paper's point
# with the one-iteration solve; 2.3e-3 with the converged solve on the held joints, where this
# undamped run falls and its peak is reached while it pitches over)
BATCH_RTOL = {"survived": 0.0, "t_td": 1e-4, "impact_speed": 1e-4, "peak_lC": 5e-3, "t_fall": 1e-4}


@pytest.fixture(scope="module")
def runs(paper_batch):
    """The shared batch under the default spec (every metric)."""
    return paper_batch(R.RolloutSpec(horizon=HORIZON, joints="held"))


@pytest.fixture(scope="module")
def paper_runs(runs):
    """The paper's three runs: flat, obstacle without and with the damper."""
    return {k: v[[FLAT, NO_DAMPING, PAPER]] for k, v in runs.items()}


def test_flat_step_survives(paper_runs):
    assert paper_runs["survived"][0], {k: v[0] for k, v in paper_runs.items()}
    assert paper_runs["touched"][0] and not paper_runs["timed_switch"][0]
    assert T_FLAT_TD - 0.03 < paper_runs["t_td"][0] <= T_FLAT_TD
    assert paper_runs["impact_speed"][0] < 0.5  # near-zero-speed landing on flat ground


def test_obstacle_impact_matches_paper_time_and_speed(paper_runs):
    for k in (1, 2):  # the controller cannot tell the two apart before touchdown
        assert abs(paper_runs["t_td"][k] - T_IMPACT_PAPER) < T_IMPACT_TOL
        assert abs(paper_runs["impact_speed"][k] - V_IMPACT_PAPER) < V_IMPACT_TOL
        assert paper_runs["impact_on_obstacle"][k] and not paper_runs["impact_side"][k]
        assert not paper_runs["timed_switch"][k]


def test_metrics_are_finite_and_consistent(paper_runs):
    for k, v in paper_runs.items():
        if v.dtype.kind == "f" and k not in ("t_fall",):
            assert np.all(np.isfinite(v)), k
    assert np.all(paper_runs["survived"] == (paper_runs["cause"] == Mt.Cause.NONE))
    assert np.all(np.isinf(paper_runs["t_fall"]) == ~paper_runs["fallen"])


def test_batch_equals_single(mx, idx, tables, runs):
    """Batching changes nothing: the vmapped cell equals the single rollout. The damped run at the
    paper's point (it stands: every metric is a value of a settled trajectory; the undamped run
    pitches over, and its peak |l_C| during the fall is the tail of a diverging trajectory: seen
    0.120 batched vs 0.155 single, after a change of the contact pairs' geoms alone)."""
    spec = R.RolloutSpec(horizon=HORIZON, joints="held")
    single = jax.jit(lambda p, sc: R.rollout(mx, idx, tables, p, sc, Mt.FallCriteria(), spec)[0])(
        P.ControllerParams(schedule=Sch.paper_obstacle()), S.Scenario(obstacle_height=0.02))
    assert bool(single["survived"]) and runs["survived"][PAPER]
    for k in ("survived", "t_td", "impact_speed", "peak_lC", "t_fall"):
        np.testing.assert_allclose(np.asarray(single[k]), runs[k][PAPER], rtol=BATCH_RTOL[k], atol=1e-5, err_msg=k)


def test_nan_state_is_marked_diverged_not_raised(runs):
    assert runs["diverged"][POISONED] and runs["cause"][POISONED] == Mt.Cause.DIVERGED
    assert not runs["survived"][POISONED]
    assert not runs["diverged"][:POISONED].any()  # the rest of the batch is unaffected


def test_tuning_gradient_through_the_impact_is_finite():
    """Reverse mode (remat) through the default robot and controller over the impact and the
    damper window: the tune objective of the packaged smoke run (configs/tune_smoke.toml: an
    early step, touchdown at ~0.56 s inside the 0.6 s horizon) has a finite, nonzero gradient in
    every case. It is notebook 03's tiny run: the same compiled function, which the notebook
    (later in this unit, conftest.SHARED_UNITS) finds in the persistent compilation cache."""
    from hoap2_mjx.jobs import tune as T
    from hoap2_mjx.jobs.tune.objective import make_context, training_set, value_and_grad_fn
    from hoap2_mjx.jobs.tune.train import init_state

    cfg = T.load_tune_config("tune_smoke")
    ctx = make_context(cfg)
    (loss, aux), g = value_and_grad_fn(ctx.spec)(init_state(cfg).u, training_set(cfg), ctx)
    assert np.isfinite(float(loss)) and int(aux["masked"]) == 0 and np.asarray(aux["case_ok"]).all()
    assert float(aux["terms"]["lC_post"]) > 0  # |l_C|² integrated after the touchdown: both touched
    for n in cfg.params.names:
        assert np.isfinite(float(g[n])), n
        assert np.all(np.isfinite(np.asarray(aux["case_grads"][n]))), n
    assert float(g["D_omega"]) != 0.0 and np.all(np.asarray(aux["case_grads"]["D_omega"]) != 0.0)


# one control tick: the window [t_td + δ, t_td + δ + Δ) is counted in whole steps of 1 ms
WINDOW_TIME_TOL = 1.5e-3  # s
SPLIT_SUM_TOL = 1e-4  # rad/s: float32 sums of J_ω columns vs I_C⁻¹ l_C − ω_B


def test_paper_damper_survives_the_paper_point(paper_runs):
    """Claim 3 of the paper at its own point, with the authors' reading and plant (the defaults)."""
    assert paper_runs["survived"][2], {k: v[2] for k, v in paper_runs.items()}


def test_damper_diagnostics(paper_runs):
    """Δω at touchdown split by joint group sums to ω_C − ω_B; the damper window is measured
    over the schedule's 30 ms with the damper on and off (damper off: same interval)."""
    for k in (1, 2):
        total = sum(paper_runs[f"domega_td_{g}_y"][k] for g in R.DOMEGA_GROUPS)
        np.testing.assert_allclose(total, paper_runs["domega_td_total_y"][k], atol=SPLIT_SUM_TOL)
        for ax in "xz":
            np.testing.assert_allclose(sum(paper_runs[f"domega_td_{g}_{ax}"][k] for g in R.DOMEGA_GROUPS),
                                       paper_runs[f"domega_td_total_{ax}"][k], atol=SPLIT_SUM_TOL)
        assert abs(paper_runs["window_time"][k] - Sch.paper_obstacle().damper_duration) <= WINDOW_TIME_TOL
        assert paper_runs["window_peak_moment_real"][k] > 0 and paper_runs["tau_peak_window_arms"][k] > 0
    assert abs(paper_runs["domega_td_total_y"][2]) > 1.0  # the ~4 rad/s pitch Δω the damper meets


def test_fallen_rollout_is_frozen_at_the_fall(runs):
    """A fall ends the rollout: the state and every cost integrand are held from the fall on (the
    scan keeps its length), end-of-run metrics are NaN (not applicable), nothing diverges."""
    k = WEAK  # too weak (2 N m): falls after the impact
    assert runs["fallen"][k] and not runs["diverged"][k] and runs["t_td"][k] < runs["t_fall"][k] < 2.5
    assert np.isnan(runs["final_com_speed"][k]) and np.isnan(runs["final_dcm_margin"][k])
    assert np.isfinite(runs["final_com_speed"][[FLAT, PAPER]]).all()
    assert np.isfinite(runs["final_dcm_margin"][[FLAT, PAPER]]).all()
    # |l_C|² integrated only while upright: bounded by its peak over [t_td, t_fall] (+ one step)
    bound = runs["peak_lC"][k] ** 2 * (runs["t_fall"][k] - runs["t_td"][k] + 1e-3)
    assert 0 < runs["cost_lC_post"][k] <= bound
    for name, v in runs.items():
        if v.dtype.kind == "f" and not name.startswith("final_") and name != "t_fall":
            assert np.all(np.isfinite(v[[FLAT, PAPER, WEAK]])), name


NOMINAL_TOL = 1e-7  # same operations, compiled separately: at most float32 rounding of O(1) values
NOMINAL_FIELDS = ("qpos", "qvel", "qacc_warmstart", "time", "xpos", "xquat", "xmat", "ximat", "xipos",
                  "site_xpos", "site_xmat", "subtree_com", "cdof", "cvel", "cdof_dot")


def test_nominal_state_is_what_forward_gives_for_every_field_the_start_reads(mx, idx):
    """rollout.nominal_state traces only kinematics + com stages instead of mjx.forward; every
    field the plan, the initial carry and the centroidal quantities read must be equal (the
    same operations), and forward must leave qvel and qacc_warmstart at zero."""
    from mujoco import mjx

    d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(idx.stand_qpos, jnp.float32))
    full = jax.jit(mjx.forward)(mx, d0)
    short = jax.jit(lambda m: R.nominal_state(m, idx))(mx)
    for name in NOMINAL_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(short, name)), np.asarray(getattr(full, name)),
                                   rtol=0, atol=NOMINAL_TOL, err_msg=name)
    assert not np.any(np.asarray(full.qacc_warmstart)) and not np.any(np.asarray(full.qvel))


# the fused kernels' rollout against XLA's, 60 steps of the paper's step (double support, the
# body moving): float32 rounding of other summation orders (the priority levels' commanded
# accelerations 2.3e-4 apart relative, test_fused_levels), integrated for 60 ms: 3.6e-7 in qpos
# and 3.2e-5 rad/s in one joint speed measured
AUTO_ATOL = {"qpos": 1e-5, "qvel": 1e-4, "com": 1e-5, "com_vel": 1e-4}  # rad, m; rad/s, m/s


def test_auto_kernels_run_inside_the_batched_rollout_with_one_gpu(mx, idx, tables, monkeypatch):
    """With one GPU (emulated: Pallas's interpreter for Triton) the default options put the three
    fused kernels inside the vmapped scan, read step included; the state and the recorded end
    state are the XLA rollout's to rounding, and the end state is the fused kernel's own (not a
    second XLA computation)."""
    spec = R.RolloutSpec(horizon=60, joints=idx.joints, outputs="survival")
    params, scen = P.ControllerParams(schedule=Sch.paper_obstacle()), S.Scenario(obstacle_height=0.02)
    two = lambda t: jax.tree.map(lambda a: jnp.stack([a, a]), t)

    def final():
        f = jax.vmap(lambda p, s: R._simulate(mx, idx, tables, p, s, Mt.FallCriteria(), spec, None, spec.horizon,
                                              read_end=True)[0])
        return jax.tree.map(np.asarray, jax.jit(f)(two(params), two(scen)))
    xla = final()
    calls = interpreted_kernels(monkeypatch, one_gpu=True)
    from hoap2_mjx.plant import dynamics
    xla_centroidal, callers = dynamics.centroidal, []

    def spied(*a, **k):
        callers.append(sys._getframe(1).f_code.co_name)
        return xla_centroidal(*a, **k)
    monkeypatch.setattr(dynamics, "centroidal", spied)
    fused = final()
    assert sorted(set(calls)) == ["_kernel_centroidal", "_kernel_levels", "_kernel_solve", "_kernel_stage"]
    # the step computes its centroidal quantities once, in the kernel: the XLA stage is traced only
    # for the plan (not by the controller, not for the recorded end state)
    assert callers and set(callers) <= {"make_plan"}, callers
    assert not fused.acc.fallen.any() and np.abs(xla.qvel).max() > 0.01
    for name in ("qpos", "qvel"):
        np.testing.assert_allclose(getattr(fused, name), getattr(xla, name), rtol=0, atol=AUTO_ATOL[name], err_msg=name)
    for name in ("com", "com_vel"):
        np.testing.assert_allclose(getattr(fused.end, name), getattr(xla.end, name), rtol=0, atol=AUTO_ATOL[name],
                                   err_msg=name)


def test_default_tick_on_one_gpu_lowers_to_triton_without_cusolver(mx, idx, tables, monkeypatch):
    """With one GPU (emulated) the default rollout lowers for CUDA (cross-platform lowering on this
    CPU): the four fused stages as Triton kernels, 7 per step (centroidal, mixed EoM, two priority
    calls, the SPD solves of fwd_acceleration, the solve's start and its Newton iteration), and no
    cuSOLVER factorisation or triangular solve left in the step; mjx.step lowered the same way has
    them. A kernel op Triton cannot lower fails here, not on the first GPU run."""
    import re

    from mujoco import mjx

    as_on_one_gpu(monkeypatch)
    spec = R.RolloutSpec(horizon=2, joints=idx.joints, outputs="survival", solve_loop="while")
    two = lambda t: jax.tree.map(lambda a: jnp.stack([a, a]), t)
    f = jax.vmap(lambda p, s: R._simulate(mx, idx, tables, p, s, Mt.FallCriteria(), spec, None, spec.horizon,
                                          read_end=True)[0].qpos)
    lower = lambda f, *a: jax.jit(f).trace(*a).lower(lowering_platforms=("cuda",)).as_text()
    calls = lambda text: re.findall(r"custom_call @([\w$.]+)", text)
    tick = lower(f, two(P.ControllerParams()), two(S.Scenario()))
    assert calls(tick).count("__gpu$xla.gpu.triton") == 7 and set(calls(tick)) == {"__gpu$xla.gpu.triton"}
    assert "triangular_solve" not in tick
    d = mjx.make_data(mx)
    bare = lower(jax.vmap(lambda q: mjx.step(mx, d.replace(qpos=q)).qpos), jnp.stack([d.qpos] * 2))
    assert "cusolver_potrf_ffi" in calls(bare) and "triangular_solve" in bare


def test_schedule_gradient_on_one_gpu_lowers_with_the_kernels_forward_only(mx, idx, tables, monkeypatch):
    """A tuning gradient with the default options on one GPU (emulated, lowered for CUDA on this
    CPU): the untaped prefix (grad_from) runs the fused kernels, 7 per step as a forward run; the
    taped steps run XLA's stages (the kernels' custom JVP), so the program lowers, with every
    kernel outside the differentiated part, and cuSOLVER returns for the taped solves."""
    import re

    as_on_one_gpu(monkeypatch)
    spec = R.RolloutSpec(horizon=4, joints=idx.joints, grad_from=2, outputs="survival")

    def loss(d_omega):
        params = P.ControllerParams(schedule=dataclasses.replace(Sch.paper_obstacle(), D_omega=d_omega))
        return R.rollout(mx, idx, tables, params, S.Scenario(obstacle_height=0.02), Mt.FallCriteria(), spec)[0]["peak_lC"]

    text = jax.jit(jax.grad(loss)).trace(jnp.float32(100.0)).lower(lowering_platforms=("cuda",)).as_text()
    calls = re.findall(r"custom_call @([\w$.]+)", text)
    assert calls.count("__gpu$xla.gpu.triton") == 7, sorted(set(calls))
    assert "cusolver_potrf_ffi" in calls
