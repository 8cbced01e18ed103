"""The closed loop's bench under variants of the fused kernels' launch constants, in one process.

Each fused stage alone (scripts/fused_kernels_bench.py) did not predict the loop: alone, the
centroidal and mixed kernels were slower than XLA's ops, in the loop all three together were
faster. So this benches the whole loop (survival outputs, `jobs.bench`'s functions) for each
variant: module constants set before the trace (`--variant NAME:module.CONST=value,...`,
modules under hoap2_mjx; `opts.FIELD=value` sets a controller option instead), the rollout traced and compiled anew, then timed in turn with the bare
step (compiled once), best of `--repeats` each. Prints and writes the steps/s and the ratio to
bare per variant.

    python scripts/loop_variants.py --batch 32768 --variant default: \
        --variant tile2:controller.fused_levels.MIN_TILE=2 --out out/loop_variants.json
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from hoap2_mjx.controller.params import ControllerOptions
from hoap2_mjx.jobs import bench
from hoap2_mjx.sim.engine import Engine, enable_compilation_cache, provenance


def parse_variant(text: str) -> tuple[str, dict, dict]:
    """"NAME:mod.CONST=1,opts.FIELD=xla" -> (NAME, {(module, CONST): 1}, {FIELD: "xla"})."""
    name, _, sets = text.partition(":")
    out, opts = {}, {}
    for item in filter(None, sets.split(",")):
        key, _, value = item.partition("=")
        mod, _, const = key.rpartition(".")
        if mod == "opts":
            opts[const] = value
            continue
        module = importlib.import_module(f"hoap2_mjx.{mod}")
        if not hasattr(module, const):
            raise SystemExit(f"variant {name}: hoap2_mjx.{mod} has no {const}")
        out[(module, const)] = type(getattr(module, const))(value)
    return name, out, opts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=32768)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--variant", action="append", required=True)
    ap.add_argument("--out", type=Path, default=Path("out/loop_variants.json"))
    a = ap.parse_args()
    variants = [parse_variant(v) for v in a.variant]
    enable_compilation_cache()
    eng = Engine.get()
    qpos = bench.stand_batch(eng, a.batch)
    params, scen = bench.default_batch(a.batch)
    bare = bench.bare_step_fn(eng, a.steps)
    bench.first_call_s(bare, qpos)
    rows = []
    for name, sets, opts in variants:
        saved = {k: getattr(*k) for k in sets}
        for (module, const), value in sets.items():
            setattr(module, const, value)
        Engine.batched.cache_clear()  # a new trace with the constants set
        closed = bench.closed_loop_fn(eng, a.steps, ControllerOptions(**opts), outputs="survival")
        compile_s = bench.first_call_s(closed, params, scen)
        best = bench.interleaved_best({"bare": (bare, (qpos,)), "closed": (closed, (params, scen))}, a.repeats)
        for (module, const), value in saved.items():
            setattr(module, const, value)
        row = {"variant": name, "set": {f"{m.__name__}.{c}": v for (m, c), v in sets.items()}, "options": opts,
               "closed_loop_steps_per_s": a.batch * a.steps / best["closed"],
               "bare_steps_per_s": a.batch * a.steps / best["bare"],
               "ratio_closed_over_bare": best["bare"] / best["closed"], "first_call_s": compile_s}
        rows.append(row)
        print(f"{name:>16}: closed {row['closed_loop_steps_per_s']:12,.0f}  bare {row['bare_steps_per_s']:12,.0f}  "
              f"ratio {row['ratio_closed_over_bare']:.3f}  first call {compile_s:.1f} s", flush=True)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"batch": a.batch, "steps": a.steps, "repeats": a.repeats, "rows": rows,
                                     "provenance": provenance()}, indent=1))


if __name__ == "__main__":
    main()
