"""Two finished sweeps of the same cells, cell by cell: how many outcomes differ?

    python scripts/compare_sweeps.py out/gpu_map_bodies out/gpu_map_bodies_xla [--json OUT]

For sweeps that differ only in how they compute (e.g. gpu_map_bodies and gpu_map_bodies_xla on
one GPU: the fused GPU kernels, the default there, against the XLA stages), per schedule: the survival rate of each, the
cells whose survival differs (and which way), and the largest differences of the touchdown time
and impact speed. Rounding differences grow after contact, so a cell near a boundary may end
differently; the rates and the count say whether that is all. Host side.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hoap2_mjx.jobs import sweep


def compare(a_dir: Path, b_dir: Path) -> dict:
    a, b = sweep.open_results(a_dir), sweep.open_results(b_dir)
    if a["survived"].shape != b["survived"].shape:
        raise SystemExit(f"the sweeps hold different cells: {dict(a['survived'].sizes)} vs {dict(b['survived'].sizes)}")
    out = {"a": str(a_dir), "b": str(b_dir), "schedules": {}}
    for s in a["schedule"].values:
        sa, sb = a.sel(schedule=s), b.sel(schedule=s)
        ka, kb = np.asarray(sa["survived"], bool), np.asarray(sb["survived"], bool)
        row = {"cells": int(ka.size), "survival_a": float(ka.mean()), "survival_b": float(kb.mean()),
               "differ": int((ka != kb).sum()), "survive_only_in_a": int((ka & ~kb).sum()),
               "survive_only_in_b": int((~ka & kb).sum())}
        for k in ("t_td", "impact_speed"):
            if k in sa and k in sb:
                x, y = np.asarray(sa[k], float), np.asarray(sb[k], float)
                fin = np.isfinite(x) & np.isfinite(y)
                row[f"max_abs_diff_{k}"] = float(np.abs(x[fin] - y[fin]).max()) if fin.any() else None
        out["schedules"][str(s)] = row
        print(f"{s}: survival {row['survival_a']:.4f} vs {row['survival_b']:.4f}; {row['differ']} of {row['cells']} "
              f"cells differ ({row['survive_only_in_a']} survive only in a, {row['survive_only_in_b']} only in b); "
              + ", ".join(f"max |Δ{k}| {row.get(f'max_abs_diff_{k}')}" for k in ("t_td", "impact_speed")))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    res = compare(args.a, args.b)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
