"""The physics step's SPD solves x = A⁻¹ b as one fused GPU kernel per rollout (Pallas).

MJX solves two dense SPD systems of the dofs each step (`jacobian="dense"`), both by a Cholesky
factor and two triangular solves (`jax.scipy.linalg.cho_factor` / `cho_solve`):

    qacc_smooth = M⁻¹ qfrc_smooth                   (`factor_m` in fwd_position, `solve_m` after)
    Mgrad       = H⁻¹ grad,  H = M + Jᵀ diag(D·active) J    (Newton, `solver._update_gradient`,
                                                      at the solve's start and in every iteration)

On a GPU XLA calls cuSOLVER's batched `potrf` and cuBLAS's batched `trsm` for them: 0.71 ms of a
4.0 ms closed-loop tick at batch 8,192 on an H200 for the three factorisations alone, for
26 × 26 matrices. With this kernel the closed loop at 32,768 runs 8 % faster on that card
(docs/performance.md, "The physics step's SPD solves fused"). Here one Triton program per rollout holds A (padded
to NP × NP), b and the factor in registers and runs the same algorithm, right-looking:

    for k < n:   l = A[:, k] / √A_kk (rows ≥ k),  A ← A − l lᵀ,  column k of A ← l   (A = L Lᵀ)
                 y_k = b_k / L_kk,  b_i ← b_i − L_ik y_k (i > k)                     (L y = b)
    for k ≥ 0 descending:  x_k = y_k / L_kk,  y_j ← y_j − L_kj x_k (j < k)           (Lᵀ x = y)

The same maths as cho_factor / cho_solve (A = UᵀU with U = Lᵀ), in another order of rounding:
equal to float32 rounding, not bitwise. A non-positive pivot gives NaN, as cuSOLVER's factor does.
Padding is exact: the padded rows and columns of A and b are zero, the loops stop at n, so the
padded entries of x stay 0. Row and column k are read by masked sums (registers cannot be
indexed). The factor itself is not returned: nothing in the step reads MJX's `qLD` besides
`solve_m` (physics.fwd_position says where the step skips it).

Differentiation, backends: as controller.fused_levels (a custom JVP through cho_factor /
cho_solve, so a gradient is the XLA stage's; the XLA stage off a GPU; `interpret=True` runs the
kernel's program through Pallas's interpreter on any backend, for the tests).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hoap2_mjx.plant.fused import pad, triton_params, with_reference_derivative

Array = jax.Array

NP = 32  # unknowns, padded (n ≤ 32)
# Warps per program (one rollout). The whole closed loop at batch 32,768 on one H100, one process,
# each count traced and compiled anew (scripts/loop_variants.py): 0.869 of bare mjx.step at 1 warp,
# 0.810 at 2, 0.705 at 4. At 2 the solve alone took 0.73 of cuSOLVER + cuBLAS's time at 32,768 on
# an H200, 0.77 at 8,192 (scripts/fused_solves_check.py). The count should change no result: the
# kernel's arithmetic is elementwise (its sums add exact zeros to one entry), so no order of it
# depends on how the tile is spread over the threads (a reading of the kernel, not compared on a GPU).
NUM_WARPS = 1


def fits(n: int) -> str | None:
    """Why the kernel cannot take an n × n system (None: it can)."""
    return None if 0 < n <= NP else f"{n} unknowns, not 1..{NP}"


def _kernel(A_ref, b_ref, x_ref, *, n: int):
    A, y = A_ref[...], b_ref[...]
    i = jax.lax.broadcasted_iota(jnp.int32, A.shape, 0)
    j = jax.lax.broadcasted_iota(jnp.int32, A.shape, 1)
    v = jax.lax.broadcasted_iota(jnp.int32, y.shape, 0)
    pick = lambda x, k: jnp.sum(jnp.where(v == k, x, 0.0))  # entry k of a vector (scalar)
    for k in range(n):  # factor and forward substitution
        col = jnp.sum(jnp.where(j == k, A, 0.0), axis=1)  # A[:, k]
        l = jnp.where(v >= k, col / jnp.sqrt(pick(col, k)), 0.0)  # L[:, k], L_kk = √A_kk
        A = jnp.where(j == k, l[:, None], A - l[:, None] * l[None, :])
        yk = pick(y, k) / pick(l, k)
        y = jnp.where(v == k, yk, y - jnp.where(v > k, l * yk, 0.0))
    for k in reversed(range(n)):  # back substitution; row k of A holds L_kj for j ≤ k
        row = jnp.sum(jnp.where(i == k, A, 0.0), axis=0)
        xk = pick(y, k) / pick(row, k)
        y = jnp.where(v == k, xk, y - jnp.where(v < k, row * xk, 0.0))
    x_ref[...] = y


def _kernel_solve(A: Array, b: Array, interpret: bool) -> Array:
    import functools

    from jax.experimental import pallas as pl
    n = b.shape[-1]
    params = {} if interpret else triton_params(NUM_WARPS)
    x = pl.pallas_call(functools.partial(_kernel, n=n), out_shape=jax.ShapeDtypeStruct((NP,), jnp.float32),
                       interpret=interpret, **params)(pad(A.astype(jnp.float32), NP, NP), pad(b.astype(jnp.float32), NP))
    return x[:n].astype(b.dtype)


def reference_solve(A: Array, b: Array) -> Array:
    """A⁻¹ b as MJX computes it (cho_factor, upper, then cho_solve): the XLA stage."""
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), b)


def spd_solve(A: Array, b: Array, interpret: bool = False) -> Array:
    """A⁻¹ b for one SPD A (n, n) and b (n,) (vmap for a batch: one program per element), by the
    fused kernel; its derivative is `reference_solve`'s. interpret: through Pallas's interpreter
    (any backend); False: compiled by Triton (a GPU only). Where the kernel runs is the caller's
    choice (physics: `options.cholesky_kernel`)."""
    if A.shape != (b.shape[-1],) * 2 or b.ndim != 1:
        raise ValueError(f"spd_solve: A {A.shape} and b {b.shape} are not one n × n system")
    if (why := fits(b.shape[0])) is not None:
        raise ValueError(f"fused SPD solve: {why}")
    return with_reference_derivative(lambda A, b: _kernel_solve(A, b, interpret=interpret), reference_solve, A, b)
