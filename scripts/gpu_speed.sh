#!/usr/bin/env bash
# One device call for the GPU's throughput after the first baseline (docs/performance.md,
# "Rerunning the GPU figures"): bench at the sweep chunk sizes (5,120, the old files'; 27,200,
# the device default for 81,600 rollouts), the R = 8 replica map at its default chunk size, and
# the per-stage trace with command buffers off (the trace job sets the flag itself).
#
#   run(command="bash scripts/gpu_speed.sh", carry=[".whl"])
set -uo pipefail
OUT=${OUT:-out/gpu}; mkdir -p "$OUT"
LIMIT=${LIMIT:-570} OUT=$OUT/run bash scripts/device.sh \
  "trace --batch 8192 --steps 20 --out out/trace8k" \
  "sweep gpu_map_replicas --out out/gpu_replicas" \
  "bench --batch 5120 --batch 27200 --steps 100 --repeats 2 --outputs survival --out out/bench_chunks"
cp "$OUT/run/log.txt" "$OUT/log.txt"; rm -rf "$OUT/run"
cp out/bench_chunks/bench.json "$OUT/bench_chunks.json" 2>/dev/null
cp out/trace8k/gpu_trace.json "$OUT/" 2>/dev/null
for f in summary.json results.nc; do cp "out/gpu_replicas/$f" "$OUT/replicas_$f" 2>/dev/null; done
ls -la "$OUT"
