#!/usr/bin/env bash
# Issue-14 device call: the same commands on the baseline copy (baseline/, the code before the
# change, if present) and on the working tree, in one process lifetime each, logged to $OUT.
#   BEFORE="bench ..." AFTER="bench ..." bash scripts/perf_call.sh
set -uo pipefail
T0=$(date +%s); LIMIT=${LIMIT:-570}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl HOAP2_MJX_CACHE=/tmp/jaxcache
OUT=${OUT:-out/gpu}; mkdir -p "$OUT" /tmp/jaxcache; touch /tmp/perf_start
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/log.txt"
run() {  # run TAG ROOT CMD...
  local tag=$1 root=$2; shift 2
  for cmd in "$@"; do
    t=$(( LIMIT - ($(date +%s) - T0) - 30 )); (( t < 30 )) && { echo "skip [$tag] $cmd" | tee -a "$OUT/log.txt"; continue; }
    echo "=== [$tag] hoap2-mjx $cmd (limit ${t}s, $(date +%T))" | tee -a "$OUT/log.txt"
    s=$(date +%s)
    # shellcheck disable=SC2086
    PYTHONPATH=/tmp/site:$root timeout -k 10 -s INT "$t" python3 -m hoap2_mjx $cmd 2>&1 | grep -v "warp\|^ *$" | tail -60 | tee -a "$OUT/log.txt"
    echo "wall: $(( $(date +%s) - s )) s" | tee -a "$OUT/log.txt"
  done
}
IFS=';' read -ra B <<< "${BEFORE:-}"; IFS=';' read -ra A <<< "${AFTER:-}"
[ -d baseline ] && [ ${#B[@]} -gt 0 ] && run before "$PWD/baseline" "${B[@]}"
[ ${#A[@]} -gt 0 ] && run after "$PWD" "${A[@]}"
find out -name "*.json" -newer /tmp/perf_start -exec cp --parents {} "$OUT" \; 2>/dev/null
ls -R "$OUT" | head -30
