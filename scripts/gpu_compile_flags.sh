#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Compile-effort switches"): what JAX's and XLA's
# compile-effort switches buy the closed loop's cold compile at batch 32,768 and what they cost
# its speed. Every bench runs with the caches off (HOAP2_MJX_CACHE=off: no compilation cache,
# no program cache), so each compile is cold: JAX's execution-time optimisation effort is not
# part of a cache key that would tell it apart from the default's. The default, JAX's lowest
# effort, XLA's autotuning off.
#
#   run(command="bash scripts/gpu_compile_flags.sh", carry=[".whl"])
set -uo pipefail
B="bench --batch 32768 --steps 100 --repeats 2 --outputs survival"
LIMIT=${LIMIT:-560} bash scripts/perf_call.sh \
  "after|HOAP2_MJX_CACHE=off $B --out out/e_default" \
  "after|HOAP2_MJX_CACHE=off JAX_EXEC_TIME_OPTIMIZATION_EFFORT=-1.0 $B --out out/e_effort_min" \
  "after|HOAP2_MJX_CACHE=off XLA_FLAGS=--xla_gpu_autotune_level=0 $B --out out/e_autotune0"
