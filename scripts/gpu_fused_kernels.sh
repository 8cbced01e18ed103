#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "The fused kernels measured"), in order of what
# matters (a step the call's time cannot hold is skipped): the closed loop's bench at 32,768
# with the fused levels only (the one kernel faster than XLA's ops alone, at its defaults of
# 2 warps and tiles >= 4), then with none (the same bare step, cached), then with all three;
# each fused stage alone against its XLA ops at 32,768 (2, 4, 8 warps per program; the levels
# also with tiles of 4), with their largest difference; the fused tick's trace.
#
#   run(command="bash scripts/gpu_fused_kernels.sh", carry=[".whl"])
set -uo pipefail
source scripts/device_steps.sh
B="bench --batch 32768 --steps 100 --repeats 2 --outputs survival"
step bench_fused_levels 150 python3 -m hoap2_mjx $B --priority-kernel fused --centroidal-kernel xla --mixed-kernel xla \
  --out "$OUT/bench_fused_levels"
step bench_xla 110 python3 -m hoap2_mjx $B --priority-kernel xla --centroidal-kernel xla --mixed-kernel xla \
  --out "$OUT/bench_xla"
step bench_fused 120 python3 -m hoap2_mjx $B --priority-kernel fused --centroidal-kernel fused --mixed-kernel fused \
  --out "$OUT/bench_fused"
step stages 90 python3 scripts/fused_kernels_bench.py ${FL_ARGS:---batch 32768} --out "$OUT/fused_kernels.json"
step trace_fused 100 python3 -m hoap2_mjx trace --batch 8192 --steps 20 --priority-kernel fused \
  --centroidal-kernel fused --mixed-kernel fused --out "$OUT/trace_fused"
ls -R "$OUT" | head -30
