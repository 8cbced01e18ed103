#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Rerunning the GPU figures"): is the closed loop
# bound by its kernels and the bare step by its launches? `trace --bare` traces both at batch
# 8,192 (command buffers off for both, every kernel attributed), the bare step per MJX stage
# beside the closed loop's physics stages; the JSON keeps the optimised HLO of every stage's
# costliest kernels (`hlo_top`: what each fuses). Then the bench at 32,768 for the ratio of
# the same call.
#
#   run(command="bash scripts/gpu_trace_bare.sh", carry=[".whl"])
set -uo pipefail
LIMIT=${LIMIT:-480} bash scripts/perf_call.sh \
  "after|trace --batch 8192 --steps 20 --bare --out out/t_bare" \
  "after|bench --batch 32768 --steps 100 --repeats 2 --outputs survival --out out/t_b32768"
