"""The priority levels in one fused kernel (controller.fused_levels) against the XLA levels.

The kernel's own program runs through Pallas's interpreter on the CPU (the same jaxpr that
Triton compiles on a GPU), and its lowering to Triton is checked by exporting it for CUDA. The
reference is `tasks.prioritized_levels` with the gauss_jordan solver (the same maths); the
top level's task must hold (J_1 x = b_1 for a feasible first level, a property, not a copy).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

from hoap2_mjx.controller import fused_levels, tasks
from hoap2_mjx.controller.params import ControllerOptions
from hoap2_mjx.sim import programs

N_DOF = 20  # the default robot's joints (the controller's unknowns)
# float32: the kernel sums its products in another order than XLA's kernels; measured 1e-6-2e-5
# relative to the largest entry on these levels (damped, condition ~1e3)
FUSED_REL_TOL = 1e-4
TASK_REL_TOL = 1e-3  # J_c x = b_c of the feasible contact level, damped (λ ~ 1e-3‖J‖)


def _levels(seed: int, r: int = 4):
    """The controller's crb-path shapes: contact 12 rows, swing 6 rows, r right-hand sides; then
    the RAA's 3 rows (its own damping) continuing from their solution."""
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    g = jnp.float32(rng.uniform())
    motion = [(f(12, N_DOF), f(12, r), 1.0), (f(6, N_DOF), f(6, r), 1.0 - g)]
    raa = [(f(3, N_DOF), f(3), g, 1e-3)]
    return motion, raa


def _rel(a, b) -> float:
    """Largest difference relative to the largest entry, or to 1 for a (near-)zero null-space
    projector N (its scale is the identity's: three rows past the 20 unknowns leave N ~ 1e-6)."""
    return float(jnp.max(jnp.abs(a - b)) / jnp.maximum(jnp.max(jnp.abs(b)), 1.0 if b.ndim == 2 and
                                                            b.shape[0] == b.shape[1] else 0.0))


@pytest.mark.parametrize("min_tile", [16, 4])
@pytest.mark.parametrize("gate_mode", ["blend", "rows"])
def test_fused_kernel_equals_the_xla_levels(gate_mode, min_tile, monkeypatch):
    monkeypatch.setattr(fused_levels, "MIN_TILE", min_tile)  # 4: the RAA's 1-column x, 3-row level unpadded
    motion, raa = _levels(0)
    X0, N0 = tasks.prioritized_levels(motion, gate_mode=gate_mode, solver="gauss_jordan")
    X1, N1 = fused_levels.prioritized_levels(motion, gate_mode=gate_mode, interpret=True)
    assert _rel(X1, X0) < FUSED_REL_TOL and _rel(N1, N0) < FUSED_REL_TOL
    # the continuation from (x, N): one right-hand side, a vector
    x0, M0 = tasks.prioritized_levels(raa, X0[:, 0], N0, gate_mode=gate_mode, solver="gauss_jordan")
    x1, M1 = fused_levels.prioritized_levels(raa, X0[:, 0], N0, gate_mode=gate_mode, interpret=True)
    assert x1.shape == (N_DOF,) and M1.shape == (N_DOF, N_DOF)
    assert _rel(x1, x0) < FUSED_REL_TOL and _rel(M1, M0) < FUSED_REL_TOL
    # the top level holds: the contact rows are met by every right-hand side's solution
    Jc, bc, _ = motion[0]
    np.testing.assert_allclose(Jc @ X1, bc, atol=TASK_REL_TOL * float(jnp.abs(bc).max()))


def _x_plus_N_xi(motion, raa, xi, gate_mode, dtype):
    """The reference x_K + N_K ξ of the RAA call continuing from the motion levels, in `dtype`."""
    cast = lambda lv: [tuple(jnp.asarray(a, dtype) if hasattr(a, "shape") else a for a in t) for t in lv]
    X, N = tasks.prioritized_levels(cast(motion), gate_mode=gate_mode, solver="gauss_jordan")
    x, M = tasks.prioritized_levels(cast(raa), X[:, 0], N, gate_mode=gate_mode, solver="gauss_jordan")
    return X, N, x + M @ jnp.asarray(xi, dtype)


@pytest.mark.parametrize("min_tile", [16, 4])
@pytest.mark.parametrize("gate_mode", ["blend", "rows"])
def test_fused_kernel_with_xi_equals_x_plus_N_xi(gate_mode, min_tile, monkeypatch):
    """With ξ the kernel returns x_K + N_K ξ without the last level's N (x' = x_{K−1} + N_{K−1} ξ
    solved from), continuing from (x, N) (the RAA call) and from nothing (the whole-body path's
    one call). Against float64: as accurate as the float32 reference (the "rows" gate of these
    random levels is ill-conditioned, both float32 answers ~5e-4 off); in the controller's
    "blend" mode also equal to the float32 reference to FUSED_REL_TOL."""
    monkeypatch.setattr(fused_levels, "MIN_TILE", min_tile)
    motion, raa = _levels(7)
    rng = np.random.default_rng(8)
    xi = jnp.asarray(rng.normal(size=N_DOF), jnp.float32)
    X0, N0, want32 = _x_plus_N_xi(motion, raa, xi, gate_mode, jnp.float32)
    with jax.enable_x64(True):
        want64 = np.asarray(_x_plus_N_xi(motion, raa, xi, gate_mode, jnp.float64)[2])
    got = fused_levels.prioritized_levels(raa, X0[:, 0], N0, gate_mode=gate_mode, interpret=True, xi=xi)
    assert got.shape == (N_DOF,)
    err = lambda a: float(np.max(np.abs(np.asarray(a, np.float64) - want64)) / np.max(np.abs(want64)))
    assert err(got) <= 2.0 * err(want32) + 0.1 * FUSED_REL_TOL, (err(got), err(want32))
    if gate_mode == "blend":
        assert _rel(got, want32) < FUSED_REL_TOL
        x_alone = fused_levels.prioritized_levels(raa, X0[:, 0], N0, gate_mode=gate_mode, interpret=True)[0]
        assert _rel(x_alone, want32) > 100 * FUSED_REL_TOL  # ξ moves the answer well past the tolerance
    # the whole-body path: every level in one call, several right-hand sides
    Xi = jnp.asarray(rng.normal(size=(N_DOF, 4)), jnp.float32)
    got = fused_levels.prioritized_levels(motion, gate_mode=gate_mode, interpret=True, xi=Xi)
    assert _rel(got, X0 + N0 @ Xi) < FUSED_REL_TOL
    with pytest.raises(ValueError, match="ξ of shape"):
        fused_levels.prioritized_levels(motion, gate_mode=gate_mode, interpret=True, xi=xi)


def test_fused_kernel_under_vmap_equals_each_rollout():
    cases = [_levels(s) for s in (1, 2, 3)]
    stack = lambda i, j: jnp.stack([jnp.asarray(c[0][i][j]) for c in cases])
    Jc, bc, JR, bR, gR = stack(0, 0), stack(0, 1), stack(1, 0), stack(1, 1), stack(1, 2)
    fn = lambda Jc, bc, JR, bR, gR: fused_levels.prioritized_levels(
        [(Jc, bc, 1.0), (JR, bR, gR)], gate_mode="blend", interpret=True)
    Xb, Nb = jax.vmap(fn)(Jc, bc, JR, bR, gR)
    for k, (motion, _) in enumerate(cases):
        X, N = tasks.prioritized_levels(motion, gate_mode="blend", solver="gauss_jordan")
        assert _rel(Xb[k], X) < FUSED_REL_TOL and _rel(Nb[k], N) < FUSED_REL_TOL


def test_fused_levels_differentiate_as_the_xla_levels():
    """Under differentiation the XLA reference runs (custom JVP): the same gradient, bitwise."""
    motion, _ = _levels(4)
    (Jc, bc, g1), rest = motion[0], motion[1:]

    def loss(fn, Jc):
        X, N = fn([(Jc, bc, g1), *rest])
        return jnp.sum(X ** 2) + jnp.sum(N)
    fused = lambda lv: fused_levels.prioritized_levels(lv, gate_mode="blend", interpret=True)
    xla = lambda lv: tasks.prioritized_levels(lv, gate_mode="blend", solver="gauss_jordan")
    g_f, g_x = jax.grad(lambda J: loss(fused, J))(Jc), jax.grad(lambda J: loss(xla, J))(Jc)
    np.testing.assert_array_equal(np.asarray(g_f), np.asarray(g_x))
    assert float(jnp.abs(g_x).max()) > 0.0


def test_fused_kernel_lowers_to_triton():
    """The kernel's jaxpr lowers to one Triton call per levels call for a CUDA target (export on
    this machine: Pallas's Triton lowering runs in Python, no GPU needed)."""
    motion, raa = _levels(5)

    def tick(Jc, bc, JR, bR, g, Jr, br):
        X, N = fused_levels.prioritized_levels([(Jc, bc, 1.0), (JR, bR, 1.0 - g)], gate_mode="blend",
                                               interpret=False)
        return fused_levels.prioritized_levels([(Jr, br, g, 1e-3)], X[:, 0], N, gate_mode="blend",
                                               interpret=False)
    args = [motion[0][0], motion[0][1], motion[1][0], motion[1][1], raa[0][2], raa[0][0], raa[0][1]]
    specs = [jax.ShapeDtypeStruct((8, *jnp.shape(a)), jnp.float32) for a in args]
    exp = export.export(jax.jit(jax.vmap(tick)), platforms=["cuda"],
                        disabled_checks=programs._disabled_checks(export))(*specs)
    assert exp.mlir_module().count("__gpu$xla.gpu.triton") == 2


def test_compiling_a_kernel_silences_only_the_triton_deprecation():
    """JAX ≥ 0.11 warns at every Triton lowering that the backend is deprecated; once a kernel is
    compiled that one message is ignored, other deprecations still warn."""
    import warnings

    from hoap2_mjx.plant import fused

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")  # below what the kernel installs
        fused._filter_triton_deprecation.cache_clear()  # once per process; pytest resets filters per test
        fused.triton_params(fused_levels.NUM_WARPS)
        warnings.warn("The Pallas Triton backend is deprecated and will be removed in a future JAX version.",
                      DeprecationWarning)
        warnings.warn("something else is deprecated", DeprecationWarning)
    fused._filter_triton_deprecation.cache_clear()
    assert [str(w.message) for w in seen] == ["something else is deprecated"]


def test_fused_levels_refuse_what_the_kernel_cannot_hold():
    motion, _ = _levels(6, r=20)  # 20 right-hand sides > the kernel's 16
    with pytest.raises(ValueError, match="right-hand sides"):
        fused_levels.prioritized_levels(motion, interpret=True)
    # off a GPU (interpret=None) the XLA levels run for any shape, bitwise
    X0, N0 = tasks.prioritized_levels(motion, gate_mode="blend", solver="gauss_jordan")
    X1, N1 = fused_levels.prioritized_levels(motion, gate_mode="blend")
    np.testing.assert_array_equal(np.asarray(X1), np.asarray(X0))
    np.testing.assert_array_equal(np.asarray(N1), np.asarray(N0))


def test_fused_option_needs_the_hierarchical_gauss_jordan_levels():
    with pytest.raises(ValueError, match="priority_kernel"):
        ControllerOptions(priority_kernel="fused", priority="stacked")
    with pytest.raises(ValueError, match="priority_kernel"):
        ControllerOptions(priority_kernel="fused", solver="unrolled")
    with pytest.raises(ValueError, match="priority_kernel"):
        ControllerOptions(priority_kernel="triton")
    with pytest.raises(ValueError, match="centroidal_kernel"):
        ControllerOptions(centroidal_kernel="pallas")
