"""Schedule tuning: gradient vs finite differences, NaN-gradient skipping, checkpoint/resume,
the tuned schedule as a run config, config validation; the forward split and truncation against
the derivative over the whole horizon, the zeroth-order / blended estimators against central differences, model selection
that never reads the test split, the fall-time penalty, the race's interval.

The rollouts here go through three compiled functions: `tune.value_and_grad_fn(spec)` of the
test config (reverse mode with remat, 1 scenario, 600 steps, untaped before 0.25 s, a truncation
cut at 0.52 s; the finite differences evaluate the loss with it too), one forward
`case_losses_fn` (the zeroth-order test) and its forward-mode derivative (the split's identity). An early step
(t_start = 0.3 s, CoM pre-shift from t = 0) puts the obstacle impact (detected at ≈ 0.56 s) and
the whole 30 ms damper window inside the 0.6 s horizon; the earliest possible touchdown is
t_start + arm_time = 0.32 s, so the untaped prefix and the cut at 0.52 s precede everything the
tuned fields act on. Held-out and validation evaluation (a compile of a forward rollout) is off
here (heldout.n = 0) or replaced by a recording stand-in (the selection test).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hoap2_mjx.jobs import tune as T
from hoap2_mjx.jobs.tune import estimators, specs
from hoap2_mjx.jobs.tune.objective import TRACE_COUNT, case_losses_fn, heldout_set, make_context, training_set, validation_set, value_and_grad_fn
from hoap2_mjx.jobs.tune.params import init_params
from hoap2_mjx.jobs.tune.race import wilson
from hoap2_mjx.jobs.tune.rank import spearman
from hoap2_mjx.jobs.tune.train import init_state, load_checkpoint, select_params, train_step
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
# These points are checked with the whole-body momentum reading, on the `webots` body with the
# 25 joints held (the test config pins both): on the default body (authors_as_run, 20 joints)
# point 1 measured rel_err 0.62, so the smooth points there are still to be found. With the default "crb" reading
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

# the FD points below were measured on this robot (the MJCF's Webots body, 25 joints held)
[base_override.scenario]
body_model = "webots"

[base_override.sim]
joints = "held"

[objective]
grad_from = 0.25    # s: untaped prefix (the earliest touchdown is 0.32 s)
window = 0.27       # s: truncation cut at 0.25 + 0.27 = 0.52 s, before the detected touchdown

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
    return make_context(cfg)


def test_gradient_matches_central_differences(cfg, ctx):
    sched = cfg.run.params.schedule
    points = [init_params(dataclasses.replace(sched, **p), cfg.params) for p in FD_POINTS]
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
    state = init_state(cfg)
    u0 = {k: float(v) for k, v in state.u.items()}
    opt0 = [np.asarray(x) for x in jax.tree.leaves(state.opt_state)]
    good = training_set(cfg)
    bad = dataclasses.replace(good, values={**good.values, "scenario.friction": jnp.full_like(
        good.values["scenario.friction"], jnp.nan)})  # poisons the solver
    rec = train_step(cfg, state, bad, ctx)
    assert rec["skipped"] and state.nan_skips == 1
    assert rec["grad_norm"] is None or not math.isfinite(rec["grad_norm"])
    assert {k: float(v) for k, v in state.u.items()} == u0  # nothing non-finite applied
    for a, b in zip(opt0, jax.tree.leaves(state.opt_state)):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert state.step == 1 and len(state.history) == 1


def test_checkpoint_resume_continues_with_identical_params(cfg, tmp_path):
    vg = value_and_grad_fn(make_context(cfg).spec)
    traces0 = TRACE_COUNT.get(vg.trace_key, 0)
    full = T.train(cfg, tmp_path / "full", progress=False)
    part = T.train(cfg, tmp_path / "part", progress=False, max_new_steps=1)
    assert part["interrupted"] and part["steps"] == 1
    ck = load_checkpoint(tmp_path / "part" / T.CHECKPOINT, cfg)
    assert ck.step == 1 and len(ck.history) == 1
    res = T.train(cfg, tmp_path / "part", resume=True, progress=False)
    assert res["resumed_from"] == 1 and res["steps"] == 2 and res["new_steps"] == 1
    a = load_checkpoint(tmp_path / "full" / T.CHECKPOINT, cfg)
    b = load_checkpoint(tmp_path / "part" / T.CHECKPOINT, cfg)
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
    assert TRACE_COUNT.get(vg.trace_key, 0) - traces0 <= 1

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
    vg = value_and_grad_fn(make_context(cfg).spec)
    T.train(cfg, tmp_path / "warm", progress=False, max_new_steps=1)  # traced here at the latest
    traces0 = TRACE_COUNT.get(vg.trace_key, 0)
    res = T.train(ann, tmp_path / "ann", progress=False)
    hist = load_checkpoint(tmp_path / "ann" / T.CHECKPOINT, ann).history
    assert [r["tau"] for r in hist] == pytest.approx([0.005, 0.003], rel=1e-6)
    assert res["steps"] == 2 and TRACE_COUNT.get(vg.trace_key, 0) == traces0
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


# --- issue 13: forward split, estimators, selection, fall penalty -------------------------------
# The forward split runs the first grad_from steps on stop_gradient(params): exact when nothing
# differentiated acts before (the tuned fields act only after the latched touchdown, which cannot
# come before t_start + arm_time = 0.32 s here), and so is the truncation cut at 0.52 s. So the
# split, truncated reverse-mode gradient equals the derivative of the loss of the whole untaped,
# uncut horizon, here taken in forward mode (jax.jvp, one tangent per coordinate) through the
# forward function the zeroth-order test compiles anyway (a second reverse-mode compile of the
# full tape cost ~150 s on 2 cores, the jvp ~100 s). The two are separate compilations of the
# same float32 arithmetic: measured loss 0.0961959 vs 0.0961918 (4e-5 relative) and
# |dg| / |g| = 1.7e-4; the tolerances leave 5x margin. A missing or doubled term is O(1).
SPLIT_LOSS_RTOL = 2e-4
SPLIT_REL_TOL = 1e-3
# Zeroth order with P = d orthonormal directions scaled to norm sqrt(d) and sigma = FD_STEP / sqrt(d)
# is, by algebra, the vector of central differences at h = FD_STEP along those directions:
# g_ZO . q_p = fd_p exactly (float32 losses, float64 sums). ZO_IDENTITY_TOL is float32 round-off.
ZO_IDENTITY_TOL = 1e-5


@pytest.fixture(scope="module")
def split_point(cfg, ctx):
    """(u, loss, grads) of the split gradient at FD point 0 (shared by the identity and blend tests)."""
    u = init_params(dataclasses.replace(cfg.run.params.schedule, **FD_POINTS[0]), cfg.params)
    (loss, aux), g = value_and_grad_fn(ctx.spec)(u, training_set(cfg), ctx)
    return u, float(loss), {n: float(v) for n, v in g.items()}


def test_forward_split_gradient_equals_the_full_horizon_derivative(cfg, ctx, split_point):
    """grad_from / window in the training spec (0.25 s untaped, one cut at 0.52 s) change nothing:
    the split gradient equals the forward-mode derivative of the loss over the whole horizon,
    with no stop_gradient anywhere (grad_from = 0, window = 0)."""
    from hoap2_mjx.jobs.tune.train import forward_context

    assert ctx.spec.grad_from == 250 and ctx.spec.window == 270
    fctx = forward_context(cfg, ctx)
    assert fctx.spec.grad_from == 0 and fctx.spec.window == 0  # the whole horizon, no cut
    u, loss, g = split_point
    names = list(cfg.params.names)
    fn = case_losses_fn(fctx.spec)
    batch = training_set(cfg)
    u11 = {n: jnp.full((1, 1), u[n], jnp.float32) for n in names}  # (λ = 1, N = 1)

    @jax.jit
    def coordinate_derivatives(u11):
        def along(e):
            tangent = {n: jnp.full((1, 1), e[j]) for j, n in enumerate(names)}
            return jax.jvp(lambda v: fn(v, batch, fctx)["loss"][0, 0], (u11,), (tangent,))
        return jax.vmap(along)(jnp.eye(len(names), dtype=jnp.float32))

    losses, g0 = coordinate_derivatives(u11)
    g0 = {n: float(v) for n, v in zip(names, g0)}
    norm = math.sqrt(sum(v * v for v in g0.values()))
    diff = math.sqrt(sum((g[n] - g0[n]) ** 2 for n in g0))
    print(f"split vs whole horizon: loss {loss:.9g} / {float(losses[0]):.9g}, |dg| / |g| = {diff / norm:.2e}")
    assert loss == pytest.approx(float(losses[0]), rel=SPLIT_LOSS_RTOL)
    assert norm > 0 and diff / norm < SPLIT_REL_TOL, (g, g0)


def test_blended_estimator_mean_matches_central_differences(cfg, ctx, split_point):
    """Zeroth order through the forward case_losses function on the same scenario: with P = d
    orthonormal directions it reproduces the central differences along them (identity), and the
    blend of it with the first-order gradient (one case: equal weights) agrees with central
    differences along the FD test's random direction to FD_REL_TOL (D_omega = 10: smooth case)."""
    from hoap2_mjx.jobs.tune.train import forward_context

    u, _, g_fo = split_point
    names = list(cfg.params.names)
    d = len(names)
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    eps = (math.sqrt(d) * q)[None]  # (N = 1, P = d, d)
    zcfg = dataclasses.replace(cfg, objective=dataclasses.replace(cfg.objective, n_pairs=d,
                                                                   sigma=FD_STEP / math.sqrt(d)))
    batch = training_set(cfg)
    # clip: the first-order estimate's per-case clip; the blend must weigh the unclipped samples
    loss, aux, g, info = estimators.estimate(zcfg, u, batch, ctx, forward_context(cfg, ctx), rng, "blend", eps=eps,
                                             clip=1e-9)
    zo = np.asarray(info["mean_zo"])
    fo = np.asarray([g_fo[n] for n in names])
    np.testing.assert_allclose(info["mean_fo"], fo, rtol=1e-6)  # unclipped (|fo| >> 1e-9)
    assert info["w_fo"] == [0.5] * d  # one case: no variance to weigh by
    np.testing.assert_allclose(np.asarray([float(g[n]) for n in names]), 0.5 * (fo + zo), rtol=1e-6)
    # identity: g_ZO . q_p equals the central difference along q_p (the same compiled function)
    fn = case_losses_fn(forward_context(cfg, ctx).spec)
    x = np.asarray([float(u[n]) for n in names])
    sigma = zcfg.objective.sigma
    U = np.concatenate([x + sigma * eps[0], x - sigma * eps[0]])  # (2d, d): the estimator's inputs, h = FD_STEP
    out = fn({n: jnp.asarray(U[:, j:j + 1], jnp.float32) for j, n in enumerate(names)}, batch,
             forward_context(cfg, ctx))
    lo = np.asarray(out["loss"][:, 0], np.float64)
    fd_q = (lo[:d] - lo[d:]) / (2 * FD_STEP)  # central differences along the rows q_p
    np.testing.assert_allclose(q @ zo, fd_q, rtol=ZO_IDENTITY_TOL, atol=ZO_IDENTITY_TOL * np.abs(fd_q).max())
    # the blend along the FD test's direction (seed-0 random unit vector) vs central differences
    v = np.random.default_rng(0).standard_normal(d)
    v /= np.linalg.norm(v)
    U = np.stack([x + FD_STEP * v, x - FD_STEP * v] + [x] * (2 * d - 2))  # padded to the compiled (2d, 1)
    out = fn({n: jnp.asarray(U[:, j:j + 1], jnp.float32) for j, n in enumerate(names)}, batch,
             forward_context(cfg, ctx))
    fd = float(out["loss"][0, 0] - out["loss"][1, 0]) / (2 * FD_STEP)
    bl = float(np.dot([float(g[n]) for n in names], v))
    print(f"blend along v: {bl:.4g}, fd {fd:.4g}, first order {float(fo @ v):.4g}, zeroth order {float(zo @ v):.4g}")
    assert abs(bl - fd) / max(abs(bl), abs(fd), 1e-12) < FD_REL_TOL


def test_blend_weights_follow_the_measured_variances():
    """Minimum-variance weights per parameter with the covariance term (synthetic per-case
    estimates), measured on the other fold: the exact formula, and a chaotic first-order case
    (norm 1e9) moves the weight of the other fold's mean to the zeroth-order estimate."""
    from hoap2_mjx.jobs.tune.estimators import blend_weights

    rng = np.random.default_rng(1)
    n = 64
    g_fo = rng.normal([1.0, -2.0], [0.1, 1.0], size=(n, 2))
    g_zo = rng.normal([1.2, -1.5], [0.5, 0.2], size=(n, 2))
    g_zo[:, 0] += 0.5 * (g_fo[:, 0] - 1.0)  # correlated errors on parameter 0
    ok = np.ones(n, bool)
    odd = np.arange(n) % 2 == 1
    x, y = g_fo[odd], g_zo[odd]
    m = odd.sum()
    v_fo, v_zo = x.var(0, ddof=1) / m, y.var(0, ddof=1) / m
    c = np.sum((x - x.mean(0)) * (y - y.mean(0)), axis=0) / (m - 1) / m
    np.testing.assert_allclose(blend_weights(g_fo, g_zo, odd), np.clip((v_zo - c) / (v_fo + v_zo - 2 * c), 0, 1),
                               rtol=1e-12)
    b = estimators.blend(g_fo, ok, g_zo, ok)
    w0, w1 = blend_weights(g_fo, g_zo, odd), blend_weights(g_fo, g_zo, ~odd)  # fold 0's, fold 1's weights
    ev = w0 * g_fo[~odd].mean(0) + (1 - w0) * g_zo[~odd].mean(0)
    od = w1 * g_fo[odd].mean(0) + (1 - w1) * g_zo[odd].mean(0)
    np.testing.assert_allclose(b["grad"], 0.5 * (ev + od), rtol=1e-12)
    assert b["w_fo"][0] > 0.9 and b["w_fo"][1] < 0.1  # the lower-variance estimator dominates
    g_fo[3] = [1e9, -1e9]  # one chaotic case (fold 1): fold 0's mean is weighed by fold 1's variances
    w = blend_weights(g_fo, g_zo, odd)
    assert np.all(w < 1e-6)


# A chaotic first-order estimator (synthetic, ground truth known): most cases sit just below the
# true slope, one in ten jumps far above it (mean exact, heavy right tail); the zeroth order is
# unbiased with moderate noise. Weights measured on the same cases as the means fall exactly when
# the mean is high, which biases the blend (measured: -0.40 of a slope of 1 at N = 16); measured on
# the other fold they are independent of the mean they weigh. BLEND_TRIALS draws of N cases; the
# bias bound is BLEND_BIAS_SE standard errors of the cross-fitted mean, and the measured bias of the
# same-sample weights is far outside it.
BLEND_TRIALS = 4000
BLEND_BIAS_SE = 4.0
BLEND_VAR_FACTOR = 0.25  # the blend's variance / the chaotic first order's, N = 64 (measured 0.06; 0.58 at N = 16)


@pytest.mark.parametrize("n_cases", [16, 64])
def test_cross_fitted_blend_is_unbiased_where_same_sample_weights_are_not(n_cases):
    from hoap2_mjx.jobs.tune.estimators import _mean_var

    rng = np.random.default_rng(7)
    p, jump = 0.1, 20.0
    cross, same, fo, zo = [], [], [], []
    ok = np.ones(n_cases, bool)
    for _ in range(BLEND_TRIALS):
        chaos = rng.random(n_cases) < p
        g_fo = (1.0 + np.where(chaos, jump, -p * jump / (1 - p)) + rng.normal(0, 0.1, n_cases))[:, None]
        g_zo = (1.0 + rng.normal(0, 1.0, n_cases))[:, None]
        cross.append(estimators.blend(g_fo, ok, g_zo, ok)["grad"][0])
        (m_fo, v_fo), (m_zo, v_zo) = _mean_var(g_fo, ok), _mean_var(g_zo, ok)
        w = v_zo / (v_fo + v_zo)
        same.append(float((w * m_fo + (1 - w) * m_zo)[0]))
        fo.append(float(m_fo[0]))
        zo.append(float(m_zo[0]))
    cross, same = np.asarray(cross), np.asarray(same)
    se = cross.std() / math.sqrt(BLEND_TRIALS)
    print(f"N={n_cases}: bias cross-fitted {cross.mean() - 1:.4f} (se {se:.4f}), same-sample "
          f"{same.mean() - 1:.4f}; variance cross {cross.var():.3f}, first order {np.var(fo):.3f}, "
          f"zeroth order {np.var(zo):.3f}")
    assert abs(cross.mean() - 1.0) < BLEND_BIAS_SE * se
    assert same.mean() - 1.0 < -BLEND_BIAS_SE * (same.std() / math.sqrt(BLEND_TRIALS))  # biased low
    assert cross.var() < np.var(fo)  # the blend never does worse than the chaotic estimator alone
    if n_cases >= 64:
        assert cross.var() < BLEND_VAR_FACTOR * np.var(fo)


BLEND_PRIOR_VAR_FACTOR = 1.25  # with a prior of earlier batches: variance / the better estimator's (measured 1.00)


def test_blend_prior_of_earlier_batches_gives_the_better_estimators_variance():
    """With few cases per fold (N = 8: folds of 4) the other fold rarely holds a chaotic case, so
    cross-fitting alone weighs a chaotic fold by the first order. Pooling the per-case statistics
    of 10 earlier, independent batches (the training loop's prior) keeps the blend unbiased and
    brings its variance to the better (here zeroth-order) estimator's."""
    from hoap2_mjx.jobs.tune.estimators import case_stats, pool_stats

    rng = np.random.default_rng(7)
    p, jump, n = 0.1, 20.0, 8
    ok = np.ones(n, bool)

    def draw():
        chaos = rng.random(n) < p
        return ((1.0 + np.where(chaos, jump, -p * jump / (1 - p)) + rng.normal(0, 0.1, n))[:, None],
                (1.0 + rng.normal(0, 1.0, n))[:, None])

    out, zo = [], []
    for _ in range(BLEND_TRIALS):
        prior = pool_stats([case_stats(*draw(), ok) for _ in range(10)])
        g_fo, g_zo = draw()
        out.append(estimators.blend(g_fo, ok, g_zo, ok, prior=prior)["grad"][0])
        zo.append(float(g_zo.mean()))
    out = np.asarray(out)
    print(f"N={n} with prior: bias {out.mean() - 1:.4f}, variance {out.var():.3f} (zeroth order {np.var(zo):.3f})")
    assert abs(out.mean() - 1.0) < BLEND_BIAS_SE * out.std() / math.sqrt(BLEND_TRIALS)
    assert out.var() < BLEND_PRIOR_VAR_FACTOR * np.var(zo)


def test_zeroth_order_recovers_a_linear_gradient():
    rng = np.random.default_rng(1)
    # a linear loss: P = d orthogonal directions (estimators.directions) recover its gradient exactly
    grad = np.array([0.3, -1.0, 2.0])
    eps = estimators.directions(rng, 5, 3, 3, "orthogonal")
    x = np.zeros(3)
    lp, lm = (x + 0.1 * eps) @ grad, (x - 0.1 * eps) @ grad  # (N, P)
    g_zo, ok_zo = estimators.zeroth_order(lp, lm, eps, 0.1)
    assert ok_zo.all()
    # exact only for the sqrt(d)-scaled orthonormal set; chi norms: unbiased, so compare the mean of many
    many = estimators.directions(rng, 4000, 3, 3, "orthogonal")
    gm, _ = estimators.zeroth_order(many @ grad * 0.1, -(many @ grad) * 0.1, many, 0.1)
    np.testing.assert_allclose(gm.mean(0), grad, atol=0.05)


def test_test_split_never_enters_selection(cfg, tmp_path, monkeypatch):
    """Selection and early stopping read only the validation split: a recording stand-in for the
    evaluator returns a made-up survival per call; every call on the test split comes after the
    tuned schedule (the selection) is written, and the selected iterate is the validation argmax."""
    import importlib

    train_module = importlib.import_module("hoap2_mjx.jobs.tune.train")  # (tune.train is the function)

    vcfg = T.parse_tune_config({**cfg.raw, "validation": {"n": 2, "seed": 3, "every": 1, "patience": 1},
                                "heldout": {"n": 3, "seed": 1},
                                "optimizer": {**cfg.raw["optimizer"], "steps": 3, "select": "validation"}},
                               "val.toml", rel_to=Path(cfg.source).parent)
    val_keys = validation_set(vcfg).values
    test_keys = heldout_set(vcfg).values
    calls = []
    made_up = iter([0.2, 0.5, 0.3])  # validations at steps 0, 1, 2: the best is step 1, then patience 1 stops

    def fake_evaluate(c, schedules, batch, spec=None):
        split = "validation" if np.array_equal(batch.values["scenario.obstacle_height"],
                                               val_keys["scenario.obstacle_height"]) else "test"
        assert split == "validation" or np.array_equal(batch.values["scenario.obstacle_height"],
                                                       test_keys["scenario.obstacle_height"])
        calls.append((split, (tmp_path / "v" / T.TUNED).is_file()))
        n = len(batch)
        s = next(made_up) if split == "validation" else 1.0  # a poisoned test: 1.0 for everything
        return {k: {"survival": s, "survived": [True] * n, "cause": [0] * n, "t_fall": [0.0] * n,
                    "peak_lC": [0.0] * n, "impact_speed": [0.5] * n,
                    "schedule": {f: float(getattr(v, f)) for f in ("D_omega",)}} for k, v in schedules.items()}

    monkeypatch.setattr(train_module, "evaluate", fake_evaluate)
    monkeypatch.setattr(train_module, "plot_heldout_map", lambda *a, **k: None)
    res = T.train(vcfg, tmp_path / "v", progress=False)
    assert [c[0] for c in calls] == ["validation"] * 3 + ["test"], calls  # test: one call (before + after)
    assert all(written for split, written in calls if split == "test")  # the selection was final
    assert not any(written for split, written in calls if split == "validation")
    assert res["selected_step"] == 1 and res["steps"] == 2  # validation argmax; stopped early
    st = load_checkpoint(tmp_path / "v" / T.CHECKPOINT, vcfg)
    assert st.stopped and [r["step"] for r in st.validation] == [0, 1, 2]
    assert {n: float(v) for n, v in select_params(vcfg, st)[0].items()} == st.validation[1]["u"]


def test_fall_time_interpolates_the_crossing_and_has_its_sensitivity():
    """t* = t − dt + dt·m_prev/(m_prev − m_now) for a margin cause, t for the others; its derivative
    in m_now is the event-time sensitivity dt·m_prev/(m_prev − m_now)², and the penalty is
    (T − t*)/T."""
    from hoap2_mjx.sim import metrics

    m_prev = jnp.array([0.2, 0.05, 0.3])
    m_now = jnp.array([0.1, -0.05, 0.2])  # the tilt margin crossed zero halfway
    t, dt, T_end = 0.8, 0.001, 1.0
    ts = metrics.fall_time(jnp.int32(metrics.Cause.TILT), m_prev, m_now, t, dt)
    assert float(ts) == pytest.approx(t - dt + dt * 0.5, abs=1e-7)  # float32: eps(0.8) = 6e-8
    assert float(metrics.fall_time(jnp.int32(metrics.Cause.FLIGHT), m_prev, m_now, t, dt)) == pytest.approx(t)
    d = jax.grad(lambda m: metrics.fall_time(jnp.int32(metrics.Cause.TILT), m_prev, m, t, dt))(m_now)
    assert float(d[1]) == pytest.approx(dt * 0.05 / 0.1 ** 2, rel=1e-5) and float(d[0]) == float(d[2]) == 0.0
    assert float(metrics.fall_penalty(ts, T_end)) == pytest.approx((T_end - float(ts)) / T_end, rel=1e-6)


def test_wilson_interval_and_spearman():
    """The race's binomial interval (Wilson 1927, known values) and the rank statistic (ties)."""
    lo, hi = wilson(50, 100)
    assert (lo, hi) == pytest.approx((0.4038, 0.5962), abs=1e-4)
    assert wilson(0, 2048)[0] == 0.0 and wilson(0, 2048)[1] == pytest.approx(0.001872, abs=1e-5)
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [1, 1, 2, 2]) == pytest.approx(0.8944272, rel=1e-6)  # scipy's value


def test_new_tune_keys_are_validated():
    base = {"base": "paper_obstacle"}
    bad = [({**base, "objective": {"estimator": "second_order"}}, "objective.estimator"),
           ({**base, "objective": {"sigma": -0.1}}, "objective.sigma"),
           ({**base, "objective": {"n_pairs": 0}}, "objective.n_pairs"),
           ({**base, "objective": {"grad_from": -0.1}}, "objective.grad_from"),
           ({**base, "duration": 1.0, "objective": {"grad_from": 1.0}}, "objective.grad_from"),
           ({**base, "objective": {"grad_from": 0.6}}, "objective.grad_from"),  # after the earliest touchdown
           ({**base, "objective": {"grad_from": 0.3}, "params": {"D_theta": [0.0, 10.0]}}, "objective.grad_from"),
           ({**base, "objective": {"window": -1.0}}, "objective.window"),
           ({**base, "objective": {"directions": "sobol"}}, "objective.directions"),
           ({**base, "validation": {"n": 4, "seed": 0}}, "validation.seed"),
           ({**base, "validation": {"n": 4, "seed": 1}}, "validation.seed"),
           ({**base, "validation": {"every": 0}}, "validation.every"),
           ({**base, "validation": {"patience": -1}}, "validation.patience"),
           ({**base, "optimizer": {"select": "validation"}}, "validation.n"),
           ({**base, "race": {"methods": ["cmaes"]}}, "race.methods"),
           ({**base, "race": {"budget_s": 0.0}}, "race.budget_s"),
           ({**base, "race": {"cma_share": 1.0}}, "race.cma_share"),
           ({**base, "race": {"seeds": 0}}, "race.seeds"),
           ({**base, "weights": {"fall": -1.0}}, "weights.fall")]
    for data, key in bad:
        with pytest.raises(ConfigError) as e:
            T.parse_tune_config(data, "t.toml")
        msg = str(e.value)
        assert key in msg and "\n" not in msg, (key, msg)
    ok = T.parse_tune_config({**base, "objective": {"grad_from": 0.5, "window": 0.1, "estimator": "blend"}}, "t.toml")
    assert specs.train_spec(ok).grad_from == 500 and specs.train_spec(ok).window == 100


# --- the search loop, the budgets and the minibatch draw (host side, no compile) ---------------

def test_search_keeps_the_first_best_and_stops_at_the_rollout_budget():
    from hoap2_mjx.jobs.tune import search

    x0 = np.zeros(2)
    strat = search.random_strategy(x0, popsize=4, rng=np.random.default_rng(0))
    seen = []

    def score(U):
        seen.append(U.copy())
        return np.sum(U ** 2, axis=1), 0.0, 4 * 3  # 4 candidates x 3 cases

    budget = search.RolloutBudget(50, per_generation=12)
    loss, x = search.search(strat, score, budget, x0)
    assert len(seen) == 4 and budget.spent == 48  # a fifth generation (60 > 50) does not fit
    assert np.array_equal(seen[0][0], x0)  # the first candidate is the start ...
    assert loss == 0.0 and np.array_equal(x, x0)  # ... and nothing beats its loss 0
    assert all(np.all(np.abs(U[1:]) > 0) for U in seen)


def test_device_seconds_budget_stops_before_a_call_that_would_overrun():
    from hoap2_mjx.jobs.tune import search

    clock = search.DeviceSeconds(1.0)
    calls = 0
    while clock.fits():
        clock.add(0.3, 10)
        calls += 1
    assert calls == 3 and clock.rollouts == 30 and clock.spent == pytest.approx(0.9)


def test_minibatch_draws_without_replacement_or_takes_all():
    from hoap2_mjx.jobs.tune.objective import minibatch

    class Rows:
        def __init__(self, ids):
            self.ids = np.asarray(ids)

        def __len__(self):
            return len(self.ids)

        def take(self, idx):
            return Rows(self.ids[idx])

    rows = Rows(np.arange(10))
    got = minibatch(rows, 4, np.random.default_rng(1)).ids
    assert len(set(got)) == 4 and np.all(np.diff(got) > 0)
    assert minibatch(rows, 10, np.random.default_rng(1)) is rows


def test_race_warm_up_calls_each_compiled_function_once(cfg, monkeypatch):
    """The race's warm-up (compile excluded from every budget) calls the value-and-grad, the
    population evaluator and the validation / test evaluator once each. Stand-ins record the
    calls: no compile here (the warm-up once named an evaluator that no longer existed, found
    only by running the race)."""
    import importlib

    race_module = importlib.import_module("hoap2_mjx.jobs.tune.race")  # (tune.race is the function)
    calls = []
    monkeypatch.setattr(race_module, "value_and_grad_fn",
                        lambda spec: lambda u, b, c: calls.append(("value_and_grad", len(b))) or 0.0)
    monkeypatch.setattr(race_module.search, "population_losses",
                        lambda names, U, b, fctx: calls.append(("population", U.shape)) or (np.zeros(len(U)), 0.0))
    monkeypatch.setattr(race_module, "evaluate",
                        lambda c, scheds, cs, spec=None: calls.append(("evaluate", len(cs))) or {"b": {"survival": 0.5}})
    train_b = training_set(cfg)
    ctx = make_context(cfg)  # data only: the stand-ins compile nothing
    out = race_module._warm(cfg, ctx, ctx, train_b, train_b, train_b, ["gradient", "cma"], lambda msg: None)
    assert [c[0] for c in calls] == ["value_and_grad", "population", "evaluate", "evaluate"]
    assert calls[1][1] == (cfg.baseline.popsize, len(cfg.params.names))
    assert out["validation_base_survival"] == 0.5 and out["test_base_survival"] == 0.5


def test_a_race_needing_cma_es_without_pycma_is_refused_before_any_work(monkeypatch):
    """Without pycma the race's CMA methods are refused up front with the file, the methods and
    the fix, not by an ImportError after the gradient runs; methods without CMA pass."""
    from hoap2_mjx.config import ConfigError
    from hoap2_mjx.jobs.tune import search

    monkeypatch.setitem(sys.modules, "cma", None)  # `import cma` now raises ImportError
    with pytest.raises(ConfigError, match=r"x\.toml: the methods \['cma', 'cma_gradient'\] need CMA-ES.*pip install cma"):
        search.require_cma("x.toml", ("gradient", "cma", "random", "cma_gradient"))
    search.require_cma("x.toml", ("gradient", "blend", "random"))


def test_every_tuning_rollout_runs_the_base_configs_solver_iterations(cfg_path, tmp_path):
    """sim.iterations of the base run config (here through [base_override.sim]) reaches the
    training, forward, validation and test specs: tuning simulates the solver it was given."""
    text = cfg_path.read_text().replace('[base_override.sim]\njoints = "held"',
                                        '[base_override.sim]\njoints = "held"\niterations = 7')
    assert "iterations = 7" in text
    p = tmp_path / "iters.toml"
    p.write_text(text)
    cfg = T.load_tune_config(p)
    assert cfg.run.iterations == 7
    for build in (specs.train_spec, specs.forward_spec, specs.validation_spec, specs.heldout_spec):
        assert build(cfg).iterations == 7, build.__name__


def test_rank_reads_the_training_loss_of_each_schedule(cfg, ctx, tmp_path):
    """`tune rank`: its host-side loss of the base schedule (the first of S) is the compiled
    objective's loss at the start u (the same forward rollouts, weights and transform), every
    term is saved per schedule and case, and ρ is a rank correlation (or NaN when constant)."""
    from hoap2_mjx.jobs.tune.params import init_params
    from hoap2_mjx.jobs.tune.train import forward_context
    from hoap2_mjx.jobs.tune.rank import rank_agreement

    # survival over the training horizon: the validation spec is then the forward spec (one
    # compiled function less; the survival read is the same code at any duration)
    short = dataclasses.replace(cfg, validation=dataclasses.replace(cfg.validation, duration=cfg.duration))
    res = rank_agreement(short, tmp_path, schedules=3, scenarios=1, chunk=1, fall_weights=(0.0,), log=print)
    assert res["schedules"] == 3 and res["scenarios"] == 1
    fctx = forward_context(cfg, ctx)
    u0 = init_params(cfg.run.params.schedule, cfg.params)
    U = {n: jnp.full((1, 1), u0[n], jnp.float32) for n in cfg.params.names}
    want = float(case_losses_fn(fctx.spec)(U, training_set(cfg), fctx)["loss"][0, 0])
    got = res["per_schedule"][f"loss_after_fall{float(cfg.weights['fall']):g}"][0]
    assert got == pytest.approx(want, rel=1e-5)
    saved = np.load(tmp_path / "rank_costs.npz")
    assert saved["survived"].shape == (3, 1) and saved["after_tilt"].shape == (3, 1)
    for r in res["spearman"].values():
        assert math.isnan(r["rho"]) or -1.0 <= r["rho"] <= 1.0


def test_validation_and_test_splits_run_replicas_and_report_probabilities(cfg_path, monkeypatch):
    """With [perturb] a split's scenario runs R perturbed rollouts (the sweep's replicas, keyed
    by the scenario's index: every schedule meets the same ones); a scenario's value is k/R and
    the split's rate the mean of those. The rollouts are stood in for (no compile): rollout j
    survives iff j % 3 != 0."""
    import importlib

    from hoap2_mjx.sim import cases as sim_cases, replicas

    train_module = importlib.import_module("hoap2_mjx.jobs.tune.train")
    text = cfg_path.read_text() + "\n[perturb]\nreplicas = 3\nobstacle_height = 0.001\n"
    p = cfg_path.parent / "tune_replicas.toml"
    p.write_text(text)
    c = T.load_tune_config(p)
    assert c.perturb.replicas == 3 and c.perturb.obstacle_height == 0.001
    seen = {}

    def fake_chunks(run, inputs, n, chunk):
        params, scenario = inputs(np.arange(n))
        seen["h"] = np.asarray(scenario.obstacle_height)
        j = np.arange(n)
        return {"survived": j % 3 != 0, "cause": np.zeros(n, int), "t_fall": np.full(n, np.inf),
                "peak_lC": np.zeros(n), "impact_speed": np.ones(n)}

    monkeypatch.setattr(train_module.chunked, "evaluate", fake_chunks)
    monkeypatch.setattr(train_module.chunked, "evaluator", lambda *a, **k: None)
    cases = sim_cases.sample(c.scenarios, 2, 7)
    ev = train_module.evaluate(c, {"s": c.run.params.schedule}, cases)["s"]
    assert len(ev["survived"]) == 6 and ev["replicas"] == 3
    assert ev["probability"] == pytest.approx([2 / 3, 2 / 3]) and ev["survival"] == pytest.approx(2 / 3)
    rows, _, _ = replicas.expand(cases, c.run.params, c.run.scenario, c.perturb)
    np.testing.assert_array_equal(seen["h"], np.asarray(rows.values["scenario.obstacle_height"]))
    assert np.all(np.abs(seen["h"] - np.repeat(cases.values["scenario.obstacle_height"], 3)) <= 0.001 + 1e-7)
    # a bad [perturb] key is a one-line config error
    p.write_text(cfg_path.read_text() + "\n[perturb]\nreplica = 3\n")
    with pytest.raises(ConfigError, match="perturb"):
        T.load_tune_config(p)


def test_divergence_torque_freezes_the_training_rollouts_and_never_the_judges(cfg_path, tmp_path):
    """[objective] divergence_torque lowers the blow-up torque bound of the training loss's
    rollouts (every estimator and the gradient-free methods share its context) and of nothing
    that judges survival: validation, test, rank's and field_scan's survival (judge=True)."""
    from hoap2_mjx.jobs.tune.objective import make_context, training_fall
    from hoap2_mjx.sim import metrics

    text = cfg_path.read_text().replace("[objective]\n", "[objective]\ndivergence_torque = 100.0\n", 1)
    assert "divergence_torque = 100.0" in text
    p = tmp_path / "div.toml"
    p.write_text(text)
    cfg = T.load_tune_config(p)
    base = cfg.run.fall.blowup_torque
    assert base == metrics.FallCriteria().blowup_torque == 1.0e4
    assert training_fall(cfg).blowup_torque == 100.0
    assert float(make_context(cfg).fall.blowup_torque) == 100.0
    assert float(make_context(cfg, judge=True).fall.blowup_torque) == base
    # the bound is the blow-up check's: a 150 N m torque is a blow-up of the training loss only
    kw = dict(joint_speed=jnp.zeros(3), torque=jnp.array([0.0, -150.0, 5.0]), torso_z=jnp.float32(0.3))
    assert bool(metrics.blown_up(training_fall(cfg), **kw)) and not bool(metrics.blown_up(cfg.run.fall, **kw))
    # 0 (the default) keeps the base criteria; a negative bound is a config error naming the key
    assert training_fall(T.load_tune_config(cfg_path)) == T.load_tune_config(cfg_path).run.fall
    p.write_text(text.replace("divergence_torque = 100.0", "divergence_torque = -1.0"))
    with pytest.raises(ConfigError, match="divergence_torque"):
        T.load_tune_config(p)
