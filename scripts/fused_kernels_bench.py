"""The fused kernels' stages of one control tick, XLA ops vs the Pallas kernel, batched (GPU).

Stages: levels, the priority levels in the controller's shapes (the default robot: 20 unknowns; contact
12 rows and swing 6 rows with 4 right-hand sides, then the RAA level's 3 rows continuing from
their (x, N)), random well-posed levels; centroidal, the centroidal stage, and mixed, the sole
frames and the mixed-coordinate EoM, on perturbed stand states of the default robot. `--batch` rollouts vmapped; `--reps` ticks of
each call in one compiled loop (the next tick's input depends on this tick's output, so nothing
is hoisted), best of `--repeats`; prints and writes ms per tick, their ratio, and the largest
difference between the two (relative to each output's largest entry). The kernels' warps per
program are swept (`--warps`; one warp spills registers), and the levels' smallest tile
(`--min-tiles`).

    python scripts/fused_kernels_bench.py --batch 8192 --batch 32768 --out out/fused_kernels.json
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mujoco import mjx

from hoap2_mjx.controller import fused_levels, tasks
from hoap2_mjx.plant import dynamics, fused_centroidal, fused_mixed, mixed, precision
from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
from hoap2_mjx.sim.engine import Engine


def inputs(B: int, n: int = 20, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.normal(size=(B, *s)), jnp.float32)
    return {"Jc": f(12, n), "bc": f(12, 4), "JR": f(6, n), "bR": f(6, 4), "Jr": f(3, n), "br": f(3),
            "g": jnp.asarray(rng.uniform(size=B), jnp.float32), "xi": f(n)}


def tick(levels_fn):
    """One rollout's levels as the controller's crb path calls them: the motion levels (x, N),
    then the RAA level from them, x + N ξ (levels_fn(levels, x, N, xi) returns it)."""
    def one(Jc, bc, JR, bR, Jr, br, g, xi):
        X, N = levels_fn([(Jc, bc, 1.0), (JR, bR, 1.0 - g)])
        return levels_fn([(Jr, br, g, 1e-3)], X[:, 0], N, xi)
    return jax.vmap(one)


def looped(levels_fn, reps: int):
    f = tick(levels_fn)

    @jax.jit
    def run(a):
        def body(_, c):
            Jc, acc = c
            dd = f(Jc, a["bc"], a["JR"], a["bR"], a["Jr"], a["br"], a["g"], a["xi"])
            return Jc + 1e-7 * dd[:, None, :], acc + dd[:, 0]
        return jax.lax.fori_loop(0, reps, body, (a["Jc"], jnp.zeros(a["g"].shape)))
    return run


@functools.lru_cache(maxsize=None)
def centroidal_states(B: int, seed: int = 0):
    """(engine, batched mjx.Data): B perturbed stand states of the default robot after mjx.forward."""
    eng = Engine.get(DEFAULT_RUN_JOINTS)  # the default robot, as bench runs it
    mx, idx = eng.mx, eng.idx
    rng = np.random.default_rng(seed)
    qpos = np.tile(idx.stand_qpos, (B, 1))
    qpos[:, 7:] += rng.normal(0, 0.1, (B, qpos.shape[1] - 7))
    qvel = rng.normal(0, 0.5, (B, mx.nv))
    fwd = jax.jit(jax.vmap(lambda q, v: mjx.forward(mx, mjx.make_data(mx).replace(qpos=q, qvel=v))))
    return eng, fwd(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))


def looped_centroidal(eng, fn, reps: int):
    mx, idx, tables = eng.mx, eng.idx, eng.tables

    @jax.jit
    def run(d):
        def body(_, c):
            qvel, acc = c
            cen = jax.vmap(lambda dd: fn(mx, dd, idx, tables))(d.replace(qvel=qvel))
            return qvel + 1e-7 * cen.l_C[:, :1], acc + cen.I_C[:, 0, 0] + cen.c_m[:, 0]
        return jax.lax.fori_loop(0, reps, body, (d.qvel, jnp.zeros(d.qvel.shape[0])))
    return run


def looped_mixed(eng, fn, reps: int):
    mx, idx, tables = eng.mx, eng.idx, eng.tables

    @jax.jit
    def run(d):
        c = jax.vmap(lambda dd: dynamics.centroidal(mx, dd, idx, tables))(d)

        def body(_, carry):
            qb, acc = carry
            ft, mm = jax.vmap(lambda dd, cc: fn(mx, dd, idx, tables, cc))(d.replace(qfrc_bias=qb), c)
            return qb + 1e-7 * mm.c_thetaC[:, :1], acc + mm.M_M[:, 6, 6] + mm.h[:, 0, 0] + ft.bias[:, 1, 0]
        return jax.lax.fori_loop(0, reps, body, (d.qfrc_bias, jnp.zeros(d.qvel.shape[0])))
    return run


def best_time(f, a, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(f(a))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t0)
    return first - best, best


def compare(stage: str, B: int, args, module, looped_fn, one_tick, data) -> dict:
    """One row: the XLA stage's ms per tick, then the fused kernel's at each warp count with its
    largest difference to the XLA stage (relative to each output's largest entry)."""
    ref = jax.tree.leaves(one_tick(False))
    c, t = best_time(looped_fn(False), data, args.repeats)
    row = {"stage": stage, "batch": B, "reps": args.reps, "xla_ms_per_tick": 1e3 * t / args.reps, "xla_compile_s": c}
    print(f"{stage}, batch {B}: xla {row['xla_ms_per_tick']:.4f} ms/tick (compile {c:.1f} s)", flush=True)
    saved = {k: getattr(module, k) for k in ("NUM_WARPS", "MIN_TILE") if hasattr(module, k)}
    tiles = args.min_tiles if module is fused_levels else [None]
    for w, tile in [(w, t) for t in tiles for w in args.warps]:
        module.NUM_WARPS = w
        if tile is not None:
            module.MIN_TILE = tile
        name = f"w{w}" + ("" if tile is None else f"_t{tile}")
        try:
            got = jax.tree.leaves(one_tick(True))
            diff = max(float(jnp.max(jnp.abs(g_ - r_)) / jnp.maximum(jnp.max(jnp.abs(r_)), 1e-6))
                       for g_, r_ in zip(got, ref))
            c, t = best_time(looped_fn(True), data, args.repeats)
            row |= {f"fused_{name}_ms_per_tick": 1e3 * t / args.reps, f"fused_{name}_compile_s": c,
                    f"fused_{name}_max_rel_diff": diff}
            print(f"  fused, {w} warps" + ("" if tile is None else f", tiles ≥ {tile}") +
                  f": {1e3 * t / args.reps:.4f} ms/tick (compile {c:.1f} s), "
                  f"xla / fused {row['xla_ms_per_tick'] / (1e3 * t / args.reps):.2f}, max rel diff {diff:.2e}",
                  flush=True)
        except Exception as exc:  # noqa: BLE001  (report and go on to the next setting)
            row[f"fused_{name}_error"] = f"{type(exc).__name__}: {exc}"[:2000]
            print(f"  fused, {name}: {row[f'fused_{name}_error'][:500]}", flush=True)
    for k, v in saved.items():  # the module's defaults again
        setattr(module, k, v)
    return row


class _Rows(list):
    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def append(self, row: dict) -> None:
        super().append(row)
        save(self.path, self)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, action="append", default=None)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warps", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--min-tiles", type=int, nargs="+", default=[16, 4],
                    help="the levels' smallest tile (fused_levels.MIN_TILE) to try")
    ap.add_argument("--out", type=Path, default=Path("out/fused_kernels.json"))
    ap.add_argument("--interpret", action="store_true", help="Pallas's interpreter (a CPU smoke run of this script)")
    ap.add_argument("--stage", choices=["levels", "centroidal", "mixed"], action="append", default=None)
    args = ap.parse_args()
    rows = _Rows(args.out)
    stages = args.stage or ["levels", "centroidal", "mixed"]
    for B in (args.batch or [8192]) if "levels" in stages else []:
        a = inputs(B)
        def levels(fused):
            if fused:
                return lambda lv, x=None, N=None, xi=None: fused_levels.prioritized_levels(
                    lv, x, N, gate_mode="blend", interpret=args.interpret, xi=xi)

            def xla(lv, x=None, N=None, xi=None):  # as the controller: x + N ξ after the levels
                xK, NK = tasks.prioritized_levels(lv, x, N, gate_mode="blend", solver="gauss_jordan")
                return (xK, NK) if xi is None else xK + precision.mm(NK, xi)
            return xla
        one_tick = lambda fused: tick(levels(fused))(a["Jc"], a["bc"], a["JR"], a["bR"], a["Jr"], a["br"], a["g"], a["xi"])
        rows.append(compare("levels", B, args, fused_levels, lambda fused: looped(levels(fused), args.reps),
                            one_tick, a))
    for B in (args.batch or [8192]) if "centroidal" in stages else []:
        eng, d = centroidal_states(B)
        stage = lambda fused: (
            (lambda m, dd, i, tb: fused_centroidal.centroidal(m, dd, i, tb, interpret=args.interpret))
            if fused else dynamics.centroidal)
        one_tick = lambda fused: jax.jit(jax.vmap(lambda dd: stage(fused)(eng.mx, dd, eng.idx, eng.tables)))(d)
        rows.append(compare("centroidal", B, args, fused_centroidal,
                            lambda fused: looped_centroidal(eng, stage(fused), args.reps), one_tick, d))
    for B in (args.batch or [8192]) if "mixed" in stages else []:
        eng, d = centroidal_states(B)
        c = jax.jit(jax.vmap(lambda dd: dynamics.centroidal(eng.mx, dd, eng.idx, eng.tables)))(d)

        def stage(fused):
            if fused:
                return lambda m, dd, i, tb, cc: fused_mixed.feet_and_mixed(m, dd, i, tb, cc, interpret=args.interpret)

            def xla(m, dd, i, tb, cc):
                ft = mixed.feet(m, dd, i, tb)
                return ft, mixed.mixed(m, dd, i, cc, ft)
            return xla
        one_tick = lambda fused: jax.jit(jax.vmap(lambda dd, cc: stage(fused)(eng.mx, dd, eng.idx, eng.tables, cc)))(d, c)
        rows.append(compare("mixed", B, args, fused_mixed, lambda fused: looped_mixed(eng, stage(fused), args.reps),
                            one_tick, d))
    save(args.out, rows)
    print(f"wrote {args.out}")


def save(path: Path, rows: list) -> None:
    """The rows so far (written after every row: a call cut short keeps what it measured)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"rows": rows, "device": str(jax.devices()[0]), "jax": jax.__version__}, indent=1))


if __name__ == "__main__":
    main()
