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


# --- the closed-loop batch of test_rollout and test_rollout_outputs (tests/paper_batch.py) -----
@pytest.fixture(scope="session")
def paper_batch(mx, idx, tables):
    """spec -> the metrics (numpy) of tests/paper_batch.py's batch under that spec: one compile
    and one call per spec in the session."""
    import numpy as np

    from paper_batch import inputs

    from hoap2_mjx.sim import metrics as Mt
    from hoap2_mjx.sim import rollout as R

    params, scen = inputs()
    done: dict = {}

    def run(spec: R.RolloutSpec):
        if spec not in done:
            f = jax.jit(jax.vmap(lambda p, sc: R.rollout(mx, idx, tables, p, sc, Mt.FallCriteria(), spec)[0]))
            done[spec] = jax.tree.map(np.asarray, f(params, scen))
        return done[spec]

    return run


# --- two workers (pytest-xdist: `-n 2 --dist loadgroup` in pyproject's addopts) -----------------
# The suite is compile-bound and XLA compiles on one core, so CI's 2 cores run two test
# processes. A unit of work is one module (its module-scoped compiled fixtures are built once,
# in one worker) or one notebook execution (a kernel of its own), or several of them that share
# compiled functions (SHARED_UNITS). Units start longest first so that both workers finish
# together; the rest keep file order. Durations in the suite (2-core machine, empty compilation
# cache, 2026-12-17, before the units were shared): tune ~680 s, rollout ~330 s + its outputs
# ~240 s, notebook 03 ~350 s, sweep ~290 s + sharding ~130 s, controller ~150 s, welded ~100 s.
# `pytest -n 0` (or `-p no:xdist`) runs everything in this process, in file order.
LONGEST_FIRST = ("test_rollout", "test_tune", "test_diagnose", "test_sweep", "test_controller",
                 "test_controller_math", "test_dynamics", "nb:02_survival_maps", "nb:01_reproduce_paper",
                 "test_bodies")


# units that share compiled functions run as one (in one worker, one after the other; its
# notebooks last): test_rollout_outputs reads test_rollout's batch (tests/paper_batch.py), and
# notebook 03's tiny run is the tune_smoke gradient test_rollout compiles (through JAX's
# persistent compilation cache, when JAX_COMPILATION_CACHE_DIR is set, as .ci/run does);
# test_diagnose's reverse pass is test_rollout's tuning gradient (the same jitted function, in
# process); test_welded's closed loop is test_sweep's full-output chunk function
SHARED_UNITS = {"test_rollout_outputs": "test_rollout", "nb:03_tune_damper": "test_rollout",
                "test_diagnose": "test_rollout", "test_welded": "test_sweep"}


def _is_notebook(item) -> bool:
    return item.get_closest_marker("notebooks") is not None


def _unit(item) -> str:
    own = f"nb:{item.callspec.id}" if _is_notebook(item) else item.module.__name__.rpartition(".")[2]
    return SHARED_UNITS.get(own, own)  # a notebook execution: a kernel of its own


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the xdist_group marks
def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_unit(item)))
    rank = {u: i for i, u in enumerate(LONGEST_FIRST)}
    # stable: file order within a unit, its notebooks last
    items.sort(key=lambda item: (rank.get(_unit(item), len(rank)), _is_notebook(item)))
