"""Sole frames and the mixed (CRB) coordinates of the equation of motion (seed eq. 1-2, 31).

Mixed generalised velocity q̇_M = (ṙ_C, ω_B, θ̇) (world frame), MuJoCo's qvel = T q̇_M with

    v_B = ṙ_C − J_C,ω ω_B^local − J_C,θ θ̇,   ω_B^local = R_Bᵀ ω_B,   θ̇ = θ̇,

(J_C the CoM Jacobian in MuJoCo coordinates; its base-translation block is E3). Then
q̈ = T q̈_M + Ṫ q̇_M with Ṫ q̇_M = (−J̇_C q̇, 0, 0) (the angular term vanishes: Ṙ_Bᵀ ω_B = 0).
Pre-multiplying MuJoCo's M q̈ + b = S τ + Σ_k J_kᵀ F_k by Tᵀ gives the mixed equation whose
joint rows are exact (REFERENCE §1):

    H_Cᵀ ω̇_B + M_θC θ̈ + c_θC = τ + J_cMᵀ F_c,      (gravity cancels in these rows)

with M_M = Tᵀ M T (M_θC its joint block), c_θC the joint rows of Tᵀ(b + M Ṫ q̇_M) (the Ṫ term
also cancels there), and J_cM = joint columns of J_c T. The base columns of J_k T are the
constant map T_C2k = [[E3, −[(r_k − r_C)×]], [0, E3]], the transpose of the contact map C_c.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx.plant.dynamics import BodyTables, Centroidal, point_motion
from hoap2_mjx.plant.model import ModelIndex

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Feet:
    """Sole frames (left, right), world frame; site on the sole plane at the sphere-grid centre.

    pos (2, 3), R (2, 3, 3), J (2, 6, nv) rows (linear at the sole point; angular),
    twist (2, 6) = J q̇, bias (2, 6) = J̇ q̇ (MuJoCo coordinates).
    """

    pos: Array
    R: Array
    J: Array
    twist: Array
    bias: Array


def feet(m: mjx.Model, d: mjx.Data, idx: ModelIndex, tables: BodyTables) -> Feet:
    o = d.subtree_com[tables.root]
    anc = jnp.asarray(tables.ancestor[idx.foot_body], dtype=d.qvel.dtype)
    pos = d.site_xpos[idx.sole_site]
    Jp, Jr, v, w, a, al = jax.vmap(point_motion, in_axes=(None, None, 0, 0, 0))(
        d, tables, anc, d.cvel[idx.foot_body], pos - o)
    J = jnp.concatenate([Jp, Jr], axis=1)
    return Feet(pos=pos, R=d.site_xmat[idx.sole_site], J=J,
                twist=jnp.concatenate([v, w], -1), bias=jnp.concatenate([a, al], -1))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Mixed:
    """Mixed-coordinate quantities (REFERENCE §1). n joints, nv = 6 + n (25 and 31; welded 20 and 26).

    T (nv, nv):         qvel = T q̇_M.
    qvel_M (nv,):       q̇_M = (ṙ_C, ω_B, θ̇).
    M_M (nv, nv):       Tᵀ M T = [[M E3, 0, 0], [0, I_C, H_C], [0, H_Cᵀ, M_θC]].
    M_thetaC (n, n), c_thetaC (n,): joint block and joint-row bias (gravity included; it cancels).
    J_cM (2, 6, n):     joint columns of J_k T per foot (non-zero arm columns: the arms move r_C).
    C_T (2, 6, 6):      base columns of J_k T (= T_C2k).
    h (2, 6):           foot acceleration at q̈_M = 0: J_k Ṫ q̇_M + J̇_k q̇.
    M (nv, nv), qfrc_bias (nv,): MuJoCo's (armature included).
    """

    T: Array
    qvel_M: Array
    M_M: Array
    M_thetaC: Array
    c_thetaC: Array
    J_cM: Array
    C_T: Array
    h: Array
    M: Array
    qfrc_bias: Array


def coordinate_map(c: Centroidal, nv: int, jd) -> Array:
    """T (nv, nv) with qvel = T q̇_M (module docstring); jd: the joints' dof addresses."""
    T = jnp.zeros((nv, nv), c.J_com.dtype)
    T = T.at[0:3, 0:3].set(jnp.eye(3))
    T = T.at[0:3, 3:6].set(-c.J_com[:, 3:6] @ c.R_B.T)
    T = T.at[0:3, jd].set(-c.J_com[:, jd])
    T = T.at[3:6, 3:6].set(c.R_B.T)
    return T.at[jd, jd].set(1.0)


def mixed_from(M: Array, qfrc_bias: Array, qvel: Array, idx: ModelIndex, c: Centroidal, f: Feet) -> Mixed:
    """`mixed` from MuJoCo's dense joint-space inertia M (armature included) and bias forces."""
    nv = M.shape[0]
    n = idx.joint_dadr.shape[0]
    jd = idx.joint_dadr
    T = coordinate_map(c, nv, jd)
    M_M = T.T @ M @ T
    Tdq = jnp.zeros(nv, qvel.dtype).at[0:3].set(-c.com_acc_bias)  # Ṫ q̇_M
    c_M = T.T @ (qfrc_bias + M @ Tdq)
    JT = f.J @ T  # (2, 6, nv)
    qvel_M = jnp.concatenate([c.com_vel, c.omega_B, qvel[jd]])
    h = f.J @ Tdq + f.bias
    return Mixed(T=T, qvel_M=qvel_M, M_M=M_M, M_thetaC=M_M[6:, 6:][:n, :n],
                 c_thetaC=c_M[6:], J_cM=JT[:, :, 6:], C_T=JT[:, :, :6], h=h, M=M,
                 qfrc_bias=qfrc_bias)


def mixed(m: mjx.Model, d: mjx.Data, idx: ModelIndex, c: Centroidal, f: Feet) -> Mixed:
    return mixed_from(mjx.full_m(m, d), d.qfrc_bias, d.qvel, idx, c, f)
