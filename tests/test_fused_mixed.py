"""The sole frames and mixed-coordinate EoM in one fused kernel (plant.fused_mixed) against
`mixed.feet` + `mixed.mixed`, field by field on both joint structures; the gradient (the XLA
stage's, bitwise); the lowering to Triton for a CUDA target (no GPU needed). MuJoCo C's ground
truth for a tick computed with it: tests/test_controller.py (the fused fixture)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export
from mujoco import mjx

from hoap2_mjx.plant import dynamics, fused_mixed, mixed, model
from hoap2_mjx.sim import programs

# float32 products in another order than XLA's: measured ≤ 7.3e-7 of each field's scale (c_θC)
FUSED_REL_TOL = 5e-6


def _state(mx, idx, tables, seed=0):
    rng = np.random.default_rng(seed)
    qpos = idx.stand_qpos.copy()
    qpos[7:] += rng.normal(0, 0.1, qpos.shape[0] - 7)
    qvel = rng.normal(0, 0.5, mx.nv)

    @jax.jit
    def f(q, v):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=q, qvel=v))
        return d, dynamics.centroidal(mx, d, idx, tables)
    return f(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))


@pytest.fixture(scope="module", params=model.JOINT_STRUCTURES)
def structure(request):
    mj = model.load(request.param)
    return model.put(mj), model.index(mj), dynamics.body_tables(mj)


def test_fused_mixed_equals_the_xla_stage_field_by_field(structure):
    mx, idx, tables = structure
    d, c = _state(mx, idx, tables)
    ft, mm = jax.jit(lambda d, c: fused_mixed.feet_and_mixed(mx, d, idx, tables, c, interpret=True))(d, c)

    @jax.jit
    def xla(d, c):
        f = mixed.feet(mx, d, idx, tables)
        return f, mixed.mixed(mx, d, idx, c, f)
    ft0, mm0 = xla(d, c)
    for got, ref in ((ft, ft0), (mm, mm0)):
        for name in ref.__dataclass_fields__:
            a, b = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
            assert a.shape == b.shape, name
            assert np.abs(a - b).max() <= FUSED_REL_TOL * max(np.abs(b).max(), 1e-6), name


def test_fused_mixed_differentiates_as_the_xla_stage(mx, idx, tables):
    d, c = _state(mx, idx, tables, 1)

    def loss(fused, qvel):
        dd = d.replace(qvel=qvel)
        if fused:
            ft, mm = fused_mixed.feet_and_mixed(mx, dd, idx, tables, c, interpret=True)
        else:
            ft = mixed.feet(mx, dd, idx, tables)
            mm = mixed.mixed(mx, dd, idx, c, ft)
        return jnp.sum(mm.h ** 2) + jnp.sum(mm.c_thetaC) + jnp.sum(ft.twist ** 2)
    g_f, g_x = jax.grad(lambda v: loss(True, v))(d.qvel), jax.grad(lambda v: loss(False, v))(d.qvel)
    np.testing.assert_array_equal(np.asarray(g_f), np.asarray(g_x))
    assert float(jnp.abs(g_x).max()) > 0.0


def test_fused_mixed_lowers_to_triton(mx, idx, tables):
    d, c = _state(mx, idx, tables, 2)
    spec = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct((4, *jnp.shape(x)), jnp.asarray(x).dtype), t)
    f = jax.vmap(lambda d, c: fused_mixed.feet_and_mixed(mx, d, idx, tables, c, interpret=False)[1].M_M)
    exp = export.export(jax.jit(f), platforms=["cuda"], disabled_checks=programs._disabled_checks(export))(
        spec(d), spec(c))
    assert exp.mlir_module().count("__gpu$xla.gpu.triton") == 1
