#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "What the closed loop adds to the bare step's
# compile"): the compile bisection at the bench's batch, one fresh compile per row (about 6
# minutes on an H100 at the rollout's 41-52 s), its JSON written row by row.
#
#   run(command="bash scripts/gpu_compile_bisect.sh", carry=[".whl"])
set -uo pipefail
LIMIT=${LIMIT:-560} bash scripts/device.sh \
  "scripts/compile_bisect.py --batch 32768 --repeats 1 --json ${OUT:-out/gpu}/compile_bisect_b32768.json"
