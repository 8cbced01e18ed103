"""The profiler-trace attribution (jobs/gpu_trace): kernels are charged to the innermost named
scope of their HLO op, on a function whose cost split is known by construction."""

import jax
import jax.numpy as jnp

from hoap2_mjx.jobs import gpu_trace

HEAVY_SHARE = 0.7  # of the traced device time; the heavy scope is ~10⁴× the light one in flops
# The heavy scope's time over the light one's. The flops say ~10⁴; one traced run on a 2-core
# runner shared with another test worker charged the light scope 10 % once (heavy 88 %, 9×),
# the scheduler's noise on a ~0.1 ms kernel, so the bound is the order of magnitude that noise
# cannot reach, not the flop ratio.
HEAVY_OVER_LIGHT = 4.0


def test_stage_of_takes_the_innermost_known_scope_and_marks_the_backward_pass():
    assert gpu_trace.stage_of("jit(f)/while/body/fwd_position/vmap(wbc_centroidal)/dot") == "wbc_centroidal"
    assert gpu_trace.stage_of("jit(f)/transpose(jvp(wbc_priority_solve))/mul") == "bwd:wbc_priority_solve"
    assert gpu_trace.stage_of("jit(f)/while/body/reduce_sum") == "other"
    assert gpu_trace.stage_of("jit(f)/while/body/rollout_detector/add") == "rollout_detector"
    assert gpu_trace.stage_of("jit(f)/mywbc_solve/add") == "other"  # whole words only


def test_trace_attributes_device_time_to_named_scopes():
    """A heavy scope (32 chained 256×256 matmuls over a batch of 4, ~4 GFLOP) and a light one (an add and a sum):
    the heavy one must get most of the traced time (measured on the CPU: > 0.9)."""
    def f(x):
        with jax.named_scope("wbc_heavy"):
            y = x
            for _ in range(32):
                y = jnp.tanh(y @ x)
        with jax.named_scope("wbc_light"):
            return (y + 1.0).sum()

    fn = jax.jit(jax.vmap(f))
    res = gpu_trace.trace_compiled(fn, (jnp.ones((4, 256, 256)) * 0.01,), steps=1, label="test", log=lambda *_: None)
    shares = {r["stage"]: r["share"] for r in res["rows"]}
    assert res["matched_events"] == res["kernels"] > 0
    assert shares.get("wbc_heavy", 0.0) > HEAVY_SHARE, shares
    assert shares.get("wbc_heavy", 0.0) > HEAVY_OVER_LIGHT * shares.get("wbc_light", 0.0), shares
    # each stage's costliest instructions come with their optimised HLO, the ops they fuse
    heavy_ops = [o["op"] for r in res["rows"] if r["stage"] == "wbc_heavy" for o in r["top_ops"]]
    assert heavy_ops and all("wbc_heavy" in res["hlo_top"][op] for op in heavy_ops), res["hlo_top"]
    assert gpu_trace.instruction_text("ENTRY %main () -> f32[] {\n  ROOT %c = f32[] constant(1)\n}", "no_such") == ""
