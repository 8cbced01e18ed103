"""RolloutSpec.outputs: the survival rollout gives the full rollout's survival, fall, touchdown
and impact metrics bitwise, and nothing else (absent metrics are absent and say so).

The shared batch of tests/paper_batch.py (5 scenarios x 2.5 s: flat, obstacle without and with
the damper, a torque-limited robot that falls after the impact, a NaN friction) under three
specs: full (test_rollout's compiled call), survival, survival stepping the held fallen state, and
survival with the solver's iterations in MJX's while loop (a forward run's) instead of the scan.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from paper_batch import HORIZON, POISONED

from hoap2_mjx.sim import metrics as Mt
from hoap2_mjx.sim import rollout as R


@pytest.fixture(scope="module")
def both(paper_batch):
    specs = {o: R.RolloutSpec(horizon=HORIZON, outputs=o, joints="held") for o in Mt.OUTPUTS}
    # the fallen state itself stepped (and discarded) instead of the safe one
    specs["survival_held"] = R.RolloutSpec(horizon=HORIZON, outputs="survival", safe_after_fall=False,
                                            joints="held")
    specs["survival_while"] = R.RolloutSpec(horizon=HORIZON, outputs="survival", solve_loop="while", joints="held")
    return {name: paper_batch(spec) for name, spec in specs.items()}


def test_safe_state_after_a_fall_changes_no_metric(both):
    """Feeding the safe state into the steps after a fall (the default) leaves every metric
    bitwise as it is when the held fallen state is stepped: the step's result is discarded."""
    assert both["survival"]["fallen"].any()
    for k in Mt.SURVIVAL_METRICS:
        np.testing.assert_array_equal(both["survival"][k], both["survival_held"][k], err_msg=k)


def test_while_loop_solve_changes_no_metric(both):
    """A forward run's solve (MJX's lax.while_loop, which stops once every rollout of the batch
    has converged) gives the scan's metrics bitwise: the same iterations on the same values, the
    finished ones no-ops in both."""
    assert both["survival"]["fallen"].any() and both["survival"]["survived"].any()
    for k in Mt.SURVIVAL_METRICS:
        np.testing.assert_array_equal(both["survival"][k], both["survival_while"][k], err_msg=k)


def test_while_loop_solve_refuses_reverse_mode_specs():
    for kw in ({"remat": True}, {"grad_from": 5}, {"window": 10}):
        with pytest.raises(ValueError, match="forward only"):
            R.RolloutSpec(horizon=HORIZON, solve_loop="while", joints="held", **kw)
    with pytest.raises(ValueError, match="solve_loop"):
        R.RolloutSpec(horizon=HORIZON, solve_loop="fori", joints="held")


def test_step_input_keeps_nan_of_a_fallen_state_out_of_the_gradient():
    """The double where: a step whose result is discarded after a fall still puts 0·NaN into
    the gradient when it is fed the fallen state (here the square root of a negative state); fed the safe
    state by `step_input` the gradient is exact (0 once fallen, the step's slope before)."""
    def loss(x, fallen, substitute):
        x_in = R.step_input(fallen, (x,), (jnp.float32(1.0),))[0] if substitute else x
        return jnp.where(fallen, x, jnp.sqrt(x_in))  # kept: x itself once fallen, the step before

    for substitute, finite in ((False, False), (True, True)):
        g = jax.grad(loss)(jnp.float32(-2.0), jnp.bool_(True), substitute)
        assert bool(jnp.isfinite(g)) == finite
    assert float(jax.grad(loss)(jnp.float32(-2.0), jnp.bool_(True), True)) == 1.0  # d x / d x
    assert float(jax.grad(loss)(jnp.float32(4.0), jnp.bool_(False), True)) == 0.25  # d sqrt(x) / d x


def test_survival_metrics_equal_the_full_rollouts_bitwise(both):
    """Every metric of the survival rollout equals the full rollout's bitwise, on a set of
    scenarios with survivals and a fall after the touchdown. (peak_impact_force is a full-only
    metric: with it in the survival carry its value moved by one float32 ulp, 6596.1587 vs
    6596.158 N, between the two, XLA summing the contact forces differently when the CoP and
    the diagnostics read them too; survival reads those forces only through thresholds.)"""
    surv, full = both["survival"], both["full"]
    assert surv["survived"].any() and surv["fallen"].any() and surv["touched"][:POISONED].all()
    assert np.isfinite(surv["t_fall"]).sum() == surv["fallen"].sum()
    for k in Mt.SURVIVAL_METRICS:
        np.testing.assert_array_equal(surv[k], full[k], err_msg=k)


def test_survival_rollout_returns_only_what_it_computes(both):
    surv, full = both["survival"], both["full"]
    assert sorted(surv) == sorted(Mt.SURVIVAL_METRICS)
    assert set(Mt.SURVIVAL_METRICS) < set(full)
    for k in ("min_cop_margin", "torque_saturation", "peak_impact_force", "cost_tilt", "cost_fall",
              "window_time", "tau_peak_legs", "domega_td_total_y"):
        assert k in full and k not in surv and surv.get(k) is None, k


def test_reading_an_absent_metric_names_it_and_the_outputs(both):
    """Downstream code (the tuning loss here) reading a metric the survival rollout does not
    compute fails at the read, naming the metric and the spec's outputs."""
    from hoap2_mjx.jobs.tune.objective import weighted_cost

    surv = both["survival"]
    assert isinstance(surv, Mt.Metrics) and surv.outputs == "survival"  # kept through jit / vmap / tree.map
    with pytest.raises(Mt.MetricAbsent) as e:
        weighted_cost(surv, {k: 1.0 for k in Mt.COST_TERMS})
    msg = str(e.value)
    assert "'cost_" in msg and "outputs='survival'" in msg and "outputs='full'" in msg
    with pytest.raises(Mt.MetricAbsent, match="'nope' is not a rollout metric"):
        both["full"]["nope"]


def test_spec_refuses_unknown_outputs_and_signals_without_full():
    with pytest.raises(ValueError, match="outputs='nope'"):
        R.RolloutSpec(outputs="nope")
    with pytest.raises(ValueError, match="need outputs='full'"):
        R.RolloutSpec(horizon=100, record_every=10, outputs="survival")
