"""Schedule tuning: gradient vs finite differences, NaN-gradient skipping, checkpoint/resume,
the tuned schedule as a run config, config validation.

Every rollout here goes through ONE compiled function, `tune.value_and_grad_fn(spec)` (reverse
mode with remat, 1 scenario, 600 steps): the finite differences evaluate the loss with it too.
An early step (t_start = 0.3 s, CoM pre-shift from t = 0) puts the obstacle impact (detected at
≈ 0.56 s) and the whole 30 ms damper window inside the 0.6 s horizon. Held-out evaluation
(a second compile of a forward rollout) is off here (heldout.n = 0).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hoap2_mjx.jobs import tune as T
from hoap2_mjx.config import ConfigError, load_config

# --- gradient check -------------------------------------------------------------------------
# float32 through contact: MJX's Newton solve with 1 iteration and an early-exit line search
# makes the loss piecewise smooth with small jumps, amplified by the closed loop after impact
# (measured: at the paper point D_omega = 100 the loss changes by ~1e-2 relative between two
# XLA compilations of the same rollout, and central differences at h = 1e-3 ... 1e-1 disagree
# with each other in sign). Over a short window after impact and with the damper in its stable
# range (D_omega <= 30), central differences at h = 0.01 ... 0.1 agree with each other to
# ~10-20 % and with jax.grad to 1-40 %. FD_STEP = 0.03 (in u, the sigmoid's argument: a 0.7 %
# change of a mid-range parameter) sits between the float32 resolution of the loss
# (eps * L / h ~ 2e-7, two orders below the derivatives measured here, ~1e-5 ... 1e-4) and the
# scale of the solver's jumps. The smooth terms used are those without a hard switch in the
# integrand (cop has `loaded`, torque a saturation spike at impact): DESIGN §5 expects poor FD
# agreement in float32 through contact, so the tolerance is what was measured, with margin.
# Measured at these points (seed-0 random directions): rel_err 0.26 / 0.08 / 0.006 (the first
# directional derivative is small: err / |grad| = 0.02 / 0.05 / 0.005), the same at XLA -O0
# (conftest) and -O2; at the paper's D_omega = 100 rel_err is 1.1 (wrong sign): chaotic, not tested.
# These points are checked with the whole-body momentum reading. With the default "crb" reading
# (the base absorbs the damper's reaction) the same points have no usable FD reference: central
# differences at h = 0.03 / 0.1 / 0.3 give -0.022 / -0.0008 / -0.0037 (point 0), 0.081 / 0.015 /
# -0.003 (point 1), -0.015 / -0.002 / 0.0005 (point 2), i.e. they disagree among themselves by
# 10-100x and in sign (measured, CPU, this config), so the loss is rough at u-scales <= 0.3 there.
# The crb path's derivatives are checked where the function is smooth instead: one control tick,
# jax.jvp vs central differences (test_controller.py).
FD_STEP = 0.03
FD_REL_TOL = 0.5  # |fd - ad| / max(|fd|, |ad|): agreement in magnitude and sign, 2x the worst seen
FD_POINTS = ({"D_omega": 10.0}, {"D_omega": 5.0, "damper_duration": 0.06},
             {"D_omega": 20.0, "damper_duration": 0.04})

TUNE_TOML = """
name = "test_tune"
base = "paper_obstacle"
tau = 0.005
duration = 0.6

[base_override.controller.step]
t_start = 0.3
t_shift_start = 0.0

[base_override.controller.schedule]
t_compliant = 0.45

[base_override.options]
momentum_reference = "whole_body"

[scenarios]
obstacle_height = [0.02, 0.02]
obstacle_offset = [-0.01, -0.01]
descent = [0.09, 0.09]
friction = [1.0, 1.0]

[train]
n = 1
seed = 0

[heldout]
n = 0
seed = 1

[weights]
tilt = 1.0
height = 1.0
lC_post = 1.0
dcm_err = 10.0
arm = 0.01

[optimizer]
lr = 0.05
clip_norm = 1.0
steps = 2

[checkpoint]
every = 1
"""


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("tune") / "tune_test.toml"
    p.write_text(TUNE_TOML)
    return p


@pytest.fixture(scope="module")
def cfg(cfg_path):
    return T.load_tune_config(cfg_path)


@pytest.fixture(scope="module")
def ctx(cfg):
    return T.make_context(cfg)


def test_gradient_matches_central_differences(cfg, ctx):
    sched = cfg.run.params.schedule
    points = [T.init_params(dataclasses.replace(sched, **p), cfg.params) for p in FD_POINTS]
    recs = T.gradient_check(cfg, points, h=FD_STEP, directions="random", seed=0, ctx=ctx)
    assert len(recs) == len(FD_POINTS)
    for r in recs:  # shown with -s or on failure: the measured agreement
        print(f"FD point {r['point']}: fd {r['fd']:.4g} ad {r['ad']:.4g} rel_err {r['rel_err']:.3f} "
              f"err/|grad| {r['err_over_grad_norm']:.3f}")
    for r in recs:
        assert math.isfinite(r["ad"]) and math.isfinite(r["fd"]), r
        assert r["ad"] != 0.0, r
        assert r["rel_err"] < FD_REL_TOL, {k: r[k] for k in ("point", "fd", "ad", "rel_err", "loss")}


def test_nan_gradient_is_skipped_and_counted(cfg, ctx):
    state = T.init_state(cfg)
    u0 = {k: float(v) for k, v in state.u.items()}
    opt0 = [np.asarray(x) for x in jax.tree.leaves(state.opt_state)]
    good = T.training_set(cfg)
    bad = dataclasses.replace(good, values={**good.values, "scenario.friction": jnp.full_like(
        good.values["scenario.friction"], jnp.nan)})  # poisons the solver
    rec = T.train_step(cfg, state, bad, ctx)
    assert rec["skipped"] and state.nan_skips == 1
    assert rec["grad_norm"] is None or not math.isfinite(rec["grad_norm"])
    assert {k: float(v) for k, v in state.u.items()} == u0  # nothing non-finite applied
    for a, b in zip(opt0, jax.tree.leaves(state.opt_state)):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert state.step == 1 and len(state.history) == 1


def test_checkpoint_resume_continues_with_identical_params(cfg, tmp_path):
    vg = T.value_and_grad_fn(T.make_context(cfg).spec)
    traces0 = T.TRACE_COUNT.get(vg.trace_key, 0)
    full = T.train(cfg, tmp_path / "full", progress=False)
    part = T.train(cfg, tmp_path / "part", progress=False, max_new_steps=1)
    assert part["interrupted"] and part["steps"] == 1
    ck = T.load_checkpoint(tmp_path / "part" / T.CHECKPOINT, cfg)
    assert ck.step == 1 and len(ck.history) == 1
    res = T.train(cfg, tmp_path / "part", resume=True, progress=False)
    assert res["resumed_from"] == 1 and res["steps"] == 2 and res["new_steps"] == 1
    a = T.load_checkpoint(tmp_path / "full" / T.CHECKPOINT, cfg)
    b = T.load_checkpoint(tmp_path / "part" / T.CHECKPOINT, cfg)
    assert a.step == b.step == 2
    for n in cfg.params.names:  # bitwise: same steps, same data, same compiled function
        assert float(a.u[n]) == float(b.u[n]), n
    for x, y in zip(jax.tree.leaves(a.opt_state), jax.tree.leaves(b.opt_state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert [r["loss"] for r in a.history] == [r["loss"] for r in b.history]
    assert full["nan_skips"] == 0 and all(r["loss"] is not None for r in a.history)
    # binary rates are reported per step (never differentiated); survival implies upright
    assert all(0.0 <= r["train_survival"] <= r["train_upright"] <= 1.0 for r in a.history)
    # one compiled function across steps and runs (traced at most once, by the first test)
    assert T.TRACE_COUNT.get(vg.trace_key, 0) - traces0 <= 1

    # the tuned schedule is a run config that load_config accepts, with the tuned values
    tuned = load_config(tmp_path / "full" / T.TUNED)
    for n in cfg.params.names:
        assert getattr(tuned.params.schedule, n) == pytest.approx(full["tuned"][n], rel=1e-6), n
        lo, hi = cfg.params.bounds[n]
        assert lo <= getattr(tuned.params.schedule, n) <= hi
    assert tuned.params.schedule.tau == 0.0  # validation and simulate use exact boundaries
    assert tuned.params.step.t_start == pytest.approx(0.3)  # the base override travels with it
    for f in ("history.json", "learning_curves.png", "heldout.json", "summary.json"):
        assert (tmp_path / "full" / f).is_file(), f


def test_annealed_tau_follows_the_schedule_without_recompiling(cfg, tmp_path):
    """tau_final: tau_k geometric from tau to tau_final, recorded per step; same compiled function."""
    ann = T.parse_tune_config({**cfg.raw, "tau_final": 0.003,
                               "optimizer": {**cfg.raw["optimizer"], "select": "last"}}, "ann.toml",
                              rel_to=Path(cfg.source).parent)
    assert ann.digest() != cfg.digest()  # a checkpoint of the constant-tau run does not resume here
    assert [ann.tau_at(k) for k in range(ann.optimizer.steps)] == pytest.approx([0.005, 0.003], rel=1e-6)
    vg = T.value_and_grad_fn(T.make_context(cfg).spec)
    T.train(cfg, tmp_path / "warm", progress=False, max_new_steps=1)  # traced here at the latest
    traces0 = T.TRACE_COUNT.get(vg.trace_key, 0)
    res = T.train(ann, tmp_path / "ann", progress=False)
    hist = T.load_checkpoint(tmp_path / "ann" / T.CHECKPOINT, ann).history
    assert [r["tau"] for r in hist] == pytest.approx([0.005, 0.003], rel=1e-6)
    assert res["steps"] == 2 and T.TRACE_COUNT.get(vg.trace_key, 0) == traces0
    with pytest.raises(ConfigError, match="select"):  # "best" would compare losses across tau
        T.parse_tune_config({**cfg.raw, "tau_final": 0.003}, "ann.toml", rel_to=Path(cfg.source).parent)


def test_tune_config_rejects_unknown_and_bad_keys(cfg_path):
    base = {"base": "paper_obstacle"}
    cases = [({**base, "optimizer": {"lrr": 0.1}}, "optimizer.lrr"),
             ({**base, "foo": 1}, "foo"),
             ({**base, "params": {"D_omga": [0.0, 10.0]}}, "params.D_omga"),
             ({**base, "weights": {"tilt": "high"}}, "weights.tilt"),
             ({**base, "scenarios": {"obstacle_height": [0.04, 0.01]}}, "scenarios.obstacle_height"),
             ({**base, "heldout": {"seed": 0}, "train": {"seed": 0}}, "heldout.seed"),
             ({**base, "tau": 0.001}, "tau"),
             ({**base, "params": {"D_omega": [-1.0, 10.0]}}, "params.D_omega"),
             ({**base, "base_override": {"controller": {"step": {"lenght": 0.1}}}}, "controller.step.lenght")]
    for data, key in cases:
        with pytest.raises(ConfigError) as e:
            T.parse_tune_config(data, "t.toml")
        msg = str(e.value)
        assert key in msg and "\n" not in msg, (key, msg)
    assert T.load_tune_config(cfg_path).train.n == 1


def test_packaged_tune_configs_load_from_any_folder(tmp_path, monkeypatch):
    """`hoap2-mjx tune tune_default` worked only from the repository root: the tune configs are
    packaged like the run configs and load by bare name from anywhere."""
    monkeypatch.chdir(tmp_path)
    for name in ("tune_default", "tune_gpu"):
        cfg = T.load_tune_config(name)
        assert cfg.name == name and cfg.run.name == "paper_obstacle"
