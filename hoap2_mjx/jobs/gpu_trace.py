"""Where the device time of a closed-loop step goes: a profiler trace attributed to stages
(host-side benchmark, impure: profiler, timers, files).

The compiled rollout is run under `jax.profiler.trace`; every device kernel (GPU) or thunk
(CPU) in the trace names the HLO instruction it executes (`hlo_op`). The optimised HLO of the
same executable gives each instruction its `op_name` metadata, which carries the JAX named
scopes: the controller's `wbc_<stage>` scopes (controller.wbc), the rollout's bookkeeping
`rollout_<stage>` (sim.rollout) and MJX's own (fwd_position, fwd_velocity, fwd_actuation,
fwd_acceleration, euler; solve, as the rollout names mjx.solve). A kernel is charged to the
innermost stage named in its op_name (a fusion: the most common stage of the instructions
it fuses); ops outside every scope (the full outputs' metrics and costs, the scan itself)
are "other". Backward-pass ops (op_name with transpose(...)) get a "bwd:" prefix.

Reported per stage: device time per step (summed kernel durations / (batch-steps) ), share
of the device time, and kernels launched per step. The gap between the trace's wall time and
the summed kernel time is launch/idle time (a launch-bound loop shows a large gap).
"""

from __future__ import annotations

import collections
import dataclasses
import gzip
import json
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from hoap2_mjx import xla_flags
from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
from hoap2_mjx.controller import tasks
from hoap2_mjx.controller.params import ControllerOptions
from hoap2_mjx.jobs.bench import bare_step_fn, default_batch, stand_batch
from hoap2_mjx.sim.engine import Engine, provenance
from hoap2_mjx.sim.metrics import FallCriteria
from hoap2_mjx.sim.rollout import RolloutSpec, rollout

# innermost named scope wins; MJX's forward stages, then ours (order is irrelevant: the last
# match in an op_name is the innermost)
STAGE_RE = re.compile(r"\b(wbc_[a-z_]+|rollout_[a-z_]+|fwd_position|fwd_velocity|fwd_actuation|fwd_acceleration|"
                      r"solve|euler)\b")
_INSTR_RE = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_COMP_RE = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s+\(.*\)\s*->.*\{\s*$")
_CALLS_RE = re.compile(r"calls=%?([\w.\-]+)")
_OPNAME_RE = re.compile(r'op_name="([^"]*)"')
_CONTROL_RE = re.compile(r"(?:^|[\s)}])(while|conditional|call)\(")
# control flow: its event spans its body's events (CPU thunks nest); not a kernel of its own


def stage_of(op_name: str) -> str:
    """The stage an op belongs to: innermost known scope in its op_name, else "other";
    "bwd:" prefix for reverse-mode (transposed) ops."""
    found = STAGE_RE.findall(op_name)
    stage = found[-1] if found else "other"
    return f"bwd:{stage}" if "transpose(" in op_name else stage


def instruction_stages(hlo_text: str) -> dict[str, tuple[str, str]]:
    """HLO instruction name -> (stage, op_name), from the optimised module's text (`compiled.as_text()`).

    Names are normalised ('.' and '-' -> '_') the way the runtime names kernels. A fusion takes
    the most common stage of its fused computation's instructions."""
    comp_stages: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    own: dict[str, str | None] = {}
    names: dict[str, str] = {}
    calls: dict[str, str] = {}
    comp = None
    for line in hlo_text.splitlines():
        mc = _COMP_RE.match(line)
        if mc:
            comp = mc.group(1)
            continue
        mi = _INSTR_RE.match(line)
        if not mi:
            continue
        name, rest = mi.group(1), mi.group(2)
        if _CONTROL_RE.search(rest.split(", metadata=")[0]):
            own[name], names[name] = "control_flow", ""
            continue
        mo = _OPNAME_RE.search(rest)
        st = stage_of(mo.group(1)) if mo else None
        own[name] = st
        names[name] = mo.group(1) if mo else ""
        if st is not None and comp is not None:
            comp_stages[comp][st] += 1
        mcall = _CALLS_RE.search(rest)
        if mcall:
            calls[name] = mcall.group(1)
    out = {}
    for name, st in own.items():
        # a fusion is charged by what it fuses (its own op_name is its root's, which can be a
        # cheap epilogue of another scope); a plain instruction by its own op_name
        if name in calls and comp_stages.get(calls[name]) and st != "control_flow":
            st = comp_stages[calls[name]].most_common(1)[0][0]
        out[_norm(name)] = (st or "other", names[name])
    return out


def instruction_text(hlo_text: str, name: str, limit: int = 4000) -> str:
    """The optimised HLO of instruction `name` (normalised as the runtime names kernels): its
    own line and, for a fusion, the computation it calls, metadata cut to the op_name, at most
    `limit` characters. "" when the module has no such instruction. What a costly kernel fuses
    (which ops, which shapes) is what the trace's op_name alone cannot say."""
    lines = hlo_text.splitlines()
    own, comp_name = None, None
    for line in lines:
        mi = _INSTR_RE.match(line)
        if mi and _norm(mi.group(1)) == name and _COMP_RE.match(line) is None:
            own = line
            mcall = _CALLS_RE.search(mi.group(2))
            comp_name = mcall.group(1) if mcall else None
            break
    if own is None:
        return ""
    body, inside = [], False
    for line in lines if comp_name else ():
        mc = _COMP_RE.match(line)
        if mc:
            inside = mc.group(1) == comp_name
            continue
        if inside:
            if line.strip() == "}":
                break
            body.append(line)
    return "\n".join(_short_metadata(x) for x in [own] + body)[:limit]


def _short_metadata(line: str) -> str:
    mo = _OPNAME_RE.search(line)
    head = line.split(", metadata=")[0].strip()
    return f"{head}  # {mo.group(1)[-120:]}" if mo else head


def _norm(name: str) -> str:
    return name.replace(".", "_").replace("-", "_")


def kernel_events(trace_dir: Path) -> tuple[list[dict], float]:
    """(device kernel events with an hlo_op, wall span in s of those events) from the perfetto
    trace the profiler wrote under trace_dir."""
    path = sorted(trace_dir.rglob("perfetto_trace.json.gz"))[-1]
    data = json.load(gzip.open(path))
    events = data["traceEvents"] if isinstance(data, dict) else data
    pid_name = {e["pid"]: e["args"]["name"] for e in events
                if e.get("ph") == "M" and e.get("name") == "process_name"}
    gpu = [p for p, n in pid_name.items() if "GPU" in n or "device:" in n.lower() and "CPU" not in n]
    ks = [e for e in events if e.get("ph") == "X" and "hlo_op" in e.get("args", {})
          and (not gpu or e["pid"] in gpu)]
    if not ks:
        return [], 0.0
    t0 = min(e["ts"] for e in ks)
    t1 = max(e["ts"] + e["dur"] for e in ks)
    return ks, (t1 - t0) * 1e-6


def attribute(events: list[dict], stages: dict[str, tuple[str, str]], steps: int,
              top: int = 3) -> list[dict]:
    """Rows per stage: device s per step, kernels per step, share, and its `top` most costly
    instructions with their op_name; sorted by time."""
    t = collections.Counter()
    n = collections.Counter()
    per_op: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for e in events:
        op = _norm(e["args"]["hlo_op"])
        st, _ = stages.get(op, ("other", ""))
        if st == "control_flow":
            continue
        t[st] += e["dur"] * 1e-6
        n[st] += 1
        per_op[st][op] += e["dur"] * 1e-6
    total = sum(t.values()) or 1.0
    return [{"stage": st, "device_s_per_step": t[st] / steps, "kernels_per_step": n[st] / steps,
             "share": t[st] / total,
             "top_ops": [{"op": op, "s_per_step": v / steps, "op_name": stages.get(op, ("", ""))[1][-160:]}
                         for op, v in per_op[st].most_common(top)]}
            for st, _ in t.most_common()]


def trace_compiled(fn, args, steps: int, label: str, log=print, ticks: int | None = None) -> dict:
    """Lower, compile (timed apart), run once, then trace one run and attribute it. steps: the
    rollout-steps of one call (batch × horizon); ticks: its horizon, for the log's per-tick
    figures (a tick: one step of the whole batch; default: per rollout-step)."""
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t_lower = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t0
    hlo = compiled.as_text()
    stages = instruction_stages(hlo)
    jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    t_run = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*args))
        events, span = kernel_events(Path(tmp))
    rows = attribute(events, stages, steps)
    by_name = collections.Counter()
    for e in events:
        by_name[(e["name"][:80], e["args"].get("hlo_op", ""))] += e["dur"] * 1e-6
    kernels_top = [{"kernel": k, "hlo_op": op, "s_per_call": v,
                    "stage": stages.get(_norm(op), ("unmatched", ""))[0]}
                   for (k, op), v in by_name.most_common(40)]
    # the optimised HLO of every stage's costliest instructions (what each kernel fuses)
    hlo_top = {o["op"]: instruction_text(hlo, o["op"]) for r in rows for o in r["top_ops"]}
    matched = sum(1 for e in events if _norm(e["args"]["hlo_op"]) in stages)
    # a CUDA graph hides its kernels from the trace (xla_flags.without_command_buffers)
    graphs = sum(1 for e in events if str(e["args"].get("hlo_op", "")).startswith("command_buffer"))
    busy = sum(r["device_s_per_step"] for r in rows) * steps
    res = {"label": label, "lower_s": t_lower, "compile_s": t_compile, "run_s": t_run,
           "trace_span_s": span, "device_busy_s": busy, "kernels": len(events),
           "hlo_instructions": len(stages), "steps": steps, "rows": rows,
           "matched_events": matched, "command_buffer_events": graphs, "kernels_top": kernels_top,
           "hlo_top": hlo_top,
           "event_args_sample": [e["args"] for e in events[:10]]}
    log(f"[{label}] lower {t_lower:.1f} s, compile {t_compile:.1f} s, run {t_run * 1e3:.1f} ms; "
        f"trace: {len(events)} kernels, busy {busy * 1e3:.1f} of {span * 1e3:.1f} ms span; "
        f"{len(stages)} HLO instructions, {matched} events matched")
    if graphs:
        log(f"  {graphs} events are command buffers (CUDA graphs): their kernels are charged to 'other'; "
            f"run with XLA_FLAGS={xla_flags.NO_COMMAND_BUFFERS}")
    for r in rows:
        if ticks:
            per = steps / ticks
            log(f"  {r['stage']:24s} {r['device_s_per_step'] * per * 1e3:9.3f} ms/tick {r['share'] * 100:6.1f} %  "
                f"{r['kernels_per_step'] * per:7.1f} kernels/tick")
        else:
            log(f"  {r['stage']:24s} {r['device_s_per_step'] * 1e6:9.1f} us/step {r['share'] * 100:6.1f} %  "
                f"{r['kernels_per_step']:7.1f} kernels/step")
    return res


def run_trace(batch: int = 8192, steps: int = 50, opts: ControllerOptions = ControllerOptions(),
              grad_batch: int = 0, grad_steps: int = 50, outputs: str = "survival",
              joints: str = DEFAULT_RUN_JOINTS, bare: bool = False, log=print) -> dict:
    """Trace the closed-loop rollout (batch × steps, the paper's schedule at a window state is
    not needed: every tick runs every stage under vmap) and, with grad_batch > 0, one reverse
    pass of a schedule gradient through grad_steps steps (remat, as the tuner runs it).
    outputs: the forward rollout's `RolloutSpec.outputs` (the gradient needs "full": its costs);
    joints: the joint structure (the run default unless asked); bare: also trace `bench`'s bare
    mjx.step (joint PD hold) at the same batch and steps, its stages named by MJX's scopes, so
    that the closed loop's physics stages can be set beside the bare step's."""
    tasks.check_solver_backend(opts.solver)  # before any compile
    eng = Engine.get(joints)
    spec = RolloutSpec(horizon=steps, opts=opts, outputs=outputs, joints=joints, solve_loop="while")  # a sweep's
    prm, sc = default_batch(batch)
    fall = FallCriteria()
    # every metric out (as a sweep keeps them): returning one would let XLA drop the others'
    # per-step work from the inlined rollout, and the trace would not be of what runs
    f = jax.jit(lambda p, s: eng.batched(spec)(p, s, fall))
    out = {"options": str(opts), "batch": batch, "outputs": outputs, "joints": joints,
           "provenance": provenance(),
           "forward": trace_compiled(f, (prm, sc), steps * batch, "forward", log, ticks=steps)}
    if bare:
        out["bare"] = trace_compiled(bare_step_fn(eng, steps), (stand_batch(eng, batch),), steps * batch, "bare",
                                     log, ticks=steps)
    if grad_batch:
        gspec = RolloutSpec(horizon=grad_steps, opts=opts, remat=True, joints=joints)
        gp, gs = default_batch(grad_batch)

        def loss(p, s):
            m = rollout(eng.mx, eng.idx, eng.tables, p, s, fall, gspec)[0]
            return sum(v for k, v in m.items() if k.startswith("cost_"))

        def total(sched, p, s):  # Σ_i cost_i as a function of the (batched) schedules
            one = lambda pi, si, sci: loss(dataclasses.replace(pi, schedule=sci), si)
            return jnp.sum(jax.vmap(one)(p, s, sched))

        g = jax.jit(jax.grad(total))
        out["gradient"] = trace_compiled(g, (gp.schedule, gp, gs), grad_steps * grad_batch, "gradient", log,
                                         ticks=grad_steps)
    return out
