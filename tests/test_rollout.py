"""Closed-loop rollouts: the paper's step in the replica, batching, divergence, gradients.

One compiled batched rollout (3 scenarios x 2.5 s) is shared by the tests of this module.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def _stack(items):
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v, jnp.float32) for v in x]), *items)


@pytest.fixture(scope="module")
def batch_rollout(mx, idx, tables):
    spec = R.RolloutSpec(horizon=2500)
    return jax.jit(jax.vmap(lambda p, sc: R.rollout(mx, idx, tables, p, sc, Mt.FallCriteria(), spec)[0]))


@pytest.fixture(scope="module")
def paper_runs(batch_rollout):
    params = _stack([P.ControllerParams(schedule=s) for s in
                     (Sch.paper_flat(), Sch.paper_obstacle_nodamping(), Sch.paper_obstacle())])
    scen = _stack([S.Scenario(obstacle_height=h) for h in (0.0, 0.02, 0.02)])
    return jax.tree.map(np.asarray, batch_rollout(params, scen))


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


def test_batch_equals_single(mx, idx, tables, batch_rollout, paper_runs):
    """Batching changes nothing: the vmapped cell equals the single rollout."""
    spec = R.RolloutSpec(horizon=2500)
    single = jax.jit(lambda p, sc: R.rollout(mx, idx, tables, p, sc, Mt.FallCriteria(), spec)[0])(
        P.ControllerParams(schedule=Sch.paper_obstacle_nodamping()), S.Scenario(obstacle_height=0.02))
    for k in ("survived", "t_td", "impact_speed", "peak_lC", "t_fall"):
        np.testing.assert_allclose(np.asarray(single[k]), paper_runs[k][1], rtol=1e-4, atol=1e-5, err_msg=k)


def test_nan_state_is_marked_diverged_not_raised(batch_rollout):
    params = _stack([P.ControllerParams()] * 3)
    scen = _stack([S.Scenario(obstacle_height=0.02),
                   S.Scenario(obstacle_height=0.02, friction=float("nan")),  # poisons the solver
                   S.Scenario(obstacle_height=0.0)])
    out = jax.tree.map(np.asarray, batch_rollout(params, scen))
    assert out["diverged"][1] and out["cause"][1] == Mt.Cause.DIVERGED and not out["survived"][1]
    assert not out["diverged"][0] and not out["diverged"][2]  # neighbours unaffected


def test_grad_wrt_damping_is_finite_on_short_horizon(mx, idx, tables):
    """Reverse mode with remat through the paper's step up to the end of the damper window."""
    spec = R.RolloutSpec(horizon=820, remat=True)
    sched = dataclasses.replace(Sch.paper_obstacle(), tau=0.005)
    sc = S.Scenario(obstacle_height=0.02)

    def loss(D_omega):
        p = P.ControllerParams(schedule=dataclasses.replace(sched, D_omega=D_omega))
        m = R.rollout(mx, idx, tables, p, sc, Mt.FallCriteria(), spec)[0]
        return m["cost_lC_post"] + m["cost_tilt"], m["touched"]

    (val, touched), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(jnp.float32(100.0))
    assert bool(touched)  # the impact and the damper window are inside the horizon
    assert np.isfinite(val) and np.isfinite(g)
    assert g != 0.0
