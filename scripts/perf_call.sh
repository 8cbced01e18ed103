#!/usr/bin/env bash
# Issue-14 device call: hoap2-mjx command lines in order, each on the working tree ("after|CMD")
# or on the baseline copy of the code before the change ("before|CMD", baseline/ if present),
# each timed (wall incl. compile) and logged to $OUT/log.txt; result JSONs copied under $OUT.
#   bash scripts/perf_call.sh "after|bench --batch 8192" "before|bench --batch 8192"
set -uo pipefail
T0=$(date +%s); LIMIT=${LIMIT:-570}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl HOAP2_MJX_CACHE=/tmp/jaxcache
OUT=${OUT:-out/gpu}; mkdir -p "$OUT" /tmp/jaxcache; touch /tmp/perf_start
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/log.txt"
for item in "$@"; do
  tag=${item%%|*}; cmd=${item#*|}; root=$PWD; envs=""
  # "python -m" puts the working directory first on sys.path: the baseline runs from inside it
  [ "$tag" = before ] && root=$PWD/baseline
  # leading NAME=value words (XLA_FLAGS=..., HOAP2_MJX_PROGRAMS=off) are that command's environment
  while [[ ${cmd%% *} == *=* ]]; do envs="$envs ${cmd%% *}"; cmd=${cmd#* }; done
  t=$(( LIMIT - ($(date +%s) - T0) - 30 )); (( t < 30 )) && { echo "skip [$tag] $cmd" | tee -a "$OUT/log.txt"; continue; }
  echo "=== [$tag] hoap2-mjx $cmd (limit ${t}s, $(date +%T))" | tee -a "$OUT/log.txt"
  s=$(date +%s)
  # shellcheck disable=SC2086  # the command line is split into its words on purpose
  (cd "$root" && env $envs PYTHONPATH=/tmp/site:$root timeout -k 10 -s INT "$t" python3 -m hoap2_mjx $cmd 2>&1) | grep -v "warp\|^ *$" | tail -60 | tee -a "$OUT/log.txt"
  echo "wall: $(( $(date +%s) - s )) s" | tee -a "$OUT/log.txt"
done
# flat copies (the device returns shallow folders only): out/a/b.json -> $OUT/out_a_b.json
find out baseline/out -name "*.json" -newer /tmp/perf_start 2>/dev/null | while read -r f; do cp "$f" "$OUT/$(echo "$f" | tr / _)"; done
ls -R "$OUT" | head -40
