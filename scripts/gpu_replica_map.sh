#!/usr/bin/env bash
# The R = 8 GPU map of the default robot (sweeps/gpu_map_replicas.toml) at two chunk sizes, or
# (STAGE=full) with every output at the first size, compared cell by cell
# (scripts/replica_chunks.py). A device call:
#
#   run(command="bash scripts/gpu_replica_map.sh", carry=[".whl"])                 # 5120 vs 4096
#   run(command="STAGE=full bash scripts/gpu_replica_map.sh", carry=[".whl", "out/gpu_replicas/chunk5120/counts.nc",
#       "out/gpu_replicas/chunk5120/summary_rates.json"])                         # survival vs full
#
# Brings back (under $OUT, at most 8 files): the log, replica_chunks.json, the counts and rate
# summary of each run, the first run's results.nc and its probability and fall-mode maps.
set -uo pipefail
OUT=${OUT:-out/gpu}; mkdir -p "$OUT"
D=out/gpu_replicas
if [[ ${STAGE:-chunks} == full ]]; then
  LIMIT=${LIMIT:-560} OUT=$OUT/run bash scripts/device.sh "scripts/replica_chunks.py gpu_map_replicas --chunks 5120 --full --out $D"
else
  LIMIT=${LIMIT:-560} OUT=$OUT/run bash scripts/device.sh "scripts/replica_chunks.py gpu_map_replicas --chunks 5120 4096 --out $D"
fi
cp "$OUT/run/log.txt" "$OUT/log.txt"; rm -rf "$OUT/run"
cp $D/replica_chunks.json "$OUT/" 2>/dev/null
for f in $D/chunk*/counts.nc; do c=$(basename "$(dirname "$f")"); cp "$f" "$OUT/counts_$c.nc"; done
first=$(ls -d $D/chunk*/ | while read -r d; do [[ -f $d/results.nc ]] && echo "$d"; done | head -1)
if [[ -n $first ]]; then
  cp "$first/results.nc" "$OUT/results_$(basename "$first").nc"
  cp "$first/maps/survival_obstacle_height_descent.png" "$OUT/survival_map.png" 2>/dev/null
  cp "$first/maps/fall_mode_obstacle_height_descent.png" "$OUT/fall_mode_map.png" 2>/dev/null
fi
ls -la "$OUT"
