"""Centroidal dynamics of the floating-base robot (seed eq. 1, 4-8, 17-20), pure JAX.

Everything is in the world frame. Notation (seed): M total mass, r_C CoM, ω_B base (torso)
angular velocity, θ ∈ R^n joint angles (n = 25 hinges, 20 welded), quasi-velocity V_M = (ṙ_C, ω_B) (the CRB twist).

MuJoCo's free joint uses qvel = (v_B (world, torso origin), ω_B^local (torso frame), θ̇), so
the world base angular velocity is ω_B = R_B ω_B^local. All per-body quantities come from
`mjx.Data` after the position and velocity stages (kinematics, com_pos, com_vel): c-frame
motion vectors `cdof`, `cdof_dot`, `cvel` are (angular, linear) about `subtree_com[root]`.

Input `d` must have gone through `mjx.forward` (or at least kinematics, com_pos, com_vel).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hoap2_mjx.plant.precision import solve_precision
from hoap2_mjx.plant.model import ModelIndex

Array = jax.Array


def skew(v: jax.typing.ArrayLike) -> Array:
    """[v×] (..., 3, 3) for v (..., 3), with [v×] u = v × u."""
    v = jnp.asarray(v)
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack([
        jnp.stack([z, -v[..., 2], v[..., 1]], -1),
        jnp.stack([v[..., 2], z, -v[..., 0]], -1),
        jnp.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


@dataclasses.dataclass(frozen=True)
class BodyTables:
    """Static per-model tables (NumPy): ancestor masks and free-joint rotational dofs."""

    ancestor: np.ndarray  # (nbody, nv) bool: dof j moves body i
    quat_dof: np.ndarray  # (nv,) bool: rotational dof of a free/ball joint
    dof_body: np.ndarray  # (nv,) body of each dof
    root: int  # the free body (torso)


def body_tables(m: mujoco.MjModel | mjx.Model, root: int = 1) -> BodyTables:
    nb, nv = m.nbody, m.nv
    parent = np.asarray(m.body_parentid)
    dof_body = np.asarray(m.dof_bodyid)
    anc = np.zeros((nb, nv), bool)
    for i in range(nb):
        b = i
        while b > 0:
            anc[i] |= dof_body == b
            b = parent[b]
    jtype = np.asarray(m.jnt_type)[np.asarray(m.dof_jntid)]
    adr = np.asarray(m.jnt_dofadr)[np.asarray(m.dof_jntid)]
    quat = (jtype == mujoco.mjtJoint.mjJNT_BALL) | (
        (jtype == mujoco.mjtJoint.mjJNT_FREE) & (np.arange(nv) >= adr + 3))
    return BodyTables(ancestor=anc, quat_dof=quat, dof_body=dof_body, root=root)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BodyMotion:
    """Per-body CoM kinematics (world frame), bodies 1..nbody-1 (world excluded).

    Jp, Jr:   (nb, 3, nv) Jacobians of the body CoM point and the body angular velocity.
    v, w:     (nb, 3) CoM linear and angular velocity.
    a_bias, alpha_bias: (nb, 3) CoM linear / angular acceleration at q̈ = 0 (J̇ q̇).
    """

    Jp: Array
    Jr: Array
    v: Array
    w: Array
    a_bias: Array
    alpha_bias: Array


def _motion_cross(a: Array, b: Array) -> Array:
    """Spatial motion cross product a ×_m b, vectors ordered (angular, linear)."""
    return jnp.concatenate([jnp.cross(a[:3], b[:3]),
                            jnp.cross(a[:3], b[3:]) + jnp.cross(a[3:], b[:3])])


def point_motion(d: mjx.Data, tables: BodyTables, mask: Array, cvel: Array,
                 offset: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Kinematics of a point rigidly attached to a body, world frame.

    mask: (nv,) dofs that move the body; cvel: (6,) the body's c-frame velocity (ω, v_o);
    offset: p − o, o = subtree_com[root]. Returns (Jp (3, nv), Jr (3, nv), v_p, ω, a_bias,
    α_bias): Jp col j = cdof_j,lin + cdof_j,ang × (p − o); at q̈ = 0 the spatial acceleration is
    Σ_j ċdof_j q̇_j (free-joint rotational dofs: ċdof = cvel ×_m cdof, as mj_jacDot), and the
    classical point acceleration is a_p = a_o + α × (p − o) + ω × v_p.
    """
    cdof = d.cdof
    Jp = ((cdof[:, 3:] + jnp.cross(cdof[:, :3], offset)) * mask[:, None]).T
    Jr = (cdof[:, :3] * mask[:, None]).T
    w = cvel[:3]
    v = cvel[3:] + jnp.cross(w, offset)
    cdot_q = jax.vmap(_motion_cross)(d.cvel[tables.dof_body], cdof)  # own body's cvel
    cdot = jnp.where(jnp.asarray(tables.quat_dof)[:, None], cdot_q, d.cdof_dot)
    acc = (cdot * (mask * d.qvel)[:, None]).sum(0)
    a_bias = acc[3:] + jnp.cross(acc[:3], offset) + jnp.cross(w, v)
    return Jp, Jr, v, w, a_bias, acc[:3]


def body_motion(m: mjx.Model, d: mjx.Data, tables: BodyTables) -> BodyMotion:
    """CoM Jacobians, velocities and bias accelerations of every body (see point_motion)."""
    o = d.subtree_com[tables.root]
    anc = jnp.asarray(tables.ancestor[1:], dtype=d.qvel.dtype)  # (nb, nv)
    offs = d.xipos[1:] - o
    Jp, Jr, v, w, a_bias, alpha_bias = jax.vmap(point_motion, in_axes=(None, None, 0, 0, 0))(
        d, tables, anc, d.cvel[1:], offs)
    return BodyMotion(Jp=Jp, Jr=Jr, v=v, w=w, a_bias=a_bias, alpha_bias=alpha_bias)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Centroidal:
    """Centroidal quantities (world frame) — seed eq. 1, 5, 7, 8, 17-20.

    mass:       M.
    com, com_vel: r_C, ṙ_C (3,).
    com_acc_bias: J̇_C q̇ (3,), CoM acceleration at q̈ = 0 (MuJoCo coordinates).
    R_B:        torso orientation (3, 3); omega_B: ω_B world (3,).
    I_C:        CRB ("locked") inertia about the CoM, Σ_i (R_i Ī_i R_iᵀ − m_i [r_Ci×]²).
    I_C_inv:    I_C⁻¹ (closed form, `inv3`): every I_C solve of the tick is a product.
    I_C_dot:    İ_C (3, 3).
    H_C:        coupling inertia (3, n): l_C = I_C ω_B + H_C θ̇.
    J_omega:    J_ω = I_C⁻¹ H_C; relative angular velocity Δω = J_ω θ̇ = ω_C − ω_B.
    l_C:        system angular momentum about the CoM (3,).
    c_m:        İ_C ω_B + Ḣ_C θ̇ (3,): l̇_C = I_C ω̇_B + H_C θ̈ + c_m (seed eq. 1, upper rows).
    A_ang:      (3, nv) angular rows of the centroidal momentum matrix in MuJoCo coordinates
                (l_C = A_ang qvel; cf. mj_angmomMat). J_com: (3, nv) CoM Jacobian.
    """

    mass: Array
    com: Array
    com_vel: Array
    com_acc_bias: Array
    R_B: Array
    omega_B: Array
    I_C: Array
    I_C_inv: Array
    I_C_dot: Array
    H_C: Array
    J_omega: Array
    l_C: Array
    c_m: Array
    A_ang: Array
    J_com: Array

    @property
    def omega_C(self) -> Array:
        """System angular velocity ω_C = I_C⁻¹ l_C (seed eq. 17)."""
        return self.I_C_inv @ self.l_C

    @property
    def delta_omega(self) -> Array:
        """Relative angular velocity Δω = J_ω θ̇ = ω_C − ω_B (seed eq. 18-20)."""
        return self.omega_C - self.omega_B


def centroidal(m: mjx.Model, d: mjx.Data, idx: ModelIndex | None = None,
               tables: BodyTables | None = None, motion: BodyMotion | None = None) -> Centroidal:
    """Centroidal quantities of `d` (after mjx.forward). See `Centroidal` for the equations."""
    tables = body_tables(m) if tables is None else tables
    bm = body_motion(m, d, tables) if motion is None else motion
    root = tables.root
    mass_i = m.body_mass[1:]
    M = mass_i.sum()
    com = d.subtree_com[root]
    r = d.xipos[1:] - com  # r_Ci
    # world inertia of each body about its CoM: R_i diag(Ī_i) R_iᵀ (ximat = inertial frame)
    Rm = d.ximat[1:]
    I_w = jnp.einsum("bij,bj,bkj->bik", Rm, m.body_inertia[1:], Rm)
    S = skew(r)
    # per-body rotational inertia about the CoM, P_i = I_i − m_i [r_Ci×]², and first moment m_i r_Ci
    P = I_w - mass_i[:, None, None] * S @ S
    I_C = P.sum(0)
    # Centroidal momentum matrix by composite inertias. Column j is the momentum about the CoM
    # of the bodies dof j moves (anc[i, j] = 1) when that subtree moves with the c-frame twist
    # cdof_j = (ω_j, v_j) (velocity of the point at the CoM): L = I_j ω_j + c_j × v_j,
    # p = m_j v_j + ω_j × c_j, with I_j = Σ_i anc_ij P_i, c_j = Σ_i anc_ij m_i r_Ci,
    # m_j = Σ_i anc_ij m_i. Same sums as Σ_i m_i [r_Ci×] Jp_i + I_i Jr_i, without the per-body
    # (3, nv) Jacobians. The subtree sums are products with the constant 0/1 mask: one GEMM over
    # the batch, at HIGHEST precision off the CPU (a default-precision GPU dot may round its
    # inputs to TF32). Not masked multiply-reduces: XLA's CPU SPMD partitioner computed
    # (sub[:, :, None, None] * P).sum(1) wrongly with one rollout per device (tests/test_sweep.py::test_two_host_devices_match_one).
    sub = jnp.asarray(tables.ancestor[1:].T, dtype=r.dtype)  # (nv, nb): sub[j, i] = anc[i, j]
    first = mass_i[:, None] * r
    hp = solve_precision()
    I_dof = jnp.einsum("ji,ikl->jkl", sub, P, precision=hp)
    c_dof = jnp.matmul(sub, first, precision=hp)
    m_dof = jnp.matmul(sub, mass_i, precision=hp)
    w_dof, v_dof = d.cdof[:, :3], d.cdof[:, 3:]
    A_ang = ((I_dof * w_dof[:, None, :]).sum(-1) + jnp.cross(c_dof, v_dof)).T
    J_com = (m_dof[:, None] * v_dof + jnp.cross(w_dof, c_dof)).T / M
    com_vel = J_com @ d.qvel
    com_acc_bias = (mass_i[:, None] * bm.a_bias).sum(0) / M
    R_B = d.xmat[root]
    dadr = m.jnt_dofadr[m.body_jntadr[root]]
    omega_B = R_B @ d.qvel[dadr + 3: dadr + 6]
    jd = idx.joint_dadr if idx is not None else np.arange(dadr + 6, m.nv)
    H_C = A_ang[:, jd]
    l_C = A_ang @ d.qvel
    # İ_C = Σ ([ω_i×]I_i − I_i[ω_i×]) + m_i d/dt([r×]ᵀ[r×]), ṙ_Ci = v_i − ṙ_C
    Wx = skew(bm.w)
    rdot = bm.v - com_vel
    eye = jnp.eye(3, dtype=r.dtype)
    rr = jnp.einsum("bi,bi->b", r, rdot)
    dSS = (2 * rr[:, None, None] * eye - jnp.einsum("bi,bj->bij", rdot, r)
           - jnp.einsum("bi,bj->bij", r, rdot))
    I_C_dot = (Wx @ I_w - I_w @ Wx + mass_i[:, None, None] * dSS).sum(0)
    # c_m = d/dt(A_ang) q̇ = Σ m_i r_Ci × a_i + I_i α_i + ω_i × I_i ω_i   (q̈ = 0)
    Iw_w = jnp.einsum("bij,bj->bi", I_w, bm.w)
    c_m = (mass_i[:, None] * jnp.cross(r, bm.a_bias) + jnp.einsum("bij,bj->bi", I_w, bm.alpha_bias)
           + jnp.cross(bm.w, Iw_w)).sum(0)
    I_C_inv = inv3(I_C)
    J_omega = I_C_inv @ H_C
    return Centroidal(mass=M, com=com, com_vel=com_vel, com_acc_bias=com_acc_bias, R_B=R_B,
                      omega_B=omega_B, I_C=I_C, I_C_inv=I_C_inv, I_C_dot=I_C_dot, H_C=H_C, J_omega=J_omega,
                      l_C=l_C, c_m=c_m, A_ang=A_ang, J_com=J_com)


def omega_dot_bias(c: Centroidal) -> Array:
    """J̇_ω θ̇ = I_C⁻¹ (c_m − İ_C ω_C) (REFERENCE §1: J̇_ω = I_C⁻¹(Ḣ_C − İ_C J_ω))."""
    return c.I_C_inv @ (c.c_m - c.I_C_dot @ c.omega_C)


def inv3(A: Array) -> Array:
    """Inverse of a 3×3 matrix by its adjugate, A⁻¹ = adj(A)/det(A) (rows of adj(A)ᵀ are
    cross products of A's columns). Elementwise, so XLA fuses it into its neighbours; a
    jnp.linalg.solve is an LU library call per batch on a GPU. For the well-conditioned 3×3
    systems of the tick (I_C, the crb re-solve's Jacobian), not for near-singular ones."""
    a0, a1, a2 = A[:, 0], A[:, 1], A[:, 2]
    rows = jnp.stack([jnp.cross(a1, a2), jnp.cross(a2, a0), jnp.cross(a0, a1)])  # adj(A)
    return rows / jnp.dot(a0, rows[0])
