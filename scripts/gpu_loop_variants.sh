#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The fused kernels by default"): the closed loop
# at 32,768 (survival outputs) under the fused kernels' launch variants, one process, each variant
# traced and compiled anew and timed in turn with the bare step (scripts/loop_variants.py); the
# default first and last (the card's drift), the XLA ops, each kernel at 1 and 4 warps per
# program, and each of the centroidal, mixed and SPD-solve kernels back on XLA's ops alone (the
# SPD solves' variants first: the newest kernel; the JSON is written after every variant).
#
#   run(command="bash scripts/gpu_loop_variants.sh", carry=[".whl"])
set -uo pipefail
source scripts/device_steps.sh
step variants 420 python3 scripts/loop_variants.py --batch 32768 --steps 100 --repeats 2 --out "$OUT/loop_variants.json" \
  --variant default: \
  --variant cholesky_w1:plant.fused_cholesky.NUM_WARPS=1 \
  --variant cholesky_w4:plant.fused_cholesky.NUM_WARPS=4 \
  --variant cholesky_xla:opts.cholesky_kernel=xla \
  --variant xla:opts.priority_kernel=xla,opts.centroidal_kernel=xla,opts.mixed_kernel=xla,opts.cholesky_kernel=xla \
  --variant levels_w1:controller.fused_levels.NUM_WARPS=1 \
  --variant levels_w4:controller.fused_levels.NUM_WARPS=4 \
  --variant centroidal_w1:plant.fused_centroidal.NUM_WARPS=1 \
  --variant centroidal_w4:plant.fused_centroidal.NUM_WARPS=4 \
  --variant mixed_w1:plant.fused_mixed.NUM_WARPS=1 \
  --variant mixed_w4:plant.fused_mixed.NUM_WARPS=4 \
  --variant centroidal_xla:opts.centroidal_kernel=xla \
  --variant mixed_xla:opts.mixed_kernel=xla \
  --variant default_again:
