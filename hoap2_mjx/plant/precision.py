"""Matmul precision of the controller's solves and the centroidal subtree sums (DESIGN §6.9).

On GPUs JAX's default float32 matmul may use TF32 (10-bit mantissa), too coarse for the
damped task solves, so we ask for HIGHEST there. On the CPU float32 matmuls are exact at any
setting, but an explicit HIGHEST sends XLA's CPU backend down a slow dot path (measured: the
control tick took 33 ms instead of 1.3 ms per batch of 8), so it is left at the default.
Decided at trace time from the default backend.
"""

from __future__ import annotations

import jax


def solve_precision():
    return None if jax.default_backend() == "cpu" else jax.lax.Precision.HIGHEST


def mm(a, b):
    """a @ b at the controller's precision."""
    return jax.numpy.matmul(a, b, precision=solve_precision())
