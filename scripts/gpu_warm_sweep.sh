#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Rerunning the GPU figures"): a sweep's warm start
# with the traced-program cache against the bench at the sweep's chunk size, one process each:
# the bench at 5,120 (survival outputs), `sweep gpu_map_bodies` cold (an empty cache), warm,
# then the R = 8 replica map at the device's default chunk. (The warm start with the
# compilation cache only, HOAP2_MJX_PROGRAMS=off, needs its own cold run first: the two
# compile different modules.) Needs flatbuffers among the wheels.
#
#   run(command="bash scripts/gpu_warm_sweep.sh", carry=[".whl"])
set -uo pipefail
LIMIT=${LIMIT:-520} bash scripts/perf_call.sh \
  "after|bench --batch 5120 --steps 100 --repeats 3 --outputs survival --out out/w_b5120" \
  "after|sweep gpu_map_bodies --out out/w_map_cold --no-plot" \
  "after|sweep gpu_map_bodies --out out/w_map_warm --no-plot" \
  "after|sweep gpu_map_replicas --out out/w_replicas --no-plot"
# the device returns at most 8 files: the timing JSONs in one archive beside the log
OUT=${OUT:-out/gpu}; (cd "$OUT" && tar czf results.tgz out_*.json 2>/dev/null && rm -f out_*.json; ls -la)
