#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The fused kernels by default"): the paper robot's
# map (`sweep gpu_map_bodies`, 20,400 rollouts) with the default kernels (on one GPU the fused
# ones), cold then warm (the program and compilation caches of the cold run), the bench at the
# map's chunk (5,120; the warm sweep's goal is >= 0.8 of its steps/s, measured on this machine),
# then the same map with XLA's ops (`gpu_map_bodies_xla`, cold), and both maps compared cell by
# cell (scripts/compare_sweeps.py); the sweeps' timing files come back beside the comparison.
#
#   run(command="bash scripts/gpu_map_auto_vs_xla.sh", carry=[".whl"])
set -uo pipefail
source scripts/device_steps.sh
step map_auto 150 python3 -m hoap2_mjx sweep gpu_map_bodies --out out/map_auto --no-plot
step map_auto_warm 60 python3 -m hoap2_mjx sweep gpu_map_bodies --out out/map_auto_warm --no-plot
step bench_5120 110 python3 -m hoap2_mjx bench --batch 5120 --steps 100 --repeats 3 --outputs survival --out out/b5120
step map_xla 150 python3 -m hoap2_mjx sweep gpu_map_bodies_xla --out out/map_xla --no-plot
step compare 20 python3 scripts/compare_sweeps.py out/map_auto out/map_xla --json "$OUT/maps_auto_vs_xla.json"
for s in auto auto_warm xla; do cp out/map_$s/timing.json "$OUT/map_${s}_timing.json" 2>/dev/null; done
cp out/b5120/bench.json "$OUT/bench_b5120.json" 2>/dev/null
ls -la "$OUT"
