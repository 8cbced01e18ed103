"""Centroidal and mixed-coordinate dynamics against MuJoCo C (float64) ground truth.

Tolerances: our quantities are float32 (MJX default); MuJoCo C is float64. Sums over 28 bodies
of products of O(0.1-1) numbers carry ~1e-7 relative rounding, so absolute tolerances are a
few 1e-6 on quantities of O(0.01-1) (seen: ~1e-7). Rates (bias terms) are checked against
central finite differences of MuJoCo C quantities (eps 1e-6 in float64: FD error ~1e-9),
with velocities of O(1 rad/s), so their magnitude is O(0.1-10): atol 1e-4.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hoap2_mjx.plant import dynamics as D
from hoap2_mjx.plant import mixed as X

N_STATES = 20
POS_TOL = 2e-6  # m
MOMENTUM_TOL = 2e-6  # kg m^2/s, |l_C| ~ 0.05
MATRIX_TOL = 2e-6  # entries of A_ang, I_C, H_C, Jacobians
RATE_TOL = 1e-4  # bias accelerations / momentum rates vs float64 FD
FD_EPS = 1e-6


def _random_states(m, idx, n, seed=0):
    rng = np.random.default_rng(seed)
    qpos, qvel, qacc = [], [], []
    for _ in range(n):
        q = idx.stand_qpos.copy()
        q[:3] += rng.normal(0, 0.05, 3)
        quat = rng.normal(size=4) * [1, 0.2, 0.2, 0.2] + [3, 0, 0, 0]
        q[3:7] = quat / np.linalg.norm(quat)
        q[7:] += rng.normal(0, 0.3, 25)
        qpos.append(q)
        qvel.append(rng.normal(0, 1.0, m.nv))
        qacc.append(rng.normal(0, 1.0, m.nv))
    return np.array(qpos), np.array(qvel), np.array(qacc)


@pytest.fixture(scope="module")
def states(mj_model, idx):
    return _random_states(mj_model, idx, N_STATES)


def _ours(mx, idx, tables, states, centroidal):
    qpos, qvel, _ = states

    @jax.jit
    @jax.vmap
    def f(qp, qv):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qp, qvel=qv))
        c = centroidal(mx, d, idx, tables)
        ft = X.feet(mx, d, idx, tables)
        return c, ft, X.mixed(mx, d, idx, c, ft), D.omega_dot_bias(c)

    return jax.tree.map(np.asarray, f(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)))


@pytest.fixture(scope="module")
def ours(mx, idx, tables, states):
    return _ours(mx, idx, tables, states, D.centroidal)


@pytest.fixture(scope="module")
def ours_fused(mx, idx, tables, states):
    """The same with the fused centroidal kernel (plant.fused_centroidal) through Pallas's
    interpreter: the program Triton compiles on a GPU, checked against MuJoCo C as the XLA one."""
    from hoap2_mjx.plant import fused_centroidal
    return _ours(mx, idx, tables, states,
                 lambda m, d, i, t: fused_centroidal.centroidal(m, d, i, t, interpret=True))


@pytest.fixture(params=["xla", "fused"])
def centroidal_impl(request):
    """`ours` of the XLA centroidal stage, or of the fused kernel."""
    return request.getfixturevalue("ours" if request.param == "xla" else "ours_fused")


def _c_data(m, qpos, qvel):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(m, d)
    mujoco.mj_subtreeVel(m, d)
    return d


def _c_inertia_about_com(m, d):
    """Independent float64 I_C = Σ R_i Ī_i R_iᵀ + m_i (|r|² E − r rᵀ) from MuJoCo C data."""
    com = d.subtree_com[1]
    I = np.zeros((3, 3))
    for b in range(1, m.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        I += R @ np.diag(m.body_inertia[b]) @ R.T + m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    return I


def test_centroidal_matches_mujoco_c(mj_model, idx, states, centroidal_impl):
    c, ft, mm, _ = centroidal_impl
    for k, (qp, qv, _) in enumerate(zip(*states)):
        d = _c_data(mj_model, qp, qv)
        np.testing.assert_allclose(c.com[k], d.subtree_com[1], atol=POS_TOL)
        np.testing.assert_allclose(c.com_vel[k], d.subtree_linvel[1], atol=MOMENTUM_TOL)
        np.testing.assert_allclose(c.l_C[k], d.subtree_angmom[1], atol=MOMENTUM_TOL)
        A = np.zeros((3, mj_model.nv))
        mujoco.mj_angmomMat(mj_model, d, A, 1)
        np.testing.assert_allclose(c.A_ang[k], A, atol=MATRIX_TOL)
        R = d.xmat[1].reshape(3, 3)
        # I_C is the base-rotation block of A (ω_B world = R ω_local), H_C its joint block
        np.testing.assert_allclose(c.I_C[k], A[:, 3:6] @ R.T, atol=MATRIX_TOL)
        np.testing.assert_allclose(c.I_C[k], _c_inertia_about_com(mj_model, d), atol=MATRIX_TOL)
        np.testing.assert_allclose(c.H_C[k], A[:, 6:], atol=MATRIX_TOL)
        np.testing.assert_allclose(c.omega_B[k], R @ qv[3:6], atol=MOMENTUM_TOL)
        # seed eq. 5: l_C = I_C ω_B + H_C θ̇
        np.testing.assert_allclose(c.I_C[k] @ c.omega_B[k] + c.H_C[k] @ qv[6:], c.l_C[k],
                                   atol=MOMENTUM_TOL)
        # J_ω = I_C⁻¹ H_C; Δω = ω_C − ω_B = J_ω θ̇
        np.testing.assert_allclose(c.I_C[k] @ c.J_omega[k], c.H_C[k], atol=MATRIX_TOL)
        for f in range(2):
            jp, jr = np.zeros((3, mj_model.nv)), np.zeros((3, mj_model.nv))
            mujoco.mj_jacSite(mj_model, d, jp, jr, idx.sole_site[f])
            np.testing.assert_allclose(ft.J[k, f], np.vstack([jp, jr]), atol=MATRIX_TOL)
            np.testing.assert_allclose(ft.pos[k, f], d.site_xpos[idx.sole_site[f]], atol=POS_TOL)


def test_bias_terms_match_finite_differences(mj_model, idx, states, centroidal_impl):
    """J̇q̇ of the CoM and soles (mj_jacDot), c_m = l̇_C − A q̈, İ_C, J̇_ω θ̇: float64 FD in C."""
    c, ft, _, jw_dot = centroidal_impl
    m = mj_model
    for k, (qp, qv, qa) in enumerate(zip(*states)):
        def at(eps):
            q = qp.copy()
            mujoco.mj_integratePos(m, q, qv, eps)
            return _c_data(m, q, qv + eps * qa)

        dp, dm, d0 = at(FD_EPS), at(-FD_EPS), at(0.0)
        fd = lambda a, b: (a - b) / (2 * FD_EPS)
        A = np.zeros((3, m.nv))
        mujoco.mj_angmomMat(m, d0, A, 1)
        Jc = np.zeros((3, m.nv))
        mujoco.mj_jacSubtreeCom(m, d0, Jc, 1)
        np.testing.assert_allclose(c.com_acc_bias[k], fd(dp.subtree_linvel[1], dm.subtree_linvel[1]) - Jc @ qa,
                                   atol=RATE_TOL)
        np.testing.assert_allclose(c.c_m[k], fd(dp.subtree_angmom[1], dm.subtree_angmom[1]) - A @ qa,
                                   atol=RATE_TOL)
        np.testing.assert_allclose(c.I_C_dot[k], fd(_c_inertia_about_com(m, dp), _c_inertia_about_com(m, dm)),
                                   atol=RATE_TOL)
        for f in range(2):
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacDot(m, d0, jp, jr, d0.site_xpos[idx.sole_site[f]], idx.foot_body[f])
            np.testing.assert_allclose(ft.bias[k, f], np.concatenate([jp @ qv, jr @ qv]), atol=RATE_TOL)

        # J̇_ω θ̇ from Δω = I_C⁻¹ l_C − ω_B (all float64 C quantities)
        def dw(d):
            R = d.xmat[1].reshape(3, 3)
            return np.linalg.solve(_c_inertia_about_com(m, d), d.subtree_angmom[1]) - R @ d.qvel[3:6]
        Jw = np.linalg.solve(_c_inertia_about_com(m, d0), A[:, 6:])
        R = d0.xmat[1].reshape(3, 3)
        # d/dt Δω = J_ω θ̈ + J̇_ω θ̇
        np.testing.assert_allclose(jw_dot[k], fd(dw(dp), dw(dm)) - Jw @ qa[6:], atol=RATE_TOL)
        del R


def test_mixed_coordinates_identities(mj_model, idx, states, ours):
    c, ft, mm, _ = ours
    M = float(mj_model.body_mass.sum())
    for k in range(N_STATES):
        # M_M = TᵀMT = [[M E3, 0, 0], [0, I_C, H_C], [0, H_Cᵀ, M_θC]]
        np.testing.assert_allclose(mm.M_M[k][:3, :3], M * np.eye(3), rtol=1e-5)
        np.testing.assert_allclose(mm.M_M[k][:3, 3:], 0.0, atol=1e-5)
        np.testing.assert_allclose(mm.M_M[k][3:6, 3:6], c.I_C[k], atol=1e-5)
        np.testing.assert_allclose(mm.M_M[k][3:6, 6:], c.H_C[k], atol=1e-5)
        # qvel = T q̇_M
        np.testing.assert_allclose(mm.T[k] @ mm.qvel_M[k], states[1][k], atol=1e-5)
        # base columns of J_k T = T_C2k = [[E, −[(r_k − r_C)×]], [0, E]]
        r = ft.pos[k] - c.com[k]
        for f in range(2):
            S = np.array([[0, -r[f, 2], r[f, 1]], [r[f, 2], 0, -r[f, 0]], [-r[f, 1], r[f, 0], 0]])
            expect = np.block([[np.eye(3), -S], [np.zeros((3, 3)), np.eye(3)]])
            np.testing.assert_allclose(mm.C_T[k, f], expect, atol=1e-5)


def test_gravity_cancels_in_mixed_joint_rows(mj_model, mx, idx, tables, states):
    """At rest qfrc_bias is pure gravity; its mixed joint rows Tᵀg vanish (REFERENCE §1)."""
    qpos = jnp.asarray(states[0][:4], jnp.float32)

    @jax.jit
    @jax.vmap
    def joint_rows(qp):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qp))
        c = D.centroidal(mx, d, idx, tables)
        mm = X.mixed(mx, d, idx, c, X.feet(mx, d, idx, tables))
        return mm.c_thetaC, d.qfrc_bias[6:]

    rows, raw = joint_rows(qpos)
    assert np.abs(raw).max() > 0.1  # gravity loads the joints in MuJoCo coordinates ...
    np.testing.assert_allclose(rows, 0.0, atol=1e-5)  # ... but not in mixed coordinates


def test_angular_momentum_gradient_finite(mx, idx, tables, states):
    qp, qv = jnp.asarray(states[0][0], jnp.float32), jnp.asarray(states[1][0], jnp.float32)

    def l_norm(qpos):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=qv))
        return jnp.sum(D.centroidal(mx, d, idx, tables).l_C ** 2)

    g = jax.jit(jax.grad(l_norm))(qp)
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0


# physics.fwd_acceleration is mjx.fwd_acceleration less the xfrc_applied term (0 here): the same
# float32 sum in the same order, so equal to rounding (seen: bitwise); against MuJoCo C's float64
# qacc_smooth, the float32 rounding of M⁻¹ f relative to |qacc_smooth| (seen: 1.4e-6)
SAME_STAGE_RTOL = 1e-6
QACC_C_RTOL = 2e-5


def test_fwd_acceleration_without_xfrc_matches_mjx_and_mujoco_c(mj_model, mx, idx, states):
    from hoap2_mjx.plant import physics

    qpos, qvel, _ = states
    ctrl = np.random.default_rng(1).uniform(-1, 1, (len(qpos), mj_model.nu))

    def stages(qp, qv, u):
        d = mjx.make_data(mx).replace(qpos=qp, qvel=qv, ctrl=u)
        return mjx.fwd_actuation(mx, mjx.fwd_velocity(mx, mjx.fwd_position(mx, d)))

    f32 = lambda x: jnp.asarray(x, jnp.float32)
    d = jax.jit(jax.vmap(stages))(f32(qpos), f32(qvel), f32(ctrl))
    ours = jax.jit(jax.vmap(lambda d: physics.fwd_acceleration(mx, d)))(d)
    theirs = jax.jit(jax.vmap(lambda d: mjx.fwd_acceleration(mx, d)))(d)
    for field in ("qfrc_smooth", "qacc_smooth"):
        a, b = np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field))
        np.testing.assert_allclose(a, b, rtol=SAME_STAGE_RTOL, atol=SAME_STAGE_RTOL * np.abs(b).max(),
                                   err_msg=field)
    for k in range(len(qpos)):
        dc = mujoco.MjData(mj_model)
        dc.qpos[:], dc.qvel[:], dc.ctrl[:] = qpos[k], qvel[k], ctrl[k]
        mujoco.mj_forward(mj_model, dc)
        err = np.linalg.norm(np.asarray(ours.qacc_smooth[k]) - dc.qacc_smooth)
        assert err <= QACC_C_RTOL * np.linalg.norm(dc.qacc_smooth), (k, err)


# physics.solve is mjx.solve with its Newton iterations in MJX's scan-based loop: the same
# operations in the same order, so its forward values equal mjx.solve's (seen: bitwise) at every
# iteration count. Its reverse-mode derivative is checked against central differences of the same
# float32 function: h = 1e-2 m/s on a contact acceleration of O(10-100) m/s² whose curvature in the
# sole speed is small at this state (seen: rel. error 1.3e-3), so 2 % bounds rounding and curvature.
SOLVE_SAME_ATOL = 1e-5  # relative to max |qacc| (seen: 0)
SOLVE_FD_STEP = 1e-2
SOLVE_FD_RTOL = 2e-2


def _contact_states(mx, idx, n=6, seed=0):
    """Stand poses pushed 0-5 mm into the floor, random joint offsets and velocities, the base
    falling at 1 m/s: every sole sphere in contact, the solver far from its warm start."""
    rng = np.random.default_rng(seed)
    q = np.tile(idx.stand_qpos, (n, 1))
    q[:, 2] -= 0.001 * np.arange(n)
    q[:, 7:] += rng.normal(0, 0.05, (n, mx.nq - 7))
    v = rng.normal(0, 1.0, (n, mx.nv))
    v[:, 2] = -1.0
    return jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)


def _pre_solve(mx, q, v):
    from hoap2_mjx.plant import physics

    d = mjx.make_data(mx).replace(qpos=q, qvel=v)
    return physics.fwd_acceleration(mx, mjx.fwd_actuation(mx, mjx.fwd_velocity(mx, mjx.fwd_position(mx, d))))


def test_solve_equals_mjx_solve_and_converges(mx, idx):
    from hoap2_mjx.plant import physics

    q, v = _contact_states(mx, idx)
    d = jax.jit(jax.vmap(lambda q, v: _pre_solve(mx, q, v)))(q, v)
    acc = {}
    for it in (1, 4, 10):
        m = mx.replace(opt=mx.opt.replace(iterations=it))
        ours = jax.jit(jax.vmap(lambda d: physics.solve(m, d)))(d)
        theirs = jax.jit(jax.vmap(lambda d: mjx.solve(m, d)))(d)
        for field in ("qacc", "qfrc_constraint"):
            a, b = np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field))
            np.testing.assert_allclose(a, b, rtol=0, atol=SOLVE_SAME_ATOL * np.abs(b).max(), err_msg=(it, field))
        acc[it] = np.asarray(ours.qacc)
    rel = lambda a: np.linalg.norm(a - acc[10], axis=1) / np.linalg.norm(acc[10], axis=1)
    # the one-iteration solve is far from converged on some of these states, 4 iterations is not
    assert rel(acc[1]).max() > 1e-2 and rel(acc[4]).max() < 1e-2, (rel(acc[1]), rel(acc[4]))


def test_solve_reverse_mode_matches_finite_differences(mx, idx):
    from hoap2_mjx.plant import physics

    q, v = _contact_states(mx, idx, n=1)
    m = mx.replace(opt=mx.opt.replace(iterations=4))
    f = lambda vz: physics.solve(m, _pre_solve(mx, q[0], v[0].at[2].set(vz))).qacc[2]
    g = float(jax.jit(jax.grad(f))(-1.0))
    fj = jax.jit(f)
    fd = (float(fj(-1.0 + SOLVE_FD_STEP)) - float(fj(-1.0 - SOLVE_FD_STEP))) / (2 * SOLVE_FD_STEP)
    assert abs(g - fd) <= SOLVE_FD_RTOL * abs(fd), (g, fd)
    # the reason physics.solve exists: MJX 3.17's own loop (lax.while_loop) has no reverse mode.
    # If this stops raising, MJX differentiates its solve and physics.solve can go.
    with pytest.raises(ValueError, match="while_loop"):
        jax.grad(lambda vz: mjx.solve(m, _pre_solve(mx, q[0], v[0].at[2].set(vz))).qacc[2])(-1.0)


# plant.fused_cholesky: the physics step's SPD solves as one kernel per rollout (its program
# through Pallas's interpreter here; Triton compiles the same one on a GPU). The same Cholesky
# algorithm as cho_factor / cho_solve in another rounding order: against float64 a few float32
# ulps times the condition (seen: 3e-7 relative on random systems and the model's M; 3e-6 to
# 1.1e-5 on the contact Hessians H, condition 6e4-1e5, where XLA's cho_solve gives 1.5e-6 to 6.6e-6).
SPD_RTOL = 2e-6  # relative to max |x|: well-conditioned random systems and the model's own M
SPD_VS_XLA = 3.0  # on the contact Hessians: the kernel's worst error at most this times XLA's
FUSED_SOLVE_RTOL = 5e-5  # the fused step's qacc against mjx.solve's, relative to max |qacc| (seen:
# 1.1e-5 after one Newton iteration, whose H⁻¹ step carries the solve's rounding at condition 1e5)


def test_fused_spd_solve_matches_float64(mx, idx):
    from hoap2_mjx.plant import fused_cholesky as fc

    rng = np.random.default_rng(3)
    n = mx.nv
    X = rng.normal(size=(4, n, n))
    A = np.einsum("bij,bkj->bik", X, X) + n * np.eye(n)
    q, v = _contact_states(mx, idx, n=2)
    d = jax.jit(jax.vmap(lambda q, v: _pre_solve(mx, q, v)))(q, v)
    A = np.concatenate([A, np.asarray(jax.vmap(lambda d: mjx.full_m(mx, d))(d), np.float64)])  # M of two states
    b = rng.normal(size=(len(A), n))
    x = np.asarray(jax.jit(jax.vmap(lambda A, b: fc.spd_solve(A, b, interpret=True)))(
        jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32)))
    x64 = np.linalg.solve(A, b[..., None])[..., 0]
    err = np.abs(x - x64).max(1) / np.abs(x64).max(1)
    assert err.max() <= SPD_RTOL, err
    # a non-positive pivot is NaN, as cho_factor's; a wrong shape is refused by name
    # the Newton solver's H = M + Jᵀ diag(D·active) J at the contact states, from the smooth start
    from mujoco.mjx._src import solver as S, support

    def hessian(d):
        ctx = S.Context.create(mx, d.replace(qacc=d.qacc_smooth), grad=False)
        h = support.full_m(mx, d) + (d._impl.efc_J.T * d._impl.efc_D * ctx.active) @ d._impl.efc_J
        return (h + h.T) * 0.5, ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint

    q, v = _contact_states(mx, idx)
    H, g = jax.jit(jax.vmap(hessian))(jax.jit(jax.vmap(lambda q, v: _pre_solve(mx, q, v)))(q, v))
    x64 = np.linalg.solve(np.asarray(H, np.float64), np.asarray(g, np.float64)[..., None])[..., 0]
    rel = lambda x: np.abs(np.asarray(x) - x64).max(1) / np.abs(x64).max(1)
    kernel = rel(jax.jit(jax.vmap(lambda A, b: fc.spd_solve(A, b, interpret=True)))(H, g))
    xla = rel(jax.jit(jax.vmap(fc.reference_solve))(H, g))
    assert kernel.max() <= SPD_VS_XLA * xla.max(), (kernel, xla)
    A_bad = jnp.asarray(A[0], jnp.float32).at[3, 3].set(-5.0)
    assert np.isnan(np.asarray(fc.spd_solve(A_bad, jnp.ones(n), interpret=True))).all()
    # under differentiation the kernel does not run: its derivative is cho_solve's, bitwise
    A0, b0 = jnp.asarray(A[0], jnp.float32), jnp.asarray(b[0], jnp.float32)
    grads = [jax.jit(jax.grad(lambda A: f(A, b0)[2]))(A0) for f in (fc.reference_solve, fc.spd_solve)]
    np.testing.assert_array_equal(grads[0], grads[1])
    with pytest.raises(ValueError, match="not one n × n system"):
        fc.spd_solve(jnp.eye(3), jnp.ones(4), interpret=True)
    with pytest.raises(ValueError, match="33 unknowns"):
        fc.spd_solve(jnp.eye(33), jnp.ones(33), interpret=True)


def interpret_spd_solve(mp):
    """The fused SPD solve's program through Pallas's interpreter (Triton compiles it on a GPU)."""
    from hoap2_mjx.plant import fused_cholesky as fc

    kernel = fc._kernel_solve
    mp.setattr(fc, "_kernel_solve", lambda A, b, interpret: kernel(A, b, interpret=True))


def test_fused_spd_solve_lowers_to_triton_for_cuda():
    """The kernel's program lowers to Triton for a CUDA GPU (cross-platform lowering on this CPU):
    an op Pallas's Triton backend cannot lower fails here, not on the first GPU run."""
    from hoap2_mjx.plant import fused_cholesky as fc

    f = jax.jit(jax.vmap(fc.spd_solve))
    s = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    text = f.trace(s(8, 26, 26), s(8, 26)).lower(lowering_platforms=("cuda",)).as_text()
    assert "xla.gpu.triton" in text and "grid_x = 8" in text  # one program per rollout


def test_fused_solves_step_matches_mjx(mx, idx, monkeypatch):
    from hoap2_mjx.plant import physics

    interpret_spd_solve(monkeypatch)
    assert physics.fused_solves_fit(mx) is None
    q, v = _contact_states(mx, idx)

    def pre(q, v, fused):
        d = mjx.make_data(mx).replace(qpos=q, qvel=v)
        d = mjx.fwd_actuation(mx, mjx.fwd_velocity(mx, physics.fwd_position(mx, d, fused)))
        return physics.fwd_acceleration(mx, d, fused)

    d_ref = jax.jit(jax.vmap(lambda q, v: pre(q, v, False)))(q, v)
    d_fus = jax.jit(jax.vmap(lambda q, v: pre(q, v, True)))(q, v)
    # fwd_position without factor_m: every field the same bitwise but the factor, left as it was
    for path, a in jax.tree_util.tree_leaves_with_path(d_fus):
        name = jax.tree_util.keystr(path)
        b = dict(jax.tree_util.tree_leaves_with_path(d_ref))[path]
        if name.endswith(".qLD"):
            assert not np.array_equal(np.asarray(a), np.asarray(b))  # factor_m did not run
        elif "qacc_smooth" in name:
            np.testing.assert_allclose(a, b, rtol=0, atol=SPD_RTOL * np.abs(b).max())
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    for it, loop in ((1, "while"), (4, "while"), (4, "scan")):
        m = mx.replace(opt=mx.opt.replace(iterations=it))
        ours = jax.jit(jax.vmap(lambda d: physics.solve(m, d, loop, fused_solves=True)))(d_fus)
        theirs = jax.jit(jax.vmap(lambda d: mjx.solve(m, d)))(d_ref)
        for field in ("qacc", "qfrc_constraint"):
            a, b = np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field))
            np.testing.assert_allclose(a, b, rtol=0, atol=FUSED_SOLVE_RTOL * np.abs(b).max(), err_msg=(it, loop, field))


def test_bench_bare_step_with_fused_solves_is_mjx_step(mx, idx, monkeypatch):
    """bench's bare step on the closed loop's physics (its fused solves) is mjx.step to rounding."""
    from hoap2_mjx.jobs import bench
    from hoap2_mjx.plant import physics

    interpret_spd_solve(monkeypatch)
    q, v = _contact_states(mx, idx, n=3)
    d = jax.vmap(lambda q, v: mjx.make_data(mx).replace(qpos=q, qvel=v))(q, v)
    ours = jax.jit(jax.vmap(lambda d: bench.bare_step(mx, d, "while", fused_solves=True)))(d)
    theirs = jax.jit(jax.vmap(lambda d: mjx.step(mx, d)))(d)
    for field in ("qvel", "qacc"):
        a, b = np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field))
        np.testing.assert_allclose(a, b, rtol=0, atol=FUSED_SOLVE_RTOL * np.abs(b).max(), err_msg=field)


def test_fused_solves_fit_names_what_does_not_fit(mx):
    from mujoco.mjx._src.types import ConeType, SolverType

    from hoap2_mjx.plant import physics

    cg = mx.replace(opt=mx.opt.replace(solver=SolverType.CG))
    assert "not Newton" in physics.fused_solves_fit(cg)
    assert "not pyramidal" in physics.fused_solves_fit(mx.replace(opt=mx.opt.replace(cone=ConeType.ELLIPTIC)))
    with pytest.raises(ValueError, match="not Newton"):
        physics.solve(cg, mjx.make_data(mx), fused_solves=True)
