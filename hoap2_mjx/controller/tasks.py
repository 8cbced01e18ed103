"""Prioritised task-space solve with damped least squares (seed eq. 21; REFERENCE §5.1–5.2).

Levels k = 1 … K in priority order, each J_k x = b_k (J_k: (m_k, n)). Recursion (REFERENCE
§5.1 with the RAA sign bug fixed: every level subtracts what the higher ones already do):

  x_0 = 0,  N_0 = I,
  A_k = J_k N_{k−1},
  x_k = x_{k−1} + N_{k−1} A_k⁺ (b_k − J_k x_{k−1}),
  N_k = N_{k−1} − N_{k−1} A_k⁺ A_k,
  x   = x_K + N_K ξ.

The extra left factor N_{k−1} is a no-op in exact arithmetic (A_k⁺ = N_{k−1}J_kᵀ(…) and
N² = N), but in float32 it is what keeps strict priority: when a lower level conflicts
with a higher one, A_k has singular values at the rounding level (~1e-6) in the conflicting
directions, (AAᵀ + λ²)⁻¹r is then O(r/λ²) there, and Aᵀ of it is rounding noise of that size
with a component in the range of the higher J's. Measured on random 25-DoF stacks with two
conflicting levels: the higher task's relative residual was 0.7–2.8 with plain DLS,
1e-2 with the refinement below, ~1e-6 with refinement and re-projection.

A⁺ is the damped right inverse Aᵀ(AAᵀ + λ²I)⁻¹ (plus one iterated-Tikhonov refinement,
below), computed by a Cholesky solve (no SVD, no plain (AAᵀ)⁻¹), so x is finite with finite
``jax.grad`` for rank-deficient or zero J.

Gates g_k ∈ [0, 1] switch a level on/off (DESIGN §6.2: "damper off" removes the RAA rows
and enlarges the projector of the joint damper):
* ``gate_mode="rows"`` (default): J_k, b_k are scaled by g_k. g = 0 gives A_k = 0, so x and
  N pass through *exactly* as if the level were dropped. For 0 < g ≪ 1 the level is still
  almost fully on once g·σ(A_k) ≫ λ_k: the effective switch is a step near g ≈ λ_k/σ
  (measured: half effect at g ≈ 2e-3 for a 3-row level of a random 25-DoF stack). Fed by a
  logistic gate σ((t − t_b)/τ) this moves the boundary by ≈ τ·logit(2e-3) ≈ −6τ (earlier
  on a rising edge, later on a falling one): a τ = 5 ms window gets ≈ 60 ms wider.
* ``gate_mode="blend"``: the level's increments of x and N are multiplied by g_k, a
  blend of "level on" and "level off", linear in g (affine for the last level), so a
  smooth gate keeps its nominal timing. Identical to "rows" at g ∈ {0, 1}; prefer it when
  τ > 0 (tuning).

Damping (float32): λ_k² = lam_rel²·‖J_k‖_F² + lam_abs², taken from the *ungated* J_k (a
purely relative λ of the gated rows would cancel the gate). lam_rel = 1e-3 (λ² = 1e-6 of
the Frobenius energy ≥ 1e-6‖JJᵀ‖₂, ~10× the float32 rounding of JJᵀ) so the Cholesky
factorisation of an exactly singular JJᵀ stays positive definite: it failed (NaN) for ~20 % of random 12×25 duplicate-row stacks
at lam_rel = 1e-4, never at ≥ 3e-4. Plain DLS at this λ leaves a relative residual of
~1e-4–3e-3 on feasible levels (λ²/σ² and leakage of lower levels and ξ through the inexact
projectors), so each level does ``refine`` = 1 iterated-Tikhonov step with the same factor:
the bias becomes (λ²/σ²)², residuals ≈ 1e-6 (float32 rounding), singular directions stay
damped. lam_abs = 1e-4 (λ² = 1e-8) only keeps an all-zero J factorisable; it is negligible
for ‖J‖_F ≥ 0.1 and bounds ∂x/∂J at J = 0 by ~|b|/λ². Near singularities (straight knees)
λ also bounds the solution: |x_k − x_{k−1}| ≤ 0.79 |b_k − J_k x_{k−1}|/λ_k.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve

from hoap2_mjx.plant.precision import mm

ArrayLike = jax.typing.ArrayLike
Array = jax.Array


LAM_REL: float = 1e-3
LAM_ABS: float = 1e-4
REFINE: int = 1

Task = tuple  # (J (m, n), b (m,), gate ()) or (J, b, gate, lam_rel)


def _mm(a: Array, b: Array) -> Array:
    return mm(a, b)  # HIGHEST on GPU (no TF32), default on CPU: see precision.py


def task_damping_sq(J: ArrayLike, lam_rel: float = LAM_REL, lam_abs: float = LAM_ABS) -> Array:
    """λ² = lam_rel²·‖J‖_F² + lam_abs²  (scale-relative damping, see the module docstring)."""
    J = jnp.asarray(J)
    return lam_rel**2 * jnp.sum(J * J) + lam_abs**2


# Small SPD solves: "unrolled" is a column-by-column Cholesky and two substitutions written as
# m static steps of vector ops (m ≤ 26 here), which XLA fuses on the GPU; "xla" calls
# jax.scipy.linalg.cho_factor / cho_solve (a cuSolver/LAPACK call per batch). Same maths.
# Chosen by the static option `ControllerOptions.solver` (recorded with every result).
# "gauss_jordan" inverts G in place by m static Gauss-Jordan steps without pivoting (the pivots
# of an SPD matrix are its Schur complements, all > 0), each one elementwise rank-1 update that
# XLA fuses into one kernel, and then solves by products with G⁻¹: m sequential steps per level
# instead of the Cholesky's m (factor) + 2m per substitution pair.
SOLVERS = ("unrolled", "xla", "gauss_jordan")
DEFAULT_SOLVER = "gauss_jordan"  # = ControllerOptions.solver's default (fastest on the GPU: docs/performance.md)


class SolverUnavailable(ValueError):
    """The chosen solver cannot run on this backend (`check_solver_backend`)."""


def check_solver_backend(solver: str, backend: str | None = None) -> None:
    """Refuse solver "xla" on a CPU backend (trace time; `wbc.control` calls it).

    jaxlib's LAPACK kernels split a large batch over XLA's CPU thread pool and block that pool's
    thread until the parts are done (jaxlib 0.10.2). Two such calls that XLA runs at once (a
    tick's independent level solves) each hold a pool thread waiting on work queued behind the
    other: on 2 cores the process hangs, silently, from about 128 batched 26 × 26 factorisations
    (the bench at batch 64 hung here; a single chain of calls, MJX's solve, never does;
    `scripts/lapack_deadlock.py` says whether an installed jaxlib still hangs). The other two
    solvers are XLA ops and run anywhere."""
    backend = backend or jax.default_backend()
    if solver == "xla" and backend == "cpu":
        raise SolverUnavailable(
            'options.solver = "xla" does not run on a CPU: two batched LAPACK calls at once '
            "deadlock XLA's CPU thread pool (the run would hang); use \"gauss_jordan\" (the "
            'default) or "unrolled" on a CPU, "xla" on a GPU')


def gauss_jordan_inverse(G: Array) -> Array:
    """G⁻¹ of SPD G (m, m) by in-place Gauss-Jordan: for k = 1 … m, with p = G_kk,
    r = G_k,: / p (r_k = 1/p) and c = G_:,k (c_k = 0): G ← G|col k = 0, row k = r − c rᵀ."""
    m = G.shape[0]
    rows = jnp.arange(m)
    for k in range(m):
        p = jnp.maximum(G[k, k], jnp.finfo(G.dtype).tiny)
        r = jnp.where(rows == k, 1.0 / p, G[k, :] / p)
        c = jnp.where(rows == k, 0.0, G[:, k])
        base = jnp.where(rows[:, None] == k, r[None, :], jnp.where(rows[None, :] == k, 0.0, G))
        G = base - c[:, None] * r[None, :]
    return G


def chol_factor(G: Array, solver: str = DEFAULT_SOLVER):
    """Cholesky factor of SPD G (m, m): lower L (unrolled) or cho_factor's (c, lower) ("xla");
    for "gauss_jordan" the inverse G⁻¹ itself."""
    if solver == "xla":
        return cho_factor(G, lower=True)
    if solver == "gauss_jordan":
        return gauss_jordan_inverse(G)
    m = G.shape[0]
    L = jnp.zeros_like(G)
    rows = jnp.arange(m)
    for j in range(m):
        col = G[:, j] - mm(L[:, :j], L[j, :j]) if j else G[:, j]
        d = jnp.sqrt(jnp.maximum(col[j], jnp.finfo(G.dtype).tiny))
        L = L.at[:, j].set(jnp.where(rows >= j, col / d, 0.0))
    return L


def chol_subst(F, R: Array, solver: str = DEFAULT_SOLVER) -> Array:
    """Solve G y = R from G's factor F = chol_factor(G, solver); R (m,) or (m, k)."""
    if solver == "xla":
        return cho_solve(F, R)
    if solver == "gauss_jordan":
        return mm(F, R)
    L, m = F, F.shape[0]
    vec = R.ndim == 1
    Y = R[:, None] if vec else R
    Z = jnp.zeros_like(Y)
    for i in range(m):  # L z = r
        Z = Z.at[i].set((Y[i] - (mm(L[i, :i], Z[:i]) if i else 0.0)) / L[i, i])
    X = jnp.zeros_like(Y)
    for i in reversed(range(m)):  # Lᵀ x = z
        X = X.at[i].set((Z[i] - (mm(L[i + 1:, i], X[i + 1:]) if i < m - 1 else 0.0)) / L[i, i])
    return X[:, 0] if vec else X


def chol_solve(G: Array, R: Array, solver: str = DEFAULT_SOLVER) -> Array:
    """Solve G y = R for SPD G (m, m), R (m,) or (m, k)."""
    return chol_subst(chol_factor(G, solver), R, solver)


def _refined_solve(A: Array, lam_sq: Array, R: Array, refine: int, solver: str = DEFAULT_SOLVER) -> Array:
    """Iterated Tikhonov: y_0 = K R, y_{i+1} = K (R + λ² y_i), K = (AAᵀ + λ²I)⁻¹ (Cholesky).

    Aᵀy_i is the damped solution with filter factors 1 − (λ²/(σ² + λ²))^(i+1) instead of
    σ²/(σ² + λ²): the bias of a feasible task drops from λ²/σ² to (λ²/σ²)^(i+1), while
    σ → 0 directions stay damped (filter → 0; gain max_σ f/σ = 0.5/λ plain, 0.79/λ for one
    refinement) and gradients stay finite.
    """
    G = _mm(A, A.T) + lam_sq * jnp.eye(A.shape[0], dtype=A.dtype)
    F = chol_factor(G, solver)  # one factorisation serves the solve and every refinement
    y = chol_subst(F, R, solver)
    for _ in range(refine):
        y = chol_subst(F, R + lam_sq * y, solver)
    return y


def damped_pinv(J: ArrayLike, lam: ArrayLike, solver: str = DEFAULT_SOLVER) -> Array:
    """Damped right pseudo-inverse  J⁺_λ = Jᵀ(JJᵀ + λ²I)⁻¹  (n, m), by Cholesky.

    λ is absolute (units of J). In float32 use λ ≳ 3e-4‖J‖_F (e.g. √``task_damping_sq(J)``):
    a smaller λ lets the Cholesky factorisation of a singular JJᵀ fail (NaN).
    """
    J = jnp.asarray(J)
    return _refined_solve(J, jnp.asarray(lam) ** 2, J, 0, solver).T


def prioritized_levels(
    tasks: Sequence[Task],
    x: ArrayLike | None = None,
    N: ArrayLike | None = None,
    lam_rel: float = LAM_REL,
    lam_abs: float = LAM_ABS,
    gate_mode: str = "rows",
    refine: int = REFINE,
    solver: str = DEFAULT_SOLVER,
) -> tuple[Array, Array]:
    """The recursion of the module docstring over ``tasks``, from (x, N) -> (x_K, N_K).

    Starts from x_0 = 0, N_0 = I unless (x, N) continue an earlier stack: a lower block of
    levels can be added to a solved higher block without redoing it.

    Several right-hand sides: b_k may be (m_k, r) and x (n, r). For fixed J's every step is
    linear in (b, x) (A_k, N_k and the factorisations do not depend on b), so the r columns
    share every factorisation and column j is the solution for the b's j-th columns. (The
    crb re-solve uses this for the solution and its derivative in one pass, controller.wbc.)
    Args as ``prioritized_solve``.
    """
    if gate_mode not in ("rows", "blend"):
        raise ValueError(f"gate_mode must be 'rows' or 'blend', got {gate_mode!r}")
    n = jnp.asarray(tasks[0][0]).shape[1]
    dtype = jnp.result_type(*[jnp.asarray(t[0]) for t in tasks])
    # x is None while x_{k−1} = 0 and N is None while N_{k−1} = I (a fresh stack's first
    # level): J x, J N and N (Aᵀy) are then skipped, not formed with a zero vector or an
    # identity matrix (the same values, exactly)
    x = None if x is None else jnp.asarray(x)
    N = None if N is None else jnp.asarray(N)
    for task in tasks:
        J, b, g = task[:3]
        J = jnp.asarray(J)
        b = jnp.asarray(b)
        # optional 4th element: this level's own lam_rel (a task of weak authority, e.g.
        # the RAA through light arms, is damped more so that it never asks for huge motions)
        lam_sq = task_damping_sq(J, task[3] if len(task) > 3 else lam_rel, lam_abs)
        r = b if x is None else b - _mm(J, x)
        A = J if N is None else _mm(J, N)
        if gate_mode == "rows":
            A = g * A
            r = g * r
            w = 1.0
        else:
            w = g
        R = r[:, None] if r.ndim == 1 else r
        k = R.shape[1]
        # A⁺r and A⁺A share one factorisation of AAᵀ + λ²I (one solve for [r, A]).
        y = _refined_solve(A, lam_sq, jnp.concatenate([R, A], axis=1), refine, solver)
        # Left re-projection by N_{k−1} (a no-op in exact arithmetic, see module docstring).
        dx = _project(N, _mm(A.T, y[:, :k]))
        dx = w * (dx[:, 0] if r.ndim == 1 else dx)
        x = dx if x is None else x + dx
        N = (jnp.eye(n, dtype=dtype) if N is None else N) - w * _project(N, _mm(A.T, y[:, k:]))
    return x, N


def _project(N: Array | None, X: Array) -> Array:
    """N X, with N = None standing for the identity (X itself, no product)."""
    return X if N is None else _mm(N, X)


def prioritized_solve(
    tasks: Sequence[Task],
    xi: ArrayLike | None = None,
    lam_rel: float = LAM_REL,
    lam_abs: float = LAM_ABS,
    gate_mode: str = "rows",
    refine: int = REFINE,
    solver: str = DEFAULT_SOLVER,
) -> Array:
    """Strict-priority solution x (n,) of the stack ``tasks`` (eq. 21, recursion above).

    Args:
      tasks: sequence of (J_k (m_k, n), b_k (m_k,), g_k ()) in priority order (static length).
      xi: (n,) null-space input (e.g. −D_θ θ̇, eq. 30); None = 0.
      lam_rel, lam_abs: damping, λ_k² = lam_rel²‖J_k‖_F² + lam_abs².
      gate_mode: "rows" or "blend" (static; see the module docstring).
      refine: iterated-Tikhonov refinements per level (static; see ``_refined_solve``).
      solver: one of SOLVERS (static).
    Returns:
      x = x_K + N_K ξ, (n,) (or (n, r) for r right-hand sides, see ``prioritized_levels``).
    """
    x, N = prioritized_levels(tasks, None, None, lam_rel, lam_abs, gate_mode, refine, solver)
    if xi is not None:
        x = x + _mm(N, jnp.asarray(xi))
    return x


def stacked_solve(
    tasks: Sequence[Task],
    xi: ArrayLike | None = None,
    lam_rel: float = LAM_REL,
    lam_abs: float = LAM_ABS,
    refine: int = REFINE,
    solver: str = DEFAULT_SOLVER,
) -> Array:
    """Stacked damped min-norm solution  x = S⁺b + (I − S⁺S)ξ,  S = [g_k J_k], b = [g_k b_k]
    (REFERENCE §5.2, what the lab's walking configs run), same damping and refinement. Equals ``prioritized_solve`` up to
    the damping when every level is feasible and S has full row rank; no strict priority
    otherwise. λ² = lam_rel²‖S_ungated‖_F² + lam_abs².
    """
    tasks = [t[:3] for t in tasks]
    S0 = jnp.concatenate([jnp.asarray(J) for J, _, _ in tasks], axis=0)
    gs = jnp.concatenate(
        [jnp.broadcast_to(jnp.asarray(g, S0.dtype), (jnp.asarray(J).shape[0],)) for J, _, g in tasks])
    S = S0 * gs[:, None]
    b = jnp.concatenate([jnp.asarray(bk) for _, bk, _ in tasks])
    b = b * (gs if b.ndim == 1 else gs[:, None])  # b_k (m_k,) or (m_k, r): r right-hand sides
    lam_sq = task_damping_sq(S0, lam_rel, lam_abs)
    if xi is None:
        return _mm(S.T, _refined_solve(S, lam_sq, b, refine, solver))
    xi = jnp.asarray(xi)
    if b.ndim == 1:
        y = _refined_solve(S, lam_sq, jnp.stack([b, _mm(S, xi)], axis=1), refine, solver)
        return _mm(S.T, y[:, 0]) + xi - _mm(S.T, y[:, 1])
    k = b.shape[1]
    y = _refined_solve(S, lam_sq, jnp.concatenate([b, _mm(S, xi)], axis=1), refine, solver)
    return _mm(S.T, y[:, :k]) + xi - _mm(S.T, y[:, k:])
