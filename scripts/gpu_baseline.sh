#!/usr/bin/env bash
# One device call for the GPU's throughput on today's code (docs/performance.md, "To rerun"):
# the closed loop beside bare mjx.step at batch 32,768 (survival outputs), the R = 8 replica map
# of the default robot (sweeps/gpu_map_replicas.toml: 81,600 rollouts x 2.5 s) timed chunk by
# chunk, and the per-stage trace at batch 8,192. Each step is bounded by scripts/device.sh's
# LIMIT, so a machine taken back mid-call still returns what finished.
#
#   run(command="bash scripts/gpu_baseline.sh", carry=[".whl"])
set -uo pipefail
OUT=${OUT:-out/gpu}; mkdir -p "$OUT"
LIMIT=${LIMIT:-570} OUT=$OUT/run bash scripts/device.sh \
  "bench --batch 32768 --steps 100 --repeats 2 --outputs survival --out out/bench32k" \
  "sweep gpu_map_replicas --out out/gpu_replicas" \
  "trace --batch 8192 --steps 20 --out out/trace8k"
cp "$OUT/run/log.txt" "$OUT/log.txt"; rm -rf "$OUT/run"
cp out/bench32k/*.json out/trace8k/*.json "$OUT/" 2>/dev/null
for f in summary.json results.nc maps/survival_obstacle_height_descent.png; do cp "out/gpu_replicas/$f" "$OUT/replicas_$(basename $f)" 2>/dev/null; done
ls -la "$OUT"
