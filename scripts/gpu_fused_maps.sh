#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The fused kernels"): the 20,400-rollout map of
# the paper's robot with the XLA stages (gpu_map_bodies) and with the fused kernels
# (gpu_map_bodies_fused), each timed chunk by chunk (timing.json), then compared cell by cell.
#
#   run(command="bash scripts/gpu_fused_maps.sh", carry=[".whl"])
set -uo pipefail
LIMIT=${LIMIT:-540} bash scripts/device.sh \
  "sweep gpu_map_bodies --out out/map_xla --no-plot" \
  "sweep gpu_map_bodies_fused --out out/map_fused --no-plot" \
  "scripts/compare_sweeps.py out/map_xla out/map_fused --json ${OUT:-out/gpu}/compare_maps.json"
