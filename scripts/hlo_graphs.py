"""The optimised HLO of the bench's closed loop and bare step, and per while-loop body the
instructions by opcode (fusion kinds and custom-call targets named): what could keep a run of
kernels out of a CUDA graph (loops, conditionals, library calls).

    python scripts/hlo_graphs.py --batch 8192 --out DIR        # on the GPU: compile, save, count
    python scripts/hlo_graphs.py --read DIR                    # anywhere: count the saved HLO

The text is `compiled.as_text()`, taken before XLA's thunk-level command-buffer conversion: it
shows the programs' structure, not which thunks were captured (its `command_buffer` count is 0
unless XLA outlines them in HLO; it did not on the H100, docs/performance.md).
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
from pathlib import Path


def compile_texts(batch: int, steps: int) -> dict:
    import jax

    from hoap2_mjx.jobs import bench
    from hoap2_mjx.sim.engine import Engine

    eng = Engine.get("welded")
    q = bench.stand_batch(eng, batch)
    p, sc = bench.default_batch(batch)
    bare = bench.bare_step_fn(eng, steps)
    closed = jax.jit(bench.closed_loop_fn(eng, steps, outputs="survival"))
    return {"bare": bare.lower(q).compile().as_text(), "closed": closed.lower(p, sc).compile().as_text()}


_COMP = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \(.*\{\s*$")  # a computation's header, unindented
_INST = re.compile(r"^\s*(?:ROOT )?%?[\w.\-]+ = \S+(?:\{[^}]*\})? ([\w\-]+)\(")


def computations(text: str) -> dict:
    """name -> list of instruction lines of each computation of an HLO module's text."""
    comps, cur = {}, None
    for line in text.splitlines():
        m = _COMP.match(line)
        if m and not line[:1].isspace():
            cur = comps.setdefault(m.group(1), [])
        elif line.startswith("}"):
            cur = None
        elif cur is not None and " = " in line:
            cur.append(line)
    return comps


def opcode(line: str) -> str:
    m = re.search(r" = (?:\([^=]*?\)|[\w\[\]{},:\d ]*?) ([a-z][\w\-]*)\(", line)
    return m.group(1) if m else "?"


def census(text: str) -> dict:
    """Per computation that is a while body (or the entry): instructions left outside command
    buffers by opcode (fusion kinds and custom-call targets named), and the command-buffer calls."""
    comps = computations(text)
    bodies = set(re.findall(r"body=%?([\w.\-]+)", text)) | {n for n in comps if "main" in n.lower()}
    out = {}
    for name in sorted(bodies):
        lines = comps.get(name, [])
        outside = collections.Counter()
        n_cb = 0
        for ln in lines:
            op = opcode(ln)
            if op == "call" and "command_buffer" in ln:
                n_cb += 1
                continue
            if op in ("parameter", "get-tuple-element", "tuple", "constant", "bitcast"):
                continue
            if op == "fusion":
                k = re.search(r"kind=(\w+)", ln)
                op = f"fusion:{k.group(1) if k else '?'}"
            elif op == "custom-call":
                t = re.search(r'custom_call_target="([^"]+)"', ln)
                op = f"custom-call:{t.group(1) if t else '?'}"
            outside[op] += 1
        out[name] = {"instructions": len(lines), "command_buffer_calls": n_cb, "outside": dict(outside.most_common())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", type=Path, default=None, help="save <name>.hlo.txt.gz and census.json here")
    ap.add_argument("--read", type=Path, default=None, help="count the saved HLO of DIR instead")
    a = ap.parse_args()
    if a.read:
        texts = {p.name.split(".")[0]: gzip.open(p, "rt").read() for p in sorted(a.read.glob("*.hlo.txt.gz"))}
    else:
        texts = compile_texts(a.batch, a.steps)
        if a.out:
            a.out.mkdir(parents=True, exist_ok=True)
            for k, t in texts.items():
                with gzip.open(a.out / f"{k}.hlo.txt.gz", "wt") as f:
                    f.write(t)
    res = {k: census(t) for k, t in texts.items()}
    for k, per in res.items():
        print(f"== {k}: {sum(v['command_buffer_calls'] for v in per.values())} command-buffer calls")
        for name, v in per.items():
            print(f"  {name}: {v['instructions']} instructions, {v['command_buffer_calls']} command buffers, "
                  f"outside: {json.dumps(v['outside'])[:600]}")
    if a.out:
        (a.out / "census.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
