"""`hoap2-mjx` command line: one thin subcommand per job (parse, validate, call the library).

    hoap2-mjx model [--out DIR]     model facts (table + summary.json) and a stand snapshot

Exit codes: 0 ok; 2 usage error (click); 3 rendering unavailable (the other outputs are
still written; the message on stderr says what to install).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import textwrap
from pathlib import Path

import click

# render first: it sets MUJOCO_GL before mujoco is imported.
# mujoco.mjx prints "Failed to import warp" to stdout on import when warp-lang is absent (the
# optional Warp backend); keep stdout for the command's own output.
with contextlib.redirect_stdout(io.StringIO()):
    from hoap2_mjx import render  # noqa: I001  (first: sets MUJOCO_GL)
    from hoap2_mjx import model as model_lib

EXIT_RENDER_UNAVAILABLE = 3

_LABELS = {
    "model": "model",
    "dof_total": "degrees of freedom (nv)",
    "actuated_hinges": "actuated hinges (nu)",
    "free_base": "free-floating base",
    "total_mass_kg": "total mass (kg)",
    "com_height_stand_m": "CoM height, stand (m)",
    "sole_support_rectangle_m": "sole support rectangle x, y (m)",
    "sole_spheres_per_foot": "sole spheres per foot",
    "timestep_s": "time step (s)",
    "solver": "solver",
    "armature_kg_m2": "hinge armature (kg m^2)",
    "torque_limit_Nm": "torque limit (N m)",
    "n_contact_pairs": "contact pairs",
}


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(f"{k} {_fmt(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return " x ".join(_fmt(v) for v in value)
    return str(value)


def format_summary(s: dict) -> str:
    """The summary dict as a two-column text table (contact pairs listed under it)."""
    rows = [(_LABELS.get(k, k), _fmt(v)) for k, v in s.items() if k != "contact_pairs"]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    pairs = s.get("contact_pairs", [])
    if pairs:
        pad = " " * (width + 2)
        lines.append(textwrap.fill(", ".join(pairs), 100, initial_indent=pad,
                                   subsequent_indent=pad))
    return "\n".join(lines)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="hoap2-mjx")
def main() -> None:
    """HOAP-2 balance control after an unknown-obstacle impact, in MuJoCo MJX."""


@main.command("model")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/model"), show_default=True, help="Output folder.")
@click.option("--width", type=click.IntRange(16, 1280), default=640, show_default=True,
              help="Snapshot width (px).")
@click.option("--height", type=click.IntRange(16, 960), default=480, show_default=True,
              help="Snapshot height (px).")
@click.option("--camera", type=click.Choice(["side", "front"]), default="side",
              show_default=True, help="MJCF camera of the snapshot.")
def model_cmd(out_dir: Path, width: int, height: int, camera: str) -> None:
    """Print the model summary; write OUT/summary.json and OUT/stand.png."""
    m = model_lib.load()
    s = model_lib.summary(m)
    click.echo(format_summary(s))
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    click.echo(f"wrote {out_dir / 'summary.json'}")
    try:
        png = render.snapshot(m, model_lib.index(m).stand_qpos, out_dir / "stand.png",
                              camera=camera, width=width, height=height)
    except render.RenderUnavailable as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_RENDER_UNAVAILABLE)
    click.echo(f"wrote {png}")


# Further subcommands (simulate, sweep, plot, tune, bench, render) are registered here, each
# as a thin @main.command over a library function.


if __name__ == "__main__":
    main()
