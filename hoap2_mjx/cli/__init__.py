"""`hoap2-mjx` command line: one thin subcommand per job (parse, validate, call the library).

    hoap2-mjx model [--out DIR]                  model facts and a stand snapshot
    hoap2-mjx simulate [CONFIG] [--out DIR]      one rollout: signals, metrics, paper figures
    hoap2-mjx sweep [SWEEP] [--out DIR]          survival-map sweep (resumable), then the maps
    hoap2-mjx plot DIR [--select axis=value]     maps of a finished sweep
    hoap2-mjx bench [--batch N] [--outputs O]    closed loop vs bare mjx.step throughput
    hoap2-mjx render DIR --select axis=value     re-run sweep cells and render a video
    hoap2-mjx tune [train] [CONFIG] [--out DIR]  gradient tuning of the schedule (resumable)
    hoap2-mjx tune compare CONFIG --out DIR      the race: every method at equal device seconds
    hoap2-mjx tune rank CONFIG --out DIR         surrogate vs survival rank agreement (before/after)
    hoap2-mjx tune bench-grad CONFIG             gradient-step cost, rollout-cost factor, memory
    hoap2-mjx fidelity [STUDY] [--out DIR]       each replica decision alone vs the paper's claims
    hoap2-mjx profile [--batch N] [--out DIR]    per-stage cost of one closed-loop tick (ablation)
    hoap2-mjx trace [--batch N] [--out DIR]      per-stage device time from a profiler trace

Exit codes: 0 ok; 2 usage error (click) or invalid config/sweep file (one-line message naming
the key); 3 rendering unavailable (the other outputs are still written; the message on stderr
says what to install); 130 interrupted (completed sweep chunks are kept: --resume).
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import click

# render first: it sets MUJOCO_GL before mujoco is imported. (The package's __init__ keeps
# mujoco.mjx's "Failed to import warp" message off the terminal.)
from hoap2_mjx.outputs import render  # noqa: I001  (first: sets MUJOCO_GL)
from hoap2_mjx.outputs.json_io import write_json
from hoap2_mjx.cli.exits import EXIT_BAD_INPUT, EXIT_RENDER_UNAVAILABLE, config_error  # noqa: F401
from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
from hoap2_mjx.plant import fused, model as model_lib

_LABELS = {
    "model": "model",
    "dof_total": "degrees of freedom (nv)",
    "actuated_hinges": "actuated hinges (nu)",
    "joints": "joint structure",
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
        lines.append(textwrap.fill(", ".join(pairs), 100, initial_indent=pad, subsequent_indent=pad,
                                   break_on_hyphens=False, break_long_words=False))  # a pair on one line
    return "\n".join(lines)


class _Group(click.Group):
    """The command group; a solver this backend cannot run, found when a command first traces
    the controller, ends the command with its one-line message and exit 2 (bad input)."""

    def invoke(self, ctx):
        from hoap2_mjx.controller.tasks import SolverUnavailable

        try:
            return super().invoke(ctx)
        except SolverUnavailable as exc:
            config_error(exc)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="hoap2-mjx")
def main() -> None:
    """HOAP-2 balance control after an unknown-obstacle impact, in MuJoCo MJX.

    Compiled functions are kept in a persistent cache (~/.cache/hoap2-mjx/jax; set
    HOAP2_MJX_CACHE to another folder, or to "off"), so a rerun of the same shapes skips the
    compile; its traced programs are kept under HOAP2_MJX_PROGRAMS_MAX_MB (1024).
    """
    from hoap2_mjx.sim.engine import enable_compilation_cache

    try:
        enable_compilation_cache()
    except ValueError as exc:  # a bad cache setting in the environment
        config_error(exc)


@main.command("model")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/model"), show_default=True, help="Output folder.")
@click.option("--width", type=click.IntRange(16, 1280), default=640, show_default=True,
              help="Snapshot width (px).")
@click.option("--height", type=click.IntRange(16, 960), default=480, show_default=True,
              help="Snapshot height (px).")
@click.option("--camera", type=click.Choice(["side", "front"]), default="side",
              show_default=True, help="MJCF camera of the snapshot.")
@click.option("--joints", type=click.Choice(list(model_lib.JOINT_STRUCTURES)), default=model_lib.DEFAULT_JOINTS,
              show_default=True, help="Joint structure (a run config's sim.joints): held 25 hinges or welded 20.")
def model_cmd(out_dir: Path, width: int, height: int, camera: str, joints: str) -> None:
    """Print the model summary; write OUT/summary.json and OUT/stand.png."""
    m = model_lib.load(joints)
    s = model_lib.summary(m)
    click.echo(format_summary(s))
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "summary.json", s)
    click.echo(f"wrote {out_dir / 'summary.json'}")
    try:
        png = render.snapshot(m, model_lib.index(m).stand_qpos, out_dir / "stand.png",
                              camera=camera, width=width, height=height)
    except render.RenderUnavailable as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_RENDER_UNAVAILABLE)
    click.echo(f"wrote {png}")


# ---------------------------------------------------------------- run commands
# Each is a thin @main.command over a library function; library imports are lazy so that
# `hoap2-mjx model` / `--help` stay fast.

def _load_or_exit(load, source: str):
    """load(source), or exit 2 with the one-line message of a bad or missing file."""
    from hoap2_mjx.config import ConfigError

    try:
        return load(source)
    except (ConfigError, FileNotFoundError) as exc:
        config_error(exc)


@main.command("simulate")
@click.argument("config", default="paper_obstacle")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default out/simulate/<config name>).")
@click.option("--compare/--no-compare", default=True, show_default=True,
              help="Also run the same config without the damper and overlay it in Fig. 2.")
@click.option("--video", is_flag=True, help="Also render an mp4 (GIF without imageio-ffmpeg).")
@click.option("--no-snapshots", is_flag=True, help="Skip the snapshot strip.")
def simulate_cmd(config: str, out_dir: Path | None, compare: bool, video: bool, no_snapshots: bool) -> None:
    """Run one rollout of CONFIG (a name in configs/ or a TOML path)."""
    from hoap2_mjx import config as config_lib
    from hoap2_mjx.jobs import simulate as sim_lib
    cfg = _load_or_exit(config_lib.load_config, config)
    out_dir = out_dir or Path("out/simulate") / cfg.name
    click.echo(f"simulating {cfg.name} ({cfg.duration} s) -> {out_dir}")
    s = sim_lib.simulate(cfg, out_dir, compare_undamped=compare, video=video,
                         snapshots=not no_snapshots, log=lambda m: click.echo(m, err=True))
    m = s["metrics"]
    click.echo(f"survived={bool(m['survived'])} cause={int(m['cause'])} t_td={float(m['t_td']):.3f} s "
               f"impact_speed={float(m['impact_speed']):.3f} m/s peak|l_C|={float(m['peak_lC']):.3f}")
    if "comparison" in s:
        n = s["comparison"]["no_damping"]
        click.echo(f"without damper: survived={bool(n['survived'])} peak|l_C|={float(n['peak_lC']):.3f}")
    click.echo(f"wrote {out_dir}/summary.json, signals.nc and {len(s['files'])} figures")


@main.command("sweep")
@click.argument("sweep_file", default="default")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default out/sweep/<sweep name>).")
@click.option("--resume", is_flag=True, help="Continue an interrupted sweep in OUT.")
@click.option("--no-plot", is_flag=True, help="Do not draw the maps at the end.")
@click.option("--outputs", type=click.Choice(["survival", "full"]), default="survival", show_default=True,
              help="Metrics per cell: survival (what the maps draw: survival, fall, touchdown, impact, "
                   "|l_C| peaks) or full (also torque saturation, CoP margin, costs, damper diagnostics; "
                   "a slower step).")
def sweep_cmd(sweep_file: str, out_dir: Path | None, resume: bool, no_plot: bool, outputs: str) -> None:
    """Run the survival-map sweep SWEEP_FILE (a name in sweeps/ or a TOML path)."""
    from hoap2_mjx import config as config_lib
    from hoap2_mjx.outputs import maps
    from hoap2_mjx.jobs import sweep
    sw = _load_or_exit(sweep.load_sweep, sweep_file)
    out_dir = out_dir or Path("out/sweep") / sw.name
    reps = f" x {sw.replicas} replicas" if sw.replicas > 1 else ""
    click.echo(f"sweep {sw.name}: {sw.n_rollouts} rollouts ({' x '.join(map(str, sw.shape))} cells{reps}) in "
               f"{sw.n_chunks} chunks of {sw.chunk_size} -> {out_dir}")
    try:
        path = sweep.run_sweep(sw, out_dir, resume=resume, log=lambda m: click.echo(m, err=True),
                               outputs=outputs)
    except config_lib.ConfigError as exc:
        config_error(exc)
    except KeyboardInterrupt:
        sys.exit(130)
    click.echo(f"wrote {path}")
    if not no_plot and len(sw.axes) >= 2:
        ds = sweep.open_results(out_dir)
        files = maps.survival_maps(ds, out_dir / "maps")
        click.echo(f"wrote {len(files)} map files in {out_dir / 'maps'}")
        for line in maps.summary_lines(maps.rate_summary(ds)):
            click.echo(line)


@main.command("fidelity")
@click.argument("study_file", default="fidelity")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default out/fidelity/<study name>).")
@click.option("--resume", is_flag=True, help="Continue an interrupted study in OUT.")
def fidelity_cmd(study_file: str, out_dir: Path | None, resume: bool) -> None:
    """Run the fidelity study STUDY_FILE (a name in sweeps/ or a TOML path): the paper's claims
    at its point and on the 0.02 m row, with each replica decision changed alone."""
    from hoap2_mjx import config as config_lib
    from hoap2_mjx.jobs import fidelity
    st = _load_or_exit(fidelity.load_study, study_file)
    out_dir = out_dir or Path("out/fidelity") / st.name
    n = len(fidelity.cells(st, st.variants[0]))
    click.echo(f"fidelity {st.name}: {len(st.variants)} variants x {n} rollouts -> {out_dir}")
    try:
        fidelity.run_study(st, out_dir, resume=resume, log=click.echo)
    except config_lib.ConfigError as exc:
        config_error(exc)
    except KeyboardInterrupt:
        sys.exit(130)
    click.echo(f"wrote {out_dir / 'fidelity.md'} and fidelity.json")


@main.command("plot")
@click.argument("sweep_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--x", "x_axis", default=None, help="Axis on the horizontal (default: first axis).")
@click.option("--y", "y_axis", default=None, help="Axis on the vertical (default: second axis).")
@click.option("--select", multiple=True, help="Fix an axis: axis=value (repeatable).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default SWEEP_DIR/maps).")
def plot_cmd(sweep_dir: Path, x_axis, y_axis, select, out_dir) -> None:
    """Draw survival / difference / time-to-fall / peak-|l_C| maps of a finished sweep."""
    from hoap2_mjx.outputs import maps
    from hoap2_mjx.jobs import sweep
    if not (sweep_dir / "results.nc").exists():
        config_error(f"{sweep_dir}: no results.nc (sweep not finished? run `hoap2-mjx sweep ... --resume`)")
    try:
        ds, sel = sweep.open_results(sweep_dir), maps.parse_select(select)
        files = maps.survival_maps(ds, out_dir or sweep_dir / "maps", x_axis, y_axis, sel)
    except (ValueError, KeyError) as exc:
        config_error(exc)
    for f in files:
        click.echo(f"wrote {f}")
    for line in maps.summary_lines(maps.rate_summary(ds, sel)):
        click.echo(line)


@main.command("render")
@click.argument("sweep_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--select", multiple=True, help="axis=value for every sweep axis; leave out "
              "'schedule' to render all schedules side by side (repeatable).")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Video file (default SWEEP_DIR/render.mp4; GIF if no ffmpeg).")
@click.option("--camera", type=click.Choice(["side", "front"]), default="side", show_default=True)
def render_cmd(sweep_dir: Path, select, out_path, camera) -> None:
    """Re-run cells of a finished sweep from their scenario and render them to mp4 / GIF."""
    from hoap2_mjx.outputs import maps
    from hoap2_mjx.jobs import replay
    try:
        sel = maps.parse_select(select)
        path = replay.render_cells(sweep_dir, sel, out_path or sweep_dir / "render.mp4", camera=camera,
                                   log=click.echo)
    except ValueError as exc:
        config_error(exc)
    except render.RenderUnavailable as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_RENDER_UNAVAILABLE)
    click.echo(f"wrote {path}")


# the benchmarks' joint structure: the run default unless asked
_joints_option = click.option(
    "--joints", type=click.Choice(list(model_lib.JOINT_STRUCTURES)), default=DEFAULT_RUN_JOINTS,
    show_default=True, help="Joint structure (sim.joints): the authors' 20 joints or the MJCF's 25.")


# the fused GPU kernels (options.priority_kernel, centroidal_kernel, mixed_kernel, cholesky_kernel), for bench and trace
_KERNEL_HELP = " \"auto\": fused in a process with one GPU of compute capability >= 9.0, else XLA (plant.fused.chosen)."


def _kernel_options(f):
    choice = dict(type=click.Choice(list(fused.KERNEL_CHOICES)), default="auto", show_default=True)
    f = click.option("--cholesky-kernel", **choice,
                     help="The closed loop's physics SPD solves (M⁻¹, the Newton direction) by MJX's "
                          "cho_factor / cho_solve, or one fused Pallas kernel per rollout on a GPU "
                          "(options.cholesky_kernel; the bare step keeps MJX's)." + _KERNEL_HELP)(f)
    f = click.option("--mixed-kernel", **choice,
                     help="The sole frames and the mixed-coordinate EoM as XLA ops, or one fused Pallas kernel "
                          "per rollout on a GPU (options.mixed_kernel)." + _KERNEL_HELP)(f)
    f = click.option("--centroidal-kernel", **choice,
                     help="The centroidal quantities as XLA ops, or one fused Pallas kernel per rollout on a "
                          "GPU (options.centroidal_kernel)." + _KERNEL_HELP)(f)
    return click.option("--priority-kernel", **choice,
                        help="The priority levels as XLA ops, or one fused Pallas kernel per call on a GPU "
                             "(options.priority_kernel)." + _KERNEL_HELP)(f)


@main.command("bench")
@click.option("--batch", "batches", type=click.IntRange(min=1), multiple=True, default=(64,), show_default=True,
              help="Batch sizes (repeatable), e.g. --batch 1024 --batch 8192.")
@click.option("--steps", type=click.IntRange(min=1), default=200, show_default=True, help="Steps per timed call.")
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True,
              help="Timed rounds (bare and closed loops in turn; best of each).")
@click.option("--solver", type=click.Choice(["gauss_jordan", "unrolled", "xla"]), default="gauss_jordan", show_default=True,
              help="Cholesky of the controller's small solves (options.solver).")
@click.option("--priority", type=click.Choice(["hierarchical", "stacked"]), default="hierarchical",
              show_default=True, help="Task priority (options.priority).")
@_kernel_options
@click.option("--outputs", "outputs", type=click.Choice(["full", "survival"]), multiple=True,
              default=("full",), show_default=True,
              help="Rollout outputs to time (repeatable), each beside the same bare step: "
                   "--outputs full --outputs survival.")
@_joints_option
@click.option("--iterations", type=click.IntRange(min=1), default=None,
              help="Newton iterations of the constraint solve, bare and closed loop alike (default: the rollouts').")
@click.option("--solve-loop", type=click.Choice(["scan", "while"]), default="while", show_default=True,
              help="The closed loop's solver iterations: MJX's while loop (forward runs, sweeps) or the "
                   "scan that reverse mode needs (tuning's gradient).")
@click.option("--bare-loop", type=click.Choice(["scan", "while"]), default="while", show_default=True,
              help="The bare step's solver iterations: mjx.step's while loop, or the closed loop's scan.")
@click.option("--bare-cholesky-kernel", type=click.Choice(list(fused.KERNEL_CHOICES)), default="xla",
              show_default=True,
              help="The bare step's SPD solves: \"xla\" is mjx.step itself; \"auto\" / \"fused\" the closed loop's "
                   "physics with its fused solves (what the controller costs on top of the physics it runs).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/bench"), show_default=True)
def bench_cmd(batches, steps, repeats, solver, priority, priority_kernel, centroidal_kernel, mixed_kernel,
              cholesky_kernel, outputs, joints, iterations, solve_loop, bare_loop, bare_cholesky_kernel,
              out_dir) -> None:
    """Closed-loop steps/s vs bare mjx.step of the same model, compile time, peak memory."""
    from hoap2_mjx.jobs import bench
    from hoap2_mjx.controller.params import ControllerOptions

    res = bench.run_bench(batches, steps, repeats, log=click.echo,
                          opts=ControllerOptions(solver=solver, priority=priority, priority_kernel=priority_kernel,
                                                 centroidal_kernel=centroidal_kernel, mixed_kernel=mixed_kernel,
                                                 cholesky_kernel=cholesky_kernel),
                          outputs=outputs,
                          joints=joints, solve_loop=solve_loop, bare_loop=bare_loop,
                          bare_cholesky_kernel=bare_cholesky_kernel,
                          **({"iterations": iterations} if iterations else {}))
    _save_result(res, out_dir / "bench.json")


def _save_result(res: dict, path: Path) -> None:
    """A benchmark's result as JSON at `path`, echoing the device it ran on and the file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, res)
    device = res.get("provenance", {}).get("device")
    click.echo(f"device {device}; wrote {path}" if device else f"wrote {path}")


@main.command("trace")
@click.option("--batch", type=click.IntRange(min=1), default=8192, show_default=True, help="Rollouts per traced call.")
@click.option("--steps", type=click.IntRange(min=1), default=50, show_default=True, help="Steps per traced call.")
@click.option("--grad-batch", type=int, default=0, show_default=True,
              help="> 0: also trace one reverse pass of a schedule gradient over this many rollouts.")
@click.option("--grad-steps", type=int, default=50, show_default=True)
@click.option("--outputs", type=click.Choice(["survival", "full"]), default="survival", show_default=True,
              help="Rollout outputs of the traced forward rollout (survival: what sweeps run).")
@_joints_option
@click.option("--bare", is_flag=True, help="Also trace the bare mjx.step (bench's) at the same batch and steps.")
@_kernel_options
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/trace"), show_default=True)
def trace_cmd(batch, steps, grad_batch, grad_steps, outputs, joints, bare, priority_kernel, centroidal_kernel,
              mixed_kernel, cholesky_kernel, out_dir) -> None:
    """Device time per stage of a closed-loop step from a profiler trace; gpu_trace.json."""
    from hoap2_mjx import xla_flags
    from hoap2_mjx.jobs import gpu_trace

    if not xla_flags.without_command_buffers() and xla_flags.NO_COMMAND_BUFFERS not in xla_flags.in_force():
        click.echo("note: GPU command buffers stay on (XLA_FLAGS sets them, or JAX already started): "
                   "kernels inside them are charged to 'other'", err=True)

    from hoap2_mjx.controller.params import ControllerOptions

    res = gpu_trace.run_trace(batch, steps, opts=ControllerOptions(priority_kernel=priority_kernel,
                                                                     centroidal_kernel=centroidal_kernel,
                                                                     mixed_kernel=mixed_kernel,
                                                                     cholesky_kernel=cholesky_kernel),
                              grad_batch=grad_batch, grad_steps=grad_steps,
                              outputs=outputs, joints=joints, bare=bare, log=click.echo)
    _save_result(res, out_dir / "gpu_trace.json")


@main.command("profile")
@click.option("--batch", type=int, default=8192, show_default=True, help="Ticks per timed call.")
@click.option("--repeats", type=int, default=5, show_default=True, help="Timed calls (best of).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/profile"), show_default=True)
def profile_cmd(batch, repeats, out_dir) -> None:
    """Per-stage cost of one closed-loop tick by ablation, vs bare mjx.step; stage_profile.json."""
    from hoap2_mjx.jobs import stage_profile

    res = stage_profile.run_profile(batch, repeats, log=click.echo)
    _save_result(res, out_dir / "stage_profile.json")


# the tune subcommands (their own module)
from hoap2_mjx.cli.tune import tune_group  # noqa: E402

main.add_command(tune_group)
