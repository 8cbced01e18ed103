"""The truncated loss with terminal viability terms (`RolloutSpec.loss_cut`,
`[objective] cut_after_touchdown`): its terms against their definitions, on a constructed state
and on a recorded rollout of tune_smoke's run (the default robot, an early step: the impact at
~0.56 s inside a 0.6 s horizon).

One compiled function: the recorded rollout with the cut and the same horizon read through
`cost_cuts` (the truncated integrals of `tune diagnose`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hoap2_mjx.config.tune import load_tune_config
from hoap2_mjx.jobs.tune import specs
from hoap2_mjx.sim import metrics
from hoap2_mjx.sim.engine import Engine, to_numpy

# float32 sums of the same integrand in the same order: the cut loss and the cut read of
# cost_cuts are the same accumulation (bitwise seen); a value recomputed from recorded
# signals in float64 differs by float32 rounding of its inputs
SAME_SUM_RTOL = 1e-6
RECOMPUTED_RTOL = 1e-4
CANCEL_ULPS = 4  # float32 roundings of R_zz in 1 − R_zz (tilt_end, below)
CUT = 0.03  # s after touchdown: inside tune_smoke's 0.6 s horizon (touchdown ~0.56 s)


def _sat(q, ref):
    x = (np.asarray(q, np.float64) / ref) ** 2
    return x / (1.0 + x)


def test_terminal_terms_are_their_definitions():
    fc = metrics.FallCriteria()
    cos_max = np.cos(np.deg2rad(fc.max_tilt_deg))
    # at each reference size the term is exactly 1/2; far inside the support capture is ~0
    Rzz = 1.0 - metrics.TILT_END_REF * (1.0 - cos_max)
    t = metrics.terminal_terms(fc, dcm_margin=np.float32(0.05), l_C=np.array([metrics.LC_END_REF, 0.0, 0.0]),
                               torso_Rzz=np.float32(Rzz),
                               torso_omega_xy=np.array([0.0, metrics.TILT_RATE_END_REF]))
    assert set(t) == set(metrics.TERMINAL_TERMS)
    for k in ("lC_end", "tilt_end", "tilt_rate_end"):
        assert float(t[k]) == pytest.approx(0.5, rel=1e-5), k
    assert float(t["capture"]) < 1e-6
    # outside the support: q = s·softplus(−m/s) ≈ −m for |m| >> s
    m = -0.04
    q = metrics.SOFT_COP_SCALE * np.log1p(np.exp(-m / metrics.SOFT_COP_SCALE))
    t = metrics.terminal_terms(fc, dcm_margin=np.float32(m), l_C=np.zeros(3), torso_Rzz=np.float32(1.0),
                               torso_omega_xy=np.zeros(2))
    assert float(t["capture"]) == pytest.approx(_sat(q, metrics.CAPTURE_REF), rel=1e-5)
    assert float(t["lC_end"]) == 0.0 and float(t["tilt_end"]) == 0.0 and float(t["tilt_rate_end"]) == 0.0
    # bounded: a blow-up's magnitude weighs like a fall (1), never more
    t = metrics.terminal_terms(fc, dcm_margin=np.float32(-1e6), l_C=np.full(3, 1e18), torso_Rzz=np.float32(-1.0),
                               torso_omega_xy=np.full(2, 1e9))
    assert all(0.99 < float(v) <= 1.0 for v in t.values())


@pytest.fixture(scope="module")
def recorded():
    cfg = load_tune_config("tune_smoke")
    eng = Engine.get(cfg.run.joints)
    spec = dataclasses.replace(specs.forward_spec(cfg, eng.dt), record_every=1, loss_cut=CUT, cost_cuts=(CUT,))
    met, sig = eng.single(spec)(cfg.run.params, cfg.run.scenario, cfg.run.fall)
    return cfg, to_numpy(met), to_numpy(sig)


def test_cut_loss_integrals_are_the_horizon_cut_at_touchdown_plus_cut(recorded):
    """cost_<term> of the cut loss == the same horizon read through cost_cuts (one rollout)."""
    _, m, _ = recorded
    assert bool(m["touched"]) and float(m["t_td"]) + CUT < 0.6, "the cut must fall inside the horizon"
    for k in metrics.COST_TERMS:
        np.testing.assert_allclose(m[f"cost_{k}"], m[f"cost_cut_{k}"][0], rtol=SAME_SUM_RTOL, atol=0, err_msg=k)


def test_terminal_terms_read_the_state_at_the_cut(recorded):
    """tilt_end, tilt_rate_end and lC_end are their definitions on the recorded state of the
    first step with t ≥ t_td + cut (the torso's R_zz from the free joint's quaternion)."""
    cfg, m, s = recorded
    i = int(np.argmax(s["time"] >= float(m["t_td"]) + CUT))
    assert s["time"][i] >= float(m["t_td"]) + CUT > s["time"][i - 1]
    w, x, y, z = np.asarray(s["qpos"][i, 3:7], np.float64)
    Rzz = 1.0 - 2.0 * (x * x + y * y)
    cos_max = np.cos(np.deg2rad(float(cfg.run.fall.max_tilt_deg)))
    # 1 − R_zz of a nearly upright torso cancels in float32: R_zz carries ~eps32 of rounding (the
    # rollout forms it from MJX's xmat), i.e. eps32 / (1 − cos θ_max) in the normalised term
    # (measured 3.6e-7 on a Zen 5 CPU)
    cancel_atol = CANCEL_ULPS * np.finfo(np.float32).eps / (1 - cos_max)
    np.testing.assert_allclose(m["cost_tilt_end"], _sat((1 - Rzz) / (1 - cos_max), metrics.TILT_END_REF),
                               rtol=RECOMPUTED_RTOL, atol=cancel_atol)
    np.testing.assert_allclose(m["cost_lC_end"], _sat(np.linalg.norm(s["l_C"][i]), metrics.LC_END_REF),
                               rtol=RECOMPUTED_RTOL)
    assert 0.0 <= float(m["cost_tilt_rate_end"]) < 1.0 and 0.0 <= float(m["cost_capture"]) < 1.0
