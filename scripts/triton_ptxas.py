"""The fused kernels compiled for an H100 on a machine without a GPU: registers and spills.

Two steps in two environments (Triton's pip wheel and jaxlib's Triton are separate builds):

    python scripts/triton_ptxas.py dump out/ttir                 # this package's venv: the kernels' Triton IR
    python3 -m venv /tmp/tvenv && /tmp/tvenv/bin/pip install triton
    /tmp/tvenv/bin/python scripts/triton_ptxas.py compile out/ttir --warps 1 2 4

`dump` lowers the fused kernels (controller.fused_levels: the motion levels and the RAA level of
one tick; plant.fused_centroidal; plant.fused_mixed) through Pallas's Triton lowering for a CUDA target (no GPU
needed) and writes each kernel's textual Triton IR. `compile` compiles each with the pip
Triton to PTX for sm_90a and runs the wheel's ptxas -v: registers per thread, spill stores and
loads, shared memory, per warp count; writes ptxas.json beside the IR. The pip Triton is not the
one XLA compiles with, so the figures are indicative, not the device's own.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
from pathlib import Path


def dump(out: Path) -> None:
    import jax
    import jax.numpy as jnp
    from jax import export
    from jax._src.pallas.triton import pallas_call_registration as registration
    from mujoco import mjx

    from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
    from hoap2_mjx.controller import fused_levels
    from hoap2_mjx.plant import dynamics, fused_centroidal, fused_mixed, model
    from hoap2_mjx.sim import programs

    modules = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def capture(*a, **k):
        res = lower(*a, **k)
        modules.append(res.module)
        return res
    registration.lowering.lower_jaxpr_to_triton_module = capture
    cuda = lambda f, *specs: export.export(jax.jit(f), platforms=["cuda"],
                                           disabled_checks=programs._disabled_checks(export))(*specs)
    n = 20  # the default robot's joints

    def tick(Jc, bc, JR, bR, g, Jr, br, xi):  # as the controller: the RAA call returns x + N ξ
        X, N = fused_levels.prioritized_levels([(Jc, bc, 1.0), (JR, bR, 1.0 - g)], gate_mode="blend",
                                               interpret=False)
        return fused_levels.prioritized_levels([(Jr, br, g, 1e-3)], X[:, 0], N, gate_mode="blend", interpret=False,
                                               xi=xi)
    cuda(jax.vmap(tick), *[jax.ShapeDtypeStruct((8, *s), jnp.float32)
                           for s in [(12, n), (12, 4), (6, n), (6, 4), (), (3, n), (3,), (n,)]])
    mj = model.load(DEFAULT_RUN_JOINTS)
    mx, idx, tables = model.put(mj), model.index(mj), dynamics.body_tables(mj)
    d = jax.tree.map(lambda x: jax.ShapeDtypeStruct((4, *jnp.shape(x)), jnp.asarray(x).dtype), mjx.make_data(mx))
    cuda(jax.vmap(lambda d: fused_centroidal.centroidal(mx, d, idx, tables, interpret=False).A_ang), d)
    c = jax.eval_shape(jax.vmap(lambda d: dynamics.centroidal(mx, d, idx, tables)), d)
    cuda(jax.vmap(lambda d, c: fused_mixed.feet_and_mixed(mx, d, idx, tables, c, interpret=False)[1].M_M), d, c)
    out.mkdir(parents=True, exist_ok=True)
    for name, m in zip(["levels_motion", "levels_raa", "centroidal", "mixed"], modules):
        (out / f"{name}.ttir").write_text(str(m))
        print(f"wrote {out / name}.ttir")


def compile_all(out: Path, warps: list[int]) -> None:
    import triton
    from triton.backends.compiler import GPUTarget

    ptxas = next(Path(triton.__file__).parent.rglob("bin/ptxas"))
    rows = []
    for ir in sorted(out.glob("*.ttir")):
        for w in warps:
            row = {"kernel": ir.stem, "num_warps": w, "triton": triton.__version__}
            try:
                k = triton.compile(str(ir), target=GPUTarget("cuda", 90, 32), options={"num_warps": w, "num_stages": 1})
            except Exception as e:  # noqa: BLE001  (report and go on)
                row["error"] = f"{type(e).__name__}: {e}"[:1000]
                rows.append(row)
                print(row)
                continue
            ptx = out / f"{ir.stem}_w{w}.ptx"
            ptx.write_text(k.asm["ptx"])
            r = subprocess.run([str(ptxas), "-v", "--gpu-name=sm_90a", str(ptx), "-o", str(ptx.with_suffix(".cubin"))],
                               capture_output=True, text=True)
            text = r.stdout + r.stderr
            grab = lambda pat: int(m.group(1)) if (m := re.search(pat, text)) else None
            row |= {"registers": grab(r"Used (\d+) registers"), "spill_stores_bytes": grab(r"(\d+) bytes spill stores"),
                    "spill_loads_bytes": grab(r"(\d+) bytes spill loads"), "shared_bytes": k.metadata.shared,
                    "fma_instructions": len(re.findall(r"\bfma\.rn\.f32", k.asm["ptx"])),
                    # every fp32 add / mul / fma (a reduction's adds and products are not FMAs)
                    "f32_arith_instructions": len(re.findall(r"\b(?:fma|mul|add|sub)\.(?:rn\.)?f32", k.asm["ptx"])),
                    "shuffles": len(re.findall(r"\bshfl\.", k.asm["ptx"]))}
            rows.append(row)
            print(f"{ir.stem:14s} {w} warps: {row['registers']} registers, spills {row['spill_stores_bytes']} / "
                  f"{row['spill_loads_bytes']} bytes, shared {row['shared_bytes']} B, {row['fma_instructions']} FMA, "
                  f"{row['f32_arith_instructions']} fp32 add/mul/fma, {row['shuffles']} shuffles")
    (out / "ptxas.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out / 'ptxas.json'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=["dump", "compile"])
    ap.add_argument("out", type=Path)
    ap.add_argument("--warps", type=int, nargs="+", default=[1, 2, 4])
    a = ap.parse_args()
    dump(a.out) if a.step == "dump" else compile_all(a.out, a.warps)


if __name__ == "__main__":
    main()
