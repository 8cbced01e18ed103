"""The fused kernels as on a GPU, their programs through Pallas's interpreter: for the tests of
the tick (test_controller) and of the rollout (test_rollout) that run the fused paths on a CPU."""

from __future__ import annotations

import pytest


def as_on_one_gpu(mp: pytest.MonkeyPatch) -> None:
    """Patch the kernels' device checks as in a process with one Hopper GPU: the options' "auto"
    chooses the fused kernels (plant.fused.chosen) and each kernel module compiles its own."""
    import jax

    from hoap2_mjx.controller import fused_levels
    from hoap2_mjx.plant import fused, fused_centroidal, fused_mixed
    mp.setattr(fused, "on_gpu", lambda: True)
    mp.setattr(fused, "compute_capability", lambda: 9.0)  # an H100's
    mp.setattr(jax, "local_device_count", lambda *a, **k: 1)
    for mod in (fused_levels, fused_centroidal, fused_mixed):
        mp.setattr(mod, "on_gpu", lambda: True)


def interpreted_kernels(mp: pytest.MonkeyPatch, one_gpu: bool = False) -> list:
    """Patch the fused kernels' modules as on a GPU, their programs run through Pallas's
    interpreter (on a GPU Triton compiles the same ones); with `one_gpu` the options' "auto"
    also sees a process with one GPU (plant.fused.chosen). Returns the list the names of the
    kernels traced are appended to."""
    from hoap2_mjx.controller import fused_levels
    from hoap2_mjx.plant import fused_centroidal, fused_cholesky, fused_mixed
    calls = []
    if one_gpu:
        as_on_one_gpu(mp)

    def interpreted(kernel):
        def run(*a, **k):
            calls.append(kernel.__name__)
            return kernel(*a, **{**k, "interpret": True})
        return run
    for mod, name in ((fused_levels, "_kernel_levels"), (fused_centroidal, "_kernel_centroidal"),
                      (fused_mixed, "_kernel_stage")):
        mp.setattr(mod, "on_gpu", lambda: True)
        mp.setattr(mod, name, interpreted(getattr(mod, name)))
    # the physics step's SPD solves (chosen by the rollout, plant.physics)
    mp.setattr(fused_cholesky, "_kernel_solve", interpreted(fused_cholesky._kernel_solve))
    return calls
