#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Rerunning the GPU figures"): does the loop that
# runs the constraint solve's Newton iterations decide what CUDA graphs capture? The bench at
# 27,200 (survival outputs) with reverse mode's scan against mjx.step, with MJX's while loop in
# the closed loop (a forward run's, the bench's default), with the scan in both, and under XLA's
# command buffers with WHILE and CONDITIONAL added to the captured thunks. (Measured on an H100,
# docs/figures/perf_gpu/h100_l_*_bench.json: default = scan, while = while, then the rest.)
#
#   run(command="bash scripts/gpu_loops.sh", carry=[".whl"])
set -uo pipefail
B="bench --batch 27200 --steps 100 --repeats 2 --outputs survival"
ALL=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,CONDITIONAL,WHILE
LIMIT=${LIMIT:-480} bash scripts/perf_call.sh \
  "after|$B --solve-loop scan --out out/l_default" \
  "after|$B --solve-loop while --out out/l_while" \
  "after|$B --solve-loop scan --bare-loop scan --out out/l_bare_scan" \
  "after|XLA_FLAGS=--xla_gpu_enable_command_buffer=$ALL $B --solve-loop while --out out/l_while_cb_all" \
  "after|XLA_FLAGS=--xla_gpu_enable_command_buffer=$ALL $B --solve-loop scan --out out/l_cb_all"
