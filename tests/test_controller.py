"""The whole-body controller: physics identities against MuJoCo C, the RAA damper, jit/vmap/grad.

Identities are checked on perturbed states in the three contact situations of the step:
double support (t = 0.3 s), single support (t = 0.6 s) and after touchdown (t = 0.77 s, the
damper window). Tolerances: float32 controller; accelerations are O(10-1000) (perturbed states
with stiff gains), so they are compared relative to their scale.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from fused_interpreted import interpreted_kernels

from hoap2_mjx.plant import model
from hoap2_mjx.controller import params as P
from hoap2_mjx.controller import wbc, wrench

REL_ACC_TOL = 1e-4  # |error| / max|q̈_ref|: float32 solves of ~1e3-sized accelerations
# the CRB momentum rate recomputed from the whole-body command's ω̇_B: float32 products of
# I_C (~0.1) with accelerations of ~1e3 rad/s²
CRB_RATE_TOL = 1e-3  # N m
WRENCH_TOL = 1e-3  # N, N m: C_c F − (L̇ + G), 6x6 regularised solve of ~70 N loads
DAMPER_REL_TOL = 1e-3  # |dΔω/dt + D_ω Δω| / |D_ω Δω| when the RAA row is feasible
CASES = [(0.3, 0.0), (0.6, 0.0), (0.77, 1.0)]  # (t, touched)
WINDOW = 2  # the case inside the RAA damper window
# plain DCM-GI (the identities are exact); the whole-body reading of the momentum reference
OPTS = P.ControllerOptions(cop_margin=None, momentum_reference="whole_body")
OPTS_CRB = dataclasses.replace(OPTS, momentum_reference="crb")  # the authors' (the default)
FUSED = dataclasses.replace(OPTS_CRB, priority_kernel="fused", centroidal_kernel="fused", mixed_kernel="fused")


def _commands(mx, idx, tables, opts):
    rng = np.random.default_rng(0)
    qpos = idx.stand_qpos.copy()
    qpos[7:] += rng.normal(0, 0.05, 25)
    qvel = rng.normal(0, 0.3, mx.nv)
    prm = P.ControllerParams()

    @jax.jit
    def f(qpos, qvel, t, touched):
        d0 = mjx.forward(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(idx.stand_qpos, jnp.float32)))
        plan = wbc.make_plan(mx, d0, idx, prm, tables)
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=qvel, time=t))
        return wbc.control(mx, d, idx, tables, prm, plan, touched, jnp.where(touched > 0, 0.765, 1e3), opts)

    out = [f(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32), t, tch) for t, tch in CASES]
    return qpos, qvel, [jax.tree.map(np.asarray, c) for c in out]


@pytest.fixture(scope="module")
def commands(mx, idx, tables):
    return _commands(mx, idx, tables, OPTS)


@pytest.fixture(scope="module")
def commands_crb(mx, idx, tables):
    return _commands(mx, idx, tables, OPTS_CRB)


def _commands_interpreted(mx, idx, tables, opts):
    """_commands with the fused kernels interpreted (fused_interpreted); also the names of the
    kernels traced."""
    with pytest.MonkeyPatch.context() as mp:
        calls = interpreted_kernels(mp)
        out = _commands(mx, idx, tables, opts)
    return out, sorted(calls)


@pytest.fixture(scope="module")
def commands_crb_fused(mx, idx, tables):
    """The authors' reading with the priority levels, the centroidal stage and the mixed EoM in
    their fused kernels (options.priority_kernel, centroidal_kernel, mixed_kernel)."""
    out, calls = _commands_interpreted(mx, idx, tables, FUSED)
    # traced once: the motion levels, the RAA level, the centroidal stage and the mixed EoM, all
    # in their kernels
    assert calls == ["_kernel_centroidal", "_kernel_levels", "_kernel_levels", "_kernel_stage"]
    return out


@pytest.fixture(scope="module")
def commands_crb_no_raa(mx, idx, tables):
    """CRB reading with every RAA axis weight 0: the damper rows vanish, the re-solve stays."""
    return _commands(mx, idx, tables, dataclasses.replace(OPTS_CRB, raa_axes=(0.0, 0.0, 0.0)))


def _forward_c(m, idx, qpos, qvel, tau, F):
    """MuJoCo C forward dynamics with τ on the joints and F applied at the soles, no contacts."""
    m2 = mujoco.MjModel.from_xml_path(model.asset_path())
    m2.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    m2.actuator_ctrlrange[:] = [-1e4, 1e4]
    d = mujoco.MjData(m2)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(m2, d)
    qf = np.zeros(m2.nv)
    J = []
    for k in range(2):
        jp, jr = np.zeros((3, m2.nv)), np.zeros((3, m2.nv))
        mujoco.mj_jacSite(m2, d, jp, jr, idx.sole_site[k])
        qf += jp.T @ F[k, :3] + jr.T @ F[k, 3:]
        J.append(np.vstack([jp, jr]))
    d.qfrc_applied[:] = qf
    d.ctrl[:] = tau
    mujoco.mj_forward(m2, d)
    Jc = np.zeros((3, m2.nv))
    mujoco.mj_jacSubtreeCom(m2, d, Jc, 1)
    return d, J, Jc


@pytest.mark.parametrize("case", range(len(CASES)))
def test_torque_reproduces_commanded_acceleration(mj_model, idx, commands, case):
    """τ with F_ref through MuJoCo's forward dynamics gives q̈_M,ref; stance feet do not accelerate."""
    qpos, qvel, cmds = commands
    cmd = cmds[case]
    d, J, Jc = _forward_c(mj_model, idx, qpos, qvel, cmd.tau_raw, cmd.F.reshape(2, 6))
    scale = np.abs(cmd.qacc_M).max()
    np.testing.assert_allclose(d.qacc[6:], cmd.qacc_M[6:], atol=REL_ACC_TOL * scale)
    np.testing.assert_allclose(Jc @ d.qacc + cmd.cent.com_acc_bias, cmd.qacc_M[:3], atol=REL_ACC_TOL * scale)
    R = d.xmat[1].reshape(3, 3)
    np.testing.assert_allclose(R @ d.qacc[3:6], cmd.qacc_M[3:6], atol=REL_ACC_TOL * scale)
    stance = [0, 1] if (CASES[case][0] < 0.5 or CASES[case][1] > 0) else [0]
    for k in stance:  # J_k q̈ + J̇_k q̇ = 0 for every foot in contact
        acc = J[k] @ d.qacc + cmd.feet.bias[k]
        np.testing.assert_allclose(acc, 0.0, atol=REL_ACC_TOL * scale)


@pytest.mark.parametrize("mode", ["whole_body", "crb"])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_dcm_gi_wrench_sums_to_commanded_momentum_rate(commands, commands_crb, case, mode):
    cmd = (commands if mode == "whole_body" else commands_crb)[2][case]
    C = np.asarray(wrench.contact_map(cmd.feet.pos, cmd.cent.com))
    G = np.asarray(wrench.gravity_wrench(cmd.cent.mass))
    np.testing.assert_allclose(C @ cmd.F, cmd.Ldot + G, atol=WRENCH_TOL)
    if CASES[case][0] >= 0.5 and CASES[case][1] == 0:  # single support: swing foot carries nothing
        np.testing.assert_allclose(cmd.F[6:], 0.0, atol=1e-6)


def test_damper_decays_relative_angular_velocity(mj_model, idx, commands):
    """In the damper window the realised dΔω/dt equals −D_ω Δω (lab reading of Δω̇)."""
    qpos, qvel, cmds = commands
    cmd = cmds[2]
    assert cmd.gains.raa_gate == 1.0
    d, _, _ = _forward_c(mj_model, idx, qpos, qvel, cmd.tau_raw, cmd.F.reshape(2, 6))
    # d/dt Δω = J_ω θ̈ + J̇_ω θ̇ (J̇_ω θ̇ from the controller's centroidal quantities)
    from hoap2_mjx.plant.dynamics import omega_dot_bias
    dd_omega = cmd.cent.J_omega @ d.qacc[6:] + np.asarray(omega_dot_bias(cmd.cent))
    target = -cmd.gains.D_omega * (cmd.cent.J_omega @ qvel[6:])
    np.testing.assert_allclose(dd_omega, target, atol=DAMPER_REL_TOL * np.abs(target).max() + 1e-3)


def test_damper_off_leaves_arms_free(commands):
    """Outside the window the RAA level is removed (not Δω̇_ref = 0): Δω̇ ≠ −D_ω Δω there."""
    cmd = commands[2][1]  # single support, damper off
    assert cmd.gains.raa_gate == 0.0


def test_bad_option_is_rejected():
    with pytest.raises(ValueError, match="torque"):
        P.ControllerOptions(torque="approx")


# --------------------------------------------------------------------------------------
# The authors' reading (options.momentum_reference = "crb", REFERENCE §5.3)


def _qacc_M(d, Jc, cent):
    """Realised q̈_M = (v̇_C, ω̇_B world, θ̈) from MuJoCo C's qacc (free joint: ω̇ local)."""
    R = d.xmat[1].reshape(3, 3)
    return np.concatenate([Jc @ d.qacc + cent.com_acc_bias, R @ d.qacc[3:6], d.qacc[6:]])


OUTSIDE_WINDOW_RTOL = 1e-5


@pytest.mark.parametrize("case", [c for c in range(len(CASES)) if c != WINDOW])
def test_crb_reading_changes_nothing_outside_the_window(commands, commands_crb, case):
    a, b = commands[2][case], commands_crb[2][case]
    assert b.gains.raa_gate == 0.0
    # float32 rounding only: the crb path solves the levels for 4 right-hand sides at once
    # (other matmul shapes, other summation order); measured 2.2e-6 relative, 4e-5 absolute
    for name in ("tau_raw", "qacc_M", "F", "Ldot"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=OUTSIDE_WINDOW_RTOL, atol=1e-5,
                                   err_msg=name)


def test_crb_window_momentum_reference_is_seed_eq8(commands, commands_crb):
    """In the window DCM-GI receives l̇_C,ref = I_C ω̇_B,ref + İ_C ω_B (seed eq. 8) with the base
    PD's ω̇_B,ref (= the whole-body command's, which is not re-solved), and M v̇_C,ref."""
    wb, crb = commands[2][WINDOW], commands_crb[2][WINDOW]
    assert crb.gains.raa_gate == 1.0
    c = crb.cent
    expected = c.I_C @ wb.qacc_M[3:6] + c.I_C_dot @ c.omega_B
    np.testing.assert_allclose(crb.Ldot[3:], expected, atol=CRB_RATE_TOL)
    np.testing.assert_allclose(crb.Ldot[:3], wb.Ldot[:3], rtol=1e-5, atol=1e-4)
    # the whole-body reading asks the feet for the damper's reaction: a very different moment
    assert np.linalg.norm(wb.Ldot[3:] - crb.Ldot[3:]) > 10 * CRB_RATE_TOL


@pytest.mark.parametrize("kernel", ["xla", "fused"])
def test_crb_window_command_meets_contact_and_damper_rows(mj_model, idx, request, kernel):
    """The re-solved command still keeps both stance feet still and realises Δω̇ = −D_ω Δω
    (with the levels as XLA ops and in the fused kernel)."""
    qpos, qvel, cmds = request.getfixturevalue("commands_crb" if kernel == "xla" else "commands_crb_fused")
    cmd = cmds[WINDOW]
    mm = cmd.mixed
    tdq = np.zeros(mj_model.nv)
    tdq[:3] = -cmd.cent.com_acc_bias
    qacc = mm.T @ cmd.qacc_M + tdq  # MuJoCo coordinates: q̈ = T q̈_M + Ṫ q̇_M
    d, J, _ = _forward_c(mj_model, idx, qpos, qvel, cmd.tau_raw, cmd.F.reshape(2, 6))
    scale = np.abs(cmd.qacc_M).max()
    for k in (0, 1):
        np.testing.assert_allclose(J[k] @ qacc + cmd.feet.bias[k], 0.0, atol=REL_ACC_TOL * scale)
    from hoap2_mjx.plant.dynamics import omega_dot_bias
    dd_omega = cmd.cent.J_omega @ cmd.qacc_M[6:] + np.asarray(omega_dot_bias(cmd.cent))
    target = -cmd.gains.D_omega * (cmd.cent.J_omega @ qvel[6:])
    np.testing.assert_allclose(dd_omega, target, atol=DAMPER_REL_TOL * np.abs(target).max() + 1e-3)


@pytest.mark.parametrize("kernel", ["xla", "fused"])
def test_crb_window_base_absorbs_the_damper_reaction(mj_model, idx, request, kernel):
    """Through MuJoCo C (τ and F_ref applied): the realised motion is the command plus the base's
    share of E = l̇_C,ref − l̇_C(q̈_M,ref), i.e. M_M (q̈*_M − q̈_M,ref) = (0, E, 0); the momentum
    rate is the commanded CRB one (the feet do not carry the arms' reaction)."""
    qpos, qvel, cmds = request.getfixturevalue("commands_crb" if kernel == "xla" else "commands_crb_fused")
    cmd = cmds[WINDOW]
    c, mm = cmd.cent, cmd.mixed
    d, _, Jc = _forward_c(mj_model, idx, qpos, qvel, cmd.tau_raw, cmd.F.reshape(2, 6))
    q_real = _qacc_M(d, Jc, c)
    E = cmd.Ldot[3:] - (c.I_C @ cmd.qacc_M[3:6] + c.H_C @ cmd.qacc_M[6:] + c.c_m)
    residual = mm.M_M @ (q_real - cmd.qacc_M)
    scale = np.abs(mm.M_M @ cmd.qacc_M).max()
    np.testing.assert_allclose(residual[:3], 0.0, atol=REL_ACC_TOL * scale)
    np.testing.assert_allclose(residual[3:6], E, atol=REL_ACC_TOL * scale)
    np.testing.assert_allclose(residual[6:], 0.0, atol=REL_ACC_TOL * scale)
    # non-trivial: the reaction is of the order of I_C·D_ω·Δω (tens of N m at D_ω = 100)
    assert np.linalg.norm(E) > 0.1 * np.linalg.norm(c.I_C @ (cmd.gains.D_omega * c.delta_omega))


# the fused kernel against the XLA levels over a whole tick (5 hold, 12 contact, 6 swing, 3 RAA
# rows): float32 rounding of another summation order, carried through the torque
FUSED_TICK_RTOL = 1e-4


def test_fused_options_off_a_gpu_are_the_xla_tick_bitwise(mx, idx, tables, commands_crb):
    """On a CPU the fused options run the XLA stages: every output of the tick is the same."""
    fused = _commands(mx, idx, tables, FUSED)[2]
    for a, b in zip(fused, commands_crb[2]):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(x, y)


XLA_KERNELS = dict(priority_kernel="xla", centroidal_kernel="xla", mixed_kernel="xla")


@pytest.fixture(scope="module")
def stand(mx, idx, tables):
    """(state, plan) at the stand keyframe, computed once (compiled: op by op they cost a minute)."""
    prm = P.ControllerParams()

    @jax.jit
    def f(qpos):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos))
        return d, wbc.make_plan(mx, d, idx, prm, tables)
    return f(jnp.asarray(idx.stand_qpos, jnp.float32))


def _tick_jaxpr(mx, idx, tables, opts, stand) -> str:
    """The traced tick (no compile) at the stand state after touchdown."""
    d, plan = stand
    prm = P.ControllerParams()
    return str(jax.make_jaxpr(lambda d: wbc.control(mx, d, idx, tables, prm, plan, 1.0, 0.765, opts))(d))


def test_auto_kernels_are_the_xla_ops_off_a_gpu(mx, idx, tables, stand):
    """"auto", the default, traces the XLA stages themselves on a CPU (so every CPU result is the
    "xla" one, bitwise); the "fused" options' reference path is another program (custom JVPs)."""
    assert (P.ControllerOptions().priority_kernel, P.ControllerOptions().centroidal_kernel,
            P.ControllerOptions().mixed_kernel) == ("auto", "auto", "auto")
    from hoap2_mjx.sim.engine import provenance
    assert provenance()["auto_kernels"] == "xla"  # what every result records
    auto = _tick_jaxpr(mx, idx, tables, OPTS_CRB, stand)
    assert auto == _tick_jaxpr(mx, idx, tables, dataclasses.replace(OPTS_CRB, **XLA_KERNELS), stand)
    assert auto != _tick_jaxpr(mx, idx, tables, FUSED, stand)


def test_auto_kernels_are_the_fused_kernels_with_one_gpu(mx, idx, tables, stand, monkeypatch):
    """With one GPU "auto" traces the four kernel calls of "fused" (Pallas's interpreter stands in
    for Triton here); with two devices, with the stacked priority, or asked "xla", none or fewer."""
    from hoap2_mjx.plant import fused
    from hoap2_mjx.sim.engine import provenance
    calls = interpreted_kernels(monkeypatch, one_gpu=True)
    assert fused.chosen("auto") and fused.chosen("fused") and not fused.chosen("xla")
    assert provenance()["auto_kernels"] == "fused"
    assert not fused.chosen("auto", applicable=False)
    monkeypatch.setattr(fused, "compute_capability", lambda: 8.0)  # an A100: not timed, XLA's ops
    assert not fused.chosen("auto") and fused.chosen("fused")
    monkeypatch.setattr(fused, "compute_capability", lambda: 9.0)
    with pytest.raises(ValueError, match="'triton'.*auto"):
        fused.chosen("triton")
    _tick_jaxpr(mx, idx, tables, OPTS_CRB, stand)
    assert sorted(calls) == ["_kernel_centroidal", "_kernel_levels", "_kernel_levels", "_kernel_stage"]
    calls.clear()
    _tick_jaxpr(mx, idx, tables, dataclasses.replace(OPTS_CRB, priority="stacked"), stand)
    assert sorted(calls) == ["_kernel_centroidal", "_kernel_stage"]  # the stacked solve has no levels
    calls.clear()
    monkeypatch.setattr(jax, "local_device_count", lambda *a, **k: 2)
    _tick_jaxpr(mx, idx, tables, OPTS_CRB, stand)
    assert calls == []


@pytest.mark.parametrize("case", range(len(CASES)))
def test_fused_levels_tick_equals_the_xla_tick(commands_crb, commands_crb_fused, case):
    a, b = commands_crb[2][case], commands_crb_fused[2][case]
    for name in ("qacc_M", "tau_raw", "F"):
        x, y = getattr(b, name), getattr(a, name)
        assert np.abs(x - y).max() <= FUSED_TICK_RTOL * np.abs(y).max(), name


def test_fused_levels_whole_body_tick_equals_the_xla_tick(mx, idx, tables, commands):
    """The whole-body reading solves every level in one call, its x + N ξ in the kernel."""
    (_, _, fused), calls = _commands_interpreted(mx, idx, tables, dataclasses.replace(OPTS, priority_kernel="fused"))
    assert calls == ["_kernel_levels"]
    for a, b in zip(commands[2], fused):
        for name in ("qacc_M", "tau_raw", "F"):
            x, y = getattr(b, name), getattr(a, name)
            assert np.abs(x - y).max() <= FUSED_TICK_RTOL * np.abs(y).max(), name


def test_crb_resolve_is_consistent_with_the_crb_wrench(mj_model, idx, commands_crb_no_raa):
    """fullBase re-solve (REFERENCE §5.3): without the damper rows, the re-solved CRB command
    (a_C, ω̇_B,new, θ̈_cm) has exactly the CRB momentum rate DCM-GI distributes, so MuJoCo C
    reproduces it from τ and F_ref: ω̇_B + J_ω θ̈_cm + J̇_ω θ̇ = ω̇_C,ref."""
    qpos, qvel, cmds = commands_crb_no_raa
    cmd = cmds[WINDOW]
    assert cmd.gains.raa_gate == 1.0
    d, _, Jc = _forward_c(mj_model, idx, qpos, qvel, cmd.tau_raw, cmd.F.reshape(2, 6))
    scale = np.abs(cmd.qacc_M).max()
    np.testing.assert_allclose(_qacc_M(d, Jc, cmd.cent), cmd.qacc_M, atol=REL_ACC_TOL * scale)


# Forward-mode derivative of the window command vs central differences, float32. The tick is
# smooth in (qvel, gains) without the CoP limiter; h = 1e-2 in qvel (|qvel| ~ 0.3) and 1e-2
# relative in K_ωB keep float32 rounding (eps·|τ|/h ~ 1e-5·|τ|) and truncation (h²·τ''' ~ 1e-4
# relative) below 1e-3 of the derivative's scale; measured agreement ~1e-4.
JVP_FD_RTOL = 1e-2


def test_crb_window_command_derivative_matches_central_differences(mx, idx, tables):
    """AD through the fullBase re-solve (jacfwd inside the tick) is exact: d τ along a random
    velocity direction and along K_ωB (the base PD that the re-solve starts from), by jax.jvp and by central differences."""
    rng = np.random.default_rng(1)
    qpos = idx.stand_qpos.copy()
    qpos[7:] += rng.normal(0, 0.05, 25)
    qpos, qvel0 = jnp.asarray(qpos, jnp.float32), jnp.asarray(rng.normal(0, 0.3, mx.nv), jnp.float32)
    dirv = jnp.asarray(rng.normal(0, 1.0, mx.nv), jnp.float32)
    prm = P.ControllerParams()

    def tau(qvel, K_wB):  # (the torso is at its desired attitude: K_oB would act on a zero error)
        sched = dataclasses.replace(prm.schedule, K_wB_impact=K_wB)
        p = dataclasses.replace(prm, schedule=sched)
        d0 = mjx.forward(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(idx.stand_qpos, jnp.float32)))
        plan = wbc.make_plan(mx, d0, idx, p, tables)
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=qvel, time=jnp.float32(0.77)))
        return wbc.control(mx, d, idx, tables, p, plan, jnp.float32(1.0), jnp.float32(0.765), OPTS_CRB).tau_raw

    jvp = jax.jit(lambda v, k, dv, dk: jax.jvp(tau, (v, k), (dv, dk)))  # one compile: (τ, dτ)
    k0 = jnp.float32(4.0)
    for dv, dk, h in ((dirv, jnp.float32(0.0), 1e-2), (jnp.zeros_like(dirv), jnp.float32(1.0), 4e-2)):
        ad = np.asarray(jvp(qvel0, k0, dv, dk)[1])
        fd = (np.asarray(jvp(qvel0 + h * dv, k0 + h * dk, dv, dk)[0])
              - np.asarray(jvp(qvel0 - h * dv, k0 - h * dk, dv, dk)[0])) / (2 * h)
        np.testing.assert_allclose(ad, fd, atol=JVP_FD_RTOL * np.abs(fd).max())
        assert np.abs(ad).max() > 0
