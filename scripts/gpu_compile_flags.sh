#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Rerunning the GPU figures"): what XLA's and
# JAX's compile-effort switches buy the closed loop's cold compile at batch 32,768 and what
# they cost its speed, each bench with its own compile (the flags are part of the cache key):
# the default, Triton GEMM fusions off (cuBLAS for every dot: no Triton autotuning), and JAX's
# execution-time optimisation effort at its lowest.
#
#   run(command="bash scripts/gpu_compile_flags.sh", carry=[".whl"])
set -uo pipefail
B="bench --batch 32768 --steps 100 --repeats 2 --outputs survival"
LIMIT=${LIMIT:-560} bash scripts/perf_call.sh \
  "after|$B --out out/c_default" \
  "after|XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $B --out out/c_no_triton_gemm" \
  "after|JAX_EXEC_TIME_OPTIMIZATION_EFFORT=-1.0 $B --out out/c_effort_min"
