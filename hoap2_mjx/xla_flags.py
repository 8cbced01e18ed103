"""XLA flags this package sets before JAX starts its backends (host side, process-wide).

Batch-invariant CPU results. XLA's CPU compiler hands some fused multiply-reduce loops to
YNNPACK ("__ynn_fusion") once the fused array is large enough, and keeps the others as its own
loop fusions; the two sum in different orders. Whether a loop crosses that size depends on the
batch axis, so the same rollout rounded differently in a chunk of 64 than in one of 16 or alone:
one vmapped 3-element dot (`mjx math.rotate`, the body COM frames xipos of `mjx.kinematics`)
measured bitwise equal at batch 1-32 and 1.8e-7 apart at 64 (27 bodies x 64 rows crosses the
cut). Those last-bit differences are amplified by contact into flipped survival cells.
`--xla_cpu_experimental_ynn_fusion_type=` (empty: no YNNPACK fusion) keeps every such loop in
XLA's own emitter, whose order does not depend on the batch size.

Attributable GPU traces. XLA on the GPU records runs of kernels into CUDA graphs ("command
buffers"); a profiler then sees one `command_buffer_N` event per graph, not the kernels and
HLO instructions inside, so `hoap2-mjx trace` could charge 74 % of a step to "other" (one H100,
batch 8,192). `--xla_gpu_enable_command_buffer=` (empty: no command buffers) launches every
kernel on its own; `trace` asks for it (`without_command_buffers()`), `bench` and sweeps keep
XLA's default, so a trace's per-step total is slightly above bench's (launch overhead).

`apply()` adds that flag to $XLA_FLAGS unless the flag is already there (a user's own value
wins), $HOAP2_MJX_BATCH_INVARIANT is "0" (XLA's defaults, for timing the flag) or a backend
already exists (it cannot act after). `hoap2_mjx/__init__` calls it; the
flags in force are recorded with every result (`engine.provenance`). No JAX import here.
"""

from __future__ import annotations

import os
import sys

BATCH_INVARIANT_CPU = "--xla_cpu_experimental_ynn_fusion_type="
OPT_OUT = "HOAP2_MJX_BATCH_INVARIANT"  # "0": leave XLA's defaults (the A/B timing of the flag)


def apply() -> bool:
    """Add BATCH_INVARIANT_CPU to $XLA_FLAGS (True) unless present or a JAX backend already
    runs (False: then the process keeps the flags it started with)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags or os.environ.get(OPT_OUT, "") == "0":
        return False
    if _backend_started():
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + BATCH_INVARIANT_CPU).strip()
    return True


NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="


def without_command_buffers() -> bool:
    """Add NO_COMMAND_BUFFERS to $XLA_FLAGS (True) unless a command-buffer flag is there (a
    user's own value wins) or a JAX backend already runs (False)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_enable_command_buffer" in flags or _backend_started():
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + NO_COMMAND_BUFFERS).strip()
    return True


def _backend_started() -> bool:
    xb = sys.modules.get("jax._src.xla_bridge")
    return xb is not None and bool(getattr(xb, "_backends", None))


def in_force() -> str:
    """$XLA_FLAGS as the process has it (what results record)."""
    return os.environ.get("XLA_FLAGS", "")
