#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Rerunning the GPU figures"): the optimised HLO of
# the bench's closed loop and bare step, each loop body's instructions counted by opcode
# (scripts/hlo_graphs.py), the bench at 32,768 (survival outputs, the forward runs' while-loop
# solve), and `sweep gpu_map_bodies` cold and warm.
#
#   run(command="bash scripts/gpu_graphs_hlo.sh", carry=[".whl"])
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
export PYTHONUNBUFFERED=1 HOAP2_MJX_CACHE=/tmp/jaxcache
OUT=${OUT:-out/gpu}; mkdir -p "$OUT"
s=$(date +%s)
PYTHONPATH=/tmp/site:$PWD timeout -k 10 150 python3 scripts/hlo_graphs.py --batch 8192 --steps 10 --out "$OUT/hlo" 2>&1 \
  | grep -v "warp" | cut -c1-900 | tee "$OUT/hlo_log.txt"
echo "hlo wall: $(( $(date +%s) - s )) s" | tee -a "$OUT/hlo_log.txt"
LIMIT=$(( ${LIMIT:-500} - ($(date +%s) - s) )) bash scripts/perf_call.sh \
  "after|bench --batch 32768 --steps 100 --repeats 2 --outputs survival --out out/h_b32768" \
  "after|sweep gpu_map_bodies --out out/h_map_cold --no-plot" \
  "after|sweep gpu_map_bodies --out out/h_map_warm --no-plot"
# the device returns at most 8 files: one archive of the JSONs and the HLO, beside the logs
(cd "$OUT" && tar czf results.tgz hlo out_*.json 2>/dev/null && rm -rf hlo out_*.json; ls -la)
