"""The centroidal stage in one fused kernel (plant.fused_centroidal) against `dynamics.centroidal`.

MuJoCo C's ground truth for the kernel (l_C, A_ang, I_C, the bias rates by finite differences) is
checked in tests/test_dynamics.py, which runs its centroidal tests on both; here: every field
equal to the XLA stage on both joint structures, the gradient (the XLA stage's, bitwise), and the
lowering to Triton for a CUDA target (no GPU needed).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export
from mujoco import mjx

from hoap2_mjx.plant import dynamics, fused_centroidal, model
from hoap2_mjx.sim import programs

# float32 sums over 28 bodies in another order than XLA's: measured ≤ 2.3e-7 of each field's scale
FUSED_REL_TOL = 2e-6


def _state(mx, idx, seed=0):
    rng = np.random.default_rng(seed)
    qpos = idx.stand_qpos.copy()
    qpos[7:] += rng.normal(0, 0.1, qpos.shape[0] - 7)
    qvel = rng.normal(0, 0.5, mx.nv)
    forward = jax.jit(lambda q, v: mjx.forward(mx, mjx.make_data(mx).replace(qpos=q, qvel=v)))
    return forward(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))


@pytest.fixture(scope="module", params=model.JOINT_STRUCTURES)
def structure(request):
    mj = model.load(request.param)
    mx, idx = model.put(mj), model.index(mj)
    return mx, idx, dynamics.body_tables(mj)


def test_fused_centroidal_equals_the_xla_stage_field_by_field(structure):
    mx, idx, tables = structure
    states = [_state(mx, idx, s) for s in (0, 1)]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *states)
    got = jax.jit(jax.vmap(lambda d: fused_centroidal.centroidal(mx, d, idx, tables, interpret=True)))(batched)
    xla = jax.jit(lambda d: dynamics.centroidal(mx, d, idx, tables))
    for k, d in enumerate(states):
        ref = xla(d)
        for name in ref.__dataclass_fields__:
            a, b = np.asarray(getattr(got, name))[k], np.asarray(getattr(ref, name))
            assert a.shape == b.shape, name
            assert np.abs(a - b).max() <= FUSED_REL_TOL * max(np.abs(b).max(), 1e-6), name


def test_fused_centroidal_differentiates_as_the_xla_stage(mx, idx, tables):
    d = _state(mx, idx, 2)
    loss = lambda f, qvel: jnp.sum(f(d.replace(qvel=qvel)).l_C ** 2) + jnp.sum(f(d.replace(qvel=qvel)).c_m)
    fused = lambda dd: fused_centroidal.centroidal(mx, dd, idx, tables, interpret=True)
    xla = lambda dd: dynamics.centroidal(mx, dd, idx, tables)
    g_f, g_x = jax.grad(lambda v: loss(fused, v))(d.qvel), jax.grad(lambda v: loss(xla, v))(d.qvel)
    np.testing.assert_array_equal(np.asarray(g_f), np.asarray(g_x))
    assert float(jnp.abs(g_x).max()) > 0.0


def test_fused_centroidal_lowers_to_triton(mx, idx, tables):
    d = _state(mx, idx, 3)
    spec = jax.tree.map(lambda x: jax.ShapeDtypeStruct((4, *jnp.shape(x)), jnp.asarray(x).dtype), d)
    f = jax.vmap(lambda d: fused_centroidal.centroidal(mx, d, idx, tables, interpret=False).A_ang)
    exp = export.export(jax.jit(f), platforms=["cuda"],
                        disabled_checks=programs._disabled_checks(export))(spec)
    assert exp.mlir_module().count("__gpu$xla.gpu.triton") == 1
