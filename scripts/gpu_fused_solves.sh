#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The physics step's SPD solves fused"): the fused
# SPD solve against cuSOLVER / cuBLAS alone (scripts/fused_solves_check.py), then the closed loop
# at 32,768 (survival outputs) with the default kernels (on one GPU all four fused) and with the
# physics solves back on XLA (the default before), each beside the bare mjx.step; the default
# again beside the bare step on the closed loop's own physics (its fused solves: what the
# controller costs on top); the fused tick's trace at 8,192 (command buffers off); last, every
# stage on XLA.
#
#   run(command="bash scripts/gpu_fused_solves.sh", carry=[".whl"])
set -uo pipefail
source scripts/device_steps.sh
B="python3 -m hoap2_mjx bench --steps 100 --outputs survival --batch 32768 --repeats 2"
step solves 60 python3 scripts/fused_solves_check.py --batch 8192 --batch 32768 --out "$OUT/fused_solves.json"
step bench_auto 110 $B --out out/s_auto
step bench_chol_xla 100 $B --cholesky-kernel xla --out out/s_chol_xla
step bench_bare_fused 90 $B --bare-cholesky-kernel auto --out out/s_bare_fused
step trace_auto 90 python3 -m hoap2_mjx trace --batch 8192 --steps 20 --out out/s_trace
step bench_xla 100 $B --priority-kernel xla --centroidal-kernel xla --mixed-kernel xla --cholesky-kernel xla --out out/s_xla
for f in s_auto/bench s_chol_xla/bench s_bare_fused/bench s_xla/bench s_trace/gpu_trace; do
  [ -f "out/$f.json" ] && cp "out/$f.json" "$OUT/$(echo "$f" | tr / _).json"
done
ls -la "$OUT"
