#!/usr/bin/env bash
# One device call, ready (docs/performance.md, "Rerunning the GPU figures"): why the closed
# loop's tick is hardly captured into CUDA graphs while the bare step's is. The bench at 27,200
# with XLA's default command buffers, with WHILE and CONDITIONAL added to the captured thunks,
# with the minimum graph size 1, with the controller's other small-solve kernels, and the trace
# with command buffers on (its command_buffer_events count says how much was captured).
#
#   run(command="bash scripts/gpu_graphs.sh", carry=[".whl"])
set -uo pipefail
B="bench --batch 27200 --steps 100 --repeats 2 --outputs survival"
ALL=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,CONDITIONAL,WHILE
LIMIT=${LIMIT:-540} bash scripts/perf_call.sh \
  "after|$B --out out/g_default" \
  "after|XLA_FLAGS=--xla_gpu_enable_command_buffer=$ALL $B --out out/g_while" \
  "after|XLA_FLAGS=--xla_gpu_graph_min_graph_size=1 $B --out out/g_min1" \
  "after|$B --solver unrolled --out out/g_unrolled" \
  "after|XLA_FLAGS=--xla_gpu_enable_command_buffer=$ALL trace --batch 8192 --steps 20 --out out/g_trace_cb"
