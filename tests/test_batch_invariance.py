"""A rollout's result does not depend on the batch it is computed in (CPU): XLA's YNNPACK
fusions are off (hoap2_mjx.xla_flags), and a sweep cell agrees with `simulate` of its config."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import math as mjx_math

from hoap2_mjx import xla_flags


def test_the_package_turns_off_the_batch_size_dependent_fusions():
    assert xla_flags.BATCH_INVARIANT_CPU in os.environ["XLA_FLAGS"]
    assert xla_flags.apply() is False  # already there: never added twice


def test_a_vmapped_body_rotation_is_bitwise_the_same_in_any_batch():
    """`mjx math.rotate` (the body COM frames of mjx.kinematics) over 27 bodies: with YNNPACK's
    fusion it rounded differently from batch 64 on (1.8e-7 at 64, measured); without, one row
    is bitwise the same at every batch size."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(27, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    v = rng.normal(size=(27, 3)).astype(np.float32)
    f = jax.jit(jax.vmap(jax.vmap(mjx_math.rotate)))
    row = {b: np.asarray(f(jnp.broadcast_to(v, (b, 27, 3)), jnp.broadcast_to(q, (b, 27, 4))))[0]
           for b in (16, 32, 64, 128)}
    for b in (32, 64, 128):
        np.testing.assert_array_equal(row[b], row[16], err_msg=f"batch {b}")
