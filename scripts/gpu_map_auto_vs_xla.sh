#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The fused kernels by default"): the paper robot's
# map (`sweep gpu_map_bodies`, 20,400 rollouts) with the default kernels (on one GPU the fused
# ones) and with XLA's ops (`gpu_map_bodies_xla`), both cold, then compared cell by cell
# (scripts/compare_sweeps.py); the sweeps' timing files come back beside the comparison.
#
#   run(command="bash scripts/gpu_map_auto_vs_xla.sh", carry=[".whl"])
set -uo pipefail
source scripts/device_steps.sh
step map_auto 150 python3 -m hoap2_mjx sweep gpu_map_bodies --out out/map_auto --no-plot
step map_xla 150 python3 -m hoap2_mjx sweep gpu_map_bodies_xla --out out/map_xla --no-plot
step compare 20 python3 scripts/compare_sweeps.py out/map_auto out/map_xla --json "$OUT/maps_auto_vs_xla.json"
for s in auto xla; do cp out/map_$s/timing.json "$OUT/map_${s}_timing.json" 2>/dev/null; done
ls -la "$OUT"
