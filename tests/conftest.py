"""Shared fixtures: one model, one index, one compiled function per concept (CI has 2 cores)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
# CI has 2 cores and the suite is compile-bound: XLA's backend at -O0 compiles the rollout
# ~3x faster (78 s -> 25 s measured) with unchanged run time at test batch sizes; results
# agree to float32 rounding. Tests that need other XLA flags extend this value.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

# the CLI's own persistent cache (engine.enable_compilation_cache) stays off unless the harness
# set JAX_COMPILATION_CACHE_DIR (then that one is used): tests never write to ~/.cache
os.environ.setdefault("HOAP2_MJX_CACHE", "off")

import jax  # noqa: E402
import pytest  # noqa: E402

_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

from hoap2_mjx.plant import dynamics, model  # noqa: E402


@pytest.fixture(scope="session")
def mj_model():
    return model.load()


@pytest.fixture(scope="session")
def idx(mj_model):
    return model.index(mj_model)


@pytest.fixture(scope="session")
def mx(mj_model):
    return model.put(mj_model)


@pytest.fixture(scope="session")
def tables(mj_model):
    return dynamics.body_tables(mj_model)
