"""Replicas: seeded perturbations per cell (sim/replicas.py), the [perturb] table of a sweep,
Wilson intervals, size 0 = the unperturbed rollout bitwise, the blow-up mark through a rollout."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hoap2_mjx import config as C
from hoap2_mjx.jobs import sweep
from hoap2_mjx.outputs import maps
from hoap2_mjx.sim import batch, cases, replicas
from hoap2_mjx.sim import metrics as Mt

# the tabulated 95 % Wilson intervals (Wilson 1927; e.g. Newcombe 1998, Table I): 3/10, 0/4, 4/4
WILSON_TABLE = {(3, 10): (0.1078, 0.6032), (0, 4): (0.0, 0.4899), (4, 4): (0.5101, 1.0)}
WILSON_TOL = 5e-4  # the table's 4 decimals

TINY = {  # test_sweep's tiny sweep (0.3 s: no step yet, fast), its replicas below
    "name": "tiny", "base": "paper_obstacle", "chunk_size": 2, "duration": 0.3,
    "axes": {"scenario.obstacle_height": {"values": [0.0, 0.02]},
             "controller.step.descent": {"values": [0.09]}},
    "schedules": {"no_damping": {"preset": "paper_obstacle_nodamping"},
                  "paper": {"preset": "paper_obstacle"}},
}
ZERO = {f: 0.0 for f in replicas.SIZE_FIELDS}


def test_wilson_interval_matches_the_table():
    for (k, n), (lo, hi) in WILSON_TABLE.items():
        p, l, h = replicas.wilson(k, n)
        assert p == k / n and abs(l - lo) < WILSON_TOL and abs(h - hi) < WILSON_TOL, (k, n)
    assert replicas.straddles(*replicas.wilson(2, 4)[1:]) and not replicas.straddles(*replicas.wilson(0, 8)[1:])
    up, down = replicas.separated(*replicas.wilson(8, 8)[1:], *replicas.wilson(0, 8)[1:])
    assert up and not down


def test_draws_are_seeded_by_cell_and_replica_only():
    pert = replicas.Perturb(replicas=4, seed=7)
    a = replicas.draws(pert, [5, 5, 9], [0, 1, 0])
    b = replicas.draws(pert, [9], [0])  # the same row in another chunk / order
    for k in a:
        assert a[k][2] == b[k][0], k
        assert a[k][0] != a[k][1], k  # another replica, another draw
    c = replicas.draws(dataclasses.replace(pert, seed=8), [5], [0])
    assert all(c[k][0] != a[k][0] for k in a)


def test_expand_writes_the_perturbations_and_size_zero_writes_nothing():
    cfg = C.default_config()
    cs = cases.Cases({"scenario.obstacle_height": np.array([0.0, 0.02], np.float32)})
    rows, case_id, rep = replicas.expand(cs, cfg.params, cfg.scenario, replicas.Perturb(replicas=3))
    assert len(rows) == 6 and list(case_id) == [0, 0, 0, 1, 1, 1] and list(rep) == [0, 1, 2] * 2
    h = rows.values["scenario.obstacle_height"]
    assert np.all(h[:3] == 0.0)  # flat ground stays flat
    assert np.all(np.abs(h[3:] - 0.02) <= 0.001 + 1e-7) and len(set(h[3:])) == 3
    mu = rows.values["scenario.friction"]
    assert np.all(np.abs(mu - 1.0) <= 0.1 + 1e-7)
    assert set(np.unique(rows.values["scenario.touchdown_latency"])) <= {0.0, 1.0}
    zero, _, _ = replicas.expand(cs, cfg.params, cfg.scenario, replicas.Perturb(replicas=3, **ZERO))
    assert list(zero.values) == ["scenario.obstacle_height"]  # no leaf written
    np.testing.assert_array_equal(zero.values["scenario.obstacle_height"], np.repeat(np.float32([0.0, 0.02]), 3))


def test_case_probability_counts_each_cases_replicas():
    k, p, lo, hi = replicas.case_probability([1, 0, 1, 1, 1, 1, 0, 0], np.repeat([0, 1], 4), 2)
    np.testing.assert_array_equal(k, [3, 2])
    np.testing.assert_array_equal(p, [0.75, 0.5])
    np.testing.assert_array_equal((lo, hi), replicas.wilson(np.array([3, 2]), 4)[1:])


@pytest.mark.parametrize("patch, needle", [
    ({"replicas": 0}, "'perturb.replicas'"),
    ({"frction": 0.1}, "unknown key 'perturb.frction'"),
    ({"friction": -0.1}, "'perturb.friction'"),
    ({"touchdown_latency": 1.5}, "'perturb.touchdown_latency'"),
    ({"replicas": 2.5}, "'perturb.replicas'"),
])
def test_bad_perturb_tables_give_one_line_errors(patch, needle):
    with pytest.raises(C.ConfigError) as e:
        sweep.parse_sweep({**TINY, "perturb": patch}, "bad.toml")
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.fixture(scope="module")
def run_tiny():
    """perturb table -> metrics of every rollout of the tiny sweep (one compiled chunk function:
    the batch shape is the chunk size, the same for every replica count)."""
    base = sweep.parse_sweep(TINY, "tiny.toml")
    eng = sweep.Engine.get(base.base.joints)
    f = sweep.chunk_function(base, eng)

    def run(perturb=None, fall=None):
        sw = sweep.parse_sweep({**TINY, **({"perturb": perturb} if perturb is not None else {})}, "t.toml")
        fn = f if fall is None else batch.evaluator(sweep.chunk_spec(sw, eng), fall, eng)
        return sw, batch.evaluate(fn, lambda ids: sweep.rollout_inputs(sw, ids), sw.n_rollouts, sw.chunk_size)

    return run


def test_a_perturbation_of_size_zero_is_todays_rollout_bitwise(run_tiny):
    """Every replica of size 0 is the unperturbed cell, bitwise. The unperturbed cells are laid
    out as the replicas are (cell i at the rows of its replicas): a row's last bits may depend on
    its position in a small chunk (measured at chunk 2, 6.6e-6 relative in peak |l_C|)."""
    sw0, _ = run_tiny()
    sw, zero = run_tiny({"replicas": 3, **ZERO})
    assert sw0.n_rollouts == 4 and sw.n_rollouts == 12
    eng = sweep.Engine.get(sw.base.joints)
    today = batch.evaluate(sweep.chunk_function(sw0, eng), lambda ids: sweep.cell_inputs(sw0, ids // 3),
                           sw.n_rollouts, sw.chunk_size)
    for k in Mt.SURVIVAL_METRICS:
        np.testing.assert_array_equal(zero[k], today[k], err_msg=k)
    # replicas are rows of the batch: one compiled chunk function served both
    eng = sweep.Engine.get(sw.base.joints)
    assert eng.batched(sweep.chunk_spec(sw, eng))._cache_size() == 1


def test_replicas_are_reproducible_and_perturbed(run_tiny):
    pert = {"replicas": 2, "seed": 3, "joint_angle": 0.005, "joint_speed": 0.05}
    sw, a = run_tiny(pert)
    _, b = run_tiny(pert)
    _, c = run_tiny({**pert, "seed": 4})
    for k in Mt.SURVIVAL_METRICS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # same seed, same result
    # the start-state noise moves the robot: every rollout's end speed differs from its twin's
    v = a["final_com_speed"].reshape(-1, 2)
    assert np.all(v[:, 0] != v[:, 1]) and np.all(a["final_com_speed"] != c["final_com_speed"])
    assert not a["fallen"].any()  # encoder-level noise does not topple a standing robot


def test_the_blowup_mark_through_the_rollout(run_tiny):
    """A criterion every state meets (|τ| > 1 mN·m, torso below 1 m) marks each rollout a
    blow-up at its first step: never survived, never a silent fall, fall mode BLOWUP."""
    for patch in ({"blowup_torque": 1e-3}, {"blowup_torso_z": 1.0}):
        _, m = run_tiny(fall=dataclasses.replace(Mt.FallCriteria(), **patch))
        assert m["blowup"].all() and not m["survived"].any() and not m["diverged"].any(), patch
        assert np.all(m["cause"] == Mt.Cause.BLOWUP) and np.all(m["fall_mode"] == Mt.FallMode.BLOWUP)
        assert np.all(m["t_fall"] == 0.0)


def test_replica_sweep_results_and_maps(tmp_path):
    sw = sweep.parse_sweep({**TINY, "perturb": {"replicas": 2}}, "t.toml")
    ds = sweep.open_results(sweep.run_sweep(sw, tmp_path / "r", progress=False).parent)
    assert ds["survived"].dims[-1] == "replica" and ds["survived"].shape == sw.shape + (2,)
    assert ds["survival_p"].shape == sw.shape and ds.attrs["replicas"] == 2
    # the draws kept per rollout are the ones rollout_cases gives, paired over the schedules
    drawn = sweep.rollout_cases(sw, np.arange(sw.n_rollouts)).values["scenario.friction"]
    np.testing.assert_array_equal(ds["perturb_friction"].values.ravel(), drawn)
    np.testing.assert_array_equal(ds["perturb_friction"].values[0], ds["perturb_friction"].values[1])
    p, lo, hi = replicas.wilson(ds["survived"].sum("replica").values, 2)
    np.testing.assert_array_equal(ds["survival_lo"].values, lo)
    # two free axes for a map: the tiny sweep has one non-trivial axis, add the replica-free one
    s = maps.rate_summary(ds)
    assert s["paper"]["rollouts"] == 4 and s["paper"]["replicas"] == 2
    lo_r, hi_r = s["paper"]["survival_interval"]
    assert lo_r <= s["paper"]["survival_rate"] <= hi_r
    assert sum(s["paper"]["fall_modes"].values()) == 4 and s["paper"]["blowups"] == 0
    assert s["paper"]["vs_no_damping"]["counted"] == "intervals separate"
    files = maps.survival_maps(ds, tmp_path / "maps", "obstacle_height", "descent", fmt=("png",))
    assert {f.name for f in files} >= {"survival_obstacle_height_descent.png",
                                       "fall_mode_obstacle_height_descent.png", "summary.json"}
    assert json.loads((tmp_path / "maps" / "summary.json").read_text())["schedules"] == s
