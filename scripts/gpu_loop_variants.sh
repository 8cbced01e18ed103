#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The kernels' launch variants"): the closed loop
# at 32,768 (survival outputs) under the fused kernels' launch variants, one process, each variant
# traced and compiled anew and timed in turn with the bare step (scripts/loop_variants.py); the
# default first. The variants not yet measured (the centroidal and mixed kernels at 1 and 4
# warps per program), then the SPD solves at 2 warps, their former count, against the default's
# 1: about 75 s per variant, so six fit one call; the JSON is written after every variant.
# (The SPD solves at 1 / 2 / 4 warps, back on XLA's ops, the levels at 1 / 4 warps and all XLA's
# ops were measured in the call of 2026-12-25.)
#
#   run(command="bash scripts/gpu_loop_variants.sh", carry=[".whl"])
set -uo pipefail
source scripts/device_steps.sh
step variants 420 python3 scripts/loop_variants.py --batch 32768 --steps 100 --repeats 2 --out "$OUT/loop_variants.json" \
  --variant default: \
  --variant centroidal_w1:plant.fused_centroidal.NUM_WARPS=1 \
  --variant centroidal_w4:plant.fused_centroidal.NUM_WARPS=4 \
  --variant mixed_w1:plant.fused_mixed.NUM_WARPS=1 \
  --variant mixed_w4:plant.fused_mixed.NUM_WARPS=4 \
  --variant cholesky_w2:plant.fused_cholesky.NUM_WARPS=2
ls -la "$OUT"
