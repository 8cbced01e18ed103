#!/usr/bin/env bash
# One device call (docs/performance.md, "Rerunning the GPU figures"): gpu_map_bodies cold, then
# warm from the persistent cache (second process), the bench at its chunk size and at the
# device-default chunk of 27,200, and the closed loop under three XLA flags at 27,200 (autotune
# off: the compile; command buffers off: launch overhead; Triton for every GEMM).
#
#   run(command="bash scripts/gpu_flags.sh", carry=[".whl"])
set -uo pipefail
B="bench --batch 27200 --steps 100 --repeats 2 --outputs survival"
LIMIT=${LIMIT:-540} bash scripts/perf_call.sh \
  "after|sweep gpu_map_bodies --out out/map_cold --no-plot" \
  "after|sweep gpu_map_bodies --out out/map_warm --no-plot" \
  "after|bench --batch 5120 --batch 27200 --steps 100 --repeats 2 --outputs survival --out out/b_default" \
  "after|XLA_FLAGS=--xla_gpu_autotune_level=0 $B --out out/b_autotune0" \
  "after|XLA_FLAGS=--xla_gpu_enable_command_buffer= $B --out out/b_nocb" \
  "after|XLA_FLAGS=--xla_gpu_triton_gemm_any=true $B --out out/b_triton_any"
