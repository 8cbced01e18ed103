"""DCM-GI wrench distribution (seed eqs. 3, 12; DESIGN §1, §6.7; REFERENCE §4, §13).

Two feet k = 1, 2 with sole points r_k. Foot wrench F_k = (f_k, n_k), the moment n_k taken
about r_k; stacked F = (F_1, F_2) ∈ R¹². The contact map C_c (6×12) gives the CoM wrench
(force; moment about r_C):  C_c F = Σ_k (f_k, n_k + (r_k − r_C) × f_k).
The reference wrench is distributed by the weighted generalised inverse without the
null-space term:

  F = W⁻¹ C_cᵀ (C_c W⁻¹ C_cᵀ)⁻¹ (L̇_C,ref + G),   G = (0, 0, +M g, 0, 0, 0),

in the scale-invariant form W⁻¹ = diag(a_1 E6, a_2 E6) (a = share weights), so a foot with
a_k = 0 gets exactly zero and nothing is ever divided by a weight. All vectors world frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hoap2_mjx.plant.dynamics import skew
from hoap2_mjx.plant.precision import solve_precision
from hoap2_mjx.controller.dcm import G
from hoap2_mjx.controller.tasks import chol_solve

ArrayLike = jax.typing.ArrayLike
Array = jax.Array


# Tikhonov term of the 6×6 solve, relative to its mean diagonal. C_c W⁻¹ C_cᵀ is well
# conditioned for any a ≥ 0 with a_1 + a_2 > 0 (each block C_k is unit-triangular, for
# |r_k − r_C| ≈ 0.25 m its eigenvalues of C_k C_kᵀ lie in ≈ [0.78, 1.3]), so the term is
# only a guard: 1e-6 is ~10 float32 ulps and biases C_c F by ≤ ~1e-6 relative.
REL_REG: float = 1e-6
# Absolute floor so that a = (0, 0) (no foot loaded) still factorises (F = 0 then).
ABS_REG: float = 1e-12


def contact_map(r_feet: ArrayLike, r_C: ArrayLike) -> Array:
    """C_c = [C_1, C_2] (6×12),  C_k = [[E3, 0], [[(r_k − r_C)×], E3]]  (eq. 3).

    Args: r_feet (2, 3) sole points; r_C (3,) CoM.  Returns (6, 12).
    """
    r_feet = jnp.asarray(r_feet)
    eye = jnp.eye(3, dtype=r_feet.dtype)
    zero = jnp.zeros((3, 3), dtype=r_feet.dtype)

    def block(r_k: Array) -> Array:
        return jnp.block([[eye, zero], [skew(r_k - r_C), eye]])

    return jnp.concatenate([block(r_feet[0]), block(r_feet[1])], axis=1)


def smooth_clip01(x: ArrayLike, sharpness: ArrayLike) -> Array:
    """Softplus clip  c_β(x) = (softplus(βx) − softplus(β(x − 1)))/β  ≈ clip(x, 0, 1).

    Smooth, strictly increasing, maps R → (0, 1), symmetric (c(1 − x) = 1 − c(x)), error
    ≤ log(2)/β (at x = 0 and 1), slope 1/2 at the ends instead of a kink. β in 1/share.
    """
    x = jnp.asarray(x)
    return (jax.nn.softplus(sharpness * x) - jax.nn.softplus(sharpness * (x - 1.0))) / sharpness


def support_share(
    r_I_xy: ArrayLike,
    r1_xy: ArrayLike,
    r2_xy: ArrayLike,
    sharpness: ArrayLike | None = None,
) -> Array:
    """Share of foot 1:  s = clip(dᵀ(r_I − r_2)/|d|², 0, 1),  d = r_1 − r_2  (DESIGN §6.7).

    s = 1 with r_I over foot 1, 0 over foot 2, linear along the line between the feet.
    ``sharpness=None`` (default) uses the exact clip; a float β uses ``smooth_clip01``
    (useful gradients at the ends; e.g. β = 50 ⇒ ≤ 0.014 share error there).
    Coincident feet (|d|² ≤ 1e-12 m²) give s = 1/2. Args (2,) each; returns ().
    """
    r_I_xy, r1_xy, r2_xy = jnp.asarray(r_I_xy), jnp.asarray(r1_xy), jnp.asarray(r2_xy)
    d = r1_xy - r2_xy
    dd = jnp.dot(d, d, precision=solve_precision())
    ok = dd > 1e-12
    x = jnp.where(ok, jnp.dot(d, r_I_xy - r2_xy, precision=solve_precision()) / jnp.where(ok, dd, 1.0), 0.5)
    if sharpness is None:
        return jnp.clip(x, 0.0, 1.0)
    return smooth_clip01(x, sharpness)


def double_support_weights(s: ArrayLike) -> Array:
    """Double-support weights a = (s, 1 − s) for ``distribute``; single support on foot 1 is s = 1."""
    s = jnp.asarray(s)
    return jnp.stack([s, 1.0 - s])


def distribute(
    C_c: ArrayLike,
    share_weights: ArrayLike,
    wrench: ArrayLike,
    rel_reg: float = REL_REG,
    solver: str = "unrolled",
) -> Array:
    """Weighted generalised inverse  F = W⁻¹C_cᵀ (C_c W⁻¹ C_cᵀ + ε I)⁻¹ wrench  (eq. 12).

    W⁻¹ = diag(a_1 E6, a_2 E6) with a = share_weights ≥ 0; the 6×6 system
    A = Σ_k a_k C_k C_kᵀ is solved by Cholesky with ε = rel_reg · tr(A)/6 + ABS_REG
    (see REL_REG). C_c F = wrench − ε y (y the 6-vector solved for), i.e. exact to
    ~rel_reg relative; a foot with a_k = 0 gets exactly F_k = 0.

    Args:
      C_c: (6, 12) from ``contact_map``.  share_weights: (2,).  wrench: (6,) the CoM
      wrench to realise, e.g. L̇_C,ref + ``gravity_wrench(M)``.  solver: tasks.SOLVERS (static).
    Returns:
      F: (12,) = (f_1, n_1, f_2, n_2), moments about the sole points.
    """
    C_c = jnp.asarray(C_c)
    a = jnp.asarray(share_weights)
    w_inv = jnp.repeat(a, 6)                                       # (12,) diag of W⁻¹
    CW = C_c * w_inv[None, :]                                      # C_c W⁻¹
    A = jnp.matmul(CW, C_c.T, precision=solve_precision())
    eps = rel_reg * jnp.trace(A) / 6.0 + ABS_REG
    A = A + eps * jnp.eye(6, dtype=A.dtype)
    y = chol_solve(A, jnp.asarray(wrench), solver)
    return jnp.matmul(CW.T, y, precision=solve_precision())


def gravity_wrench(M: ArrayLike, g: ArrayLike = G) -> Array:
    """G = (0, 0, +M g, 0, 0, 0): the paper's gravity term moved to the right-hand side,
    so that Σ f_k = ṗ_ref + M g e_z (DESIGN §6.7). Returns (6,)."""
    M = jnp.asarray(M, dtype=float)
    z = jnp.zeros_like(M)
    return jnp.stack([z, z, M * g, z, z, z])


def limit_cop(F: ArrayLike, R_feet: ArrayLike, half_extent: ArrayLike, margin: ArrayLike) -> tuple[Array, Array]:
    """Clip each foot's CoP into its sole rectangle shrunk by `margin` (REFERENCE §3's limiter,
    applied per foot). Optional; DCM-GI itself guarantees no unilateral limit (DESIGN §1).

    Per foot k, in its sole frame (R_k): f = R_kᵀ f_k, n = R_kᵀ n_k, the CoP is
    p = (−n_y/f_z, n_x/f_z); f_z ← max(f_z, 0); p ← clip(p, −(h − m), h − m); n_x ← p_y f_z,
    n_y ← −p_x f_z (n_z and f_xy kept). Returns (F_limited (12,), clipped (2,) bool).
    """
    F = jnp.asarray(F).reshape(2, 6)
    R = jnp.asarray(R_feet)
    lim = jnp.asarray(half_extent) - margin
    f_l = jnp.einsum("kji,kj->ki", R, F[:, :3])
    n_l = jnp.einsum("kji,kj->ki", R, F[:, 3:])
    fz = jnp.maximum(f_l[:, 2], 0.0)
    safe = jnp.where(fz > 1e-6, fz, 1.0)
    p = jnp.stack([-n_l[:, 1] / safe, n_l[:, 0] / safe], -1)
    p_c = jnp.clip(p, -lim, lim)
    clipped = jnp.any(jnp.abs(p_c - p) > 1e-9, -1) | (f_l[:, 2] < 0)
    n_new = jnp.stack([p_c[:, 1] * fz, -p_c[:, 0] * fz, n_l[:, 2]], -1)
    f_new = f_l.at[:, 2].set(fz)
    out = jnp.concatenate([jnp.einsum("kij,kj->ki", R, f_new), jnp.einsum("kij,kj->ki", R, n_new)], -1)
    return out.reshape(12), clipped
