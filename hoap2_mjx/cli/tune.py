"""`hoap2-mjx tune ...`: the tune subcommands (train, compare, rank, bench-grad), each a thin call
of `hoap2_mjx.jobs.tune` (imported lazily, so that `--help` stays fast)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from hoap2_mjx.cli.exits import config_error
from hoap2_mjx.outputs.json_io import write_json


class _DefaultCommandGroup(click.Group):
    """A group whose first argument may be left out: `tune CONFIG` = `tune train CONFIG`."""

    default_command = "train"

    def parse_args(self, ctx, args):
        if not args or (args[0] not in self.commands and args[0] not in ("-h", "--help")):
            args = [self.default_command, *args]
        return super().parse_args(ctx, args)


def _tune_jobs(run):
    """Run a tune job: a bad config is exit 2, an interrupt 130 (the checkpoint is kept)."""
    from hoap2_mjx.config import ConfigError

    try:
        return run()
    except (ConfigError, FileNotFoundError) as exc:
        config_error(exc)
    except KeyboardInterrupt:
        click.echo("interrupted; continue with --resume", err=True)
        sys.exit(130)


@click.group("tune", cls=_DefaultCommandGroup)
def tune_group() -> None:
    """Tune the gain schedule through the simulation (`tune CONFIG` = `tune train CONFIG`).

    CONFIG is a tune file (a TOML path or a packaged name: tune_default, tune_gpu).
    """


@tune_group.command("train")
@click.argument("config", default="tune_default")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/tune"), show_default=True)
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.npz.")
@click.option("--compare", "with_compare", is_flag=True,
              help="Then run the gradient-free baselines (CMA-ES, random) at the same budget.")
def tune_cmd(config: str, out_dir: Path, resume: bool, with_compare: bool) -> None:
    """Tune D_ω, the damping window and the post-impact gains by gradient descent."""
    from hoap2_mjx.jobs import tune

    log = lambda m: click.echo(m, err=True)

    def run():
        summary = tune.train(config, out_dir, resume=resume, log=log)
        if with_compare:
            tune.compare(config, out_dir, log=log)
        return summary

    summary = _tune_jobs(run)
    click.echo(json.dumps({k: v for k, v in summary.items() if not isinstance(v, (list, dict))},
                          indent=2, default=str))


@tune_group.command("compare")
@click.argument("config", default="tune_default")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/tune"), show_default=True,
              help="Results folder: race/<method>_s<seed>.json are kept and skipped on a rerun.")
@click.option("--factor-from", "factor_from", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A bench_grad.json (from `tune bench-grad`): its measured factor is recorded.")
def tune_compare_cmd(config: str, out_dir: Path, factor_from: Path | None) -> None:
    """The race: gradient, blend, CMA-ES, random search, CMA-ES + gradient at the same device
    seconds, selected on validation, judged once on test; compare.json/.md/.png (resumable)."""
    from hoap2_mjx.jobs import tune

    factor = json.loads(factor_from.read_text()).get("factor") if factor_from else None
    res = _tune_jobs(lambda: tune.compare(config, out_dir, measured_factor=factor,
                                          log=lambda m: click.echo(m, err=True)))
    for row in res["table"]:
        lo, hi = row["test_pooled_wilson95"]
        click.echo(f"{row['method']:>12}: test survival {row['test_mean']:.3f} over {row['seeds']} seeds "
                   f"(pooled 95 % {lo:.3f}-{hi:.3f}), {row['spent_s_mean']:.1f} device s")
    click.echo(f"wrote {out_dir / 'compare.json'}")


@tune_group.command("rank")
@click.argument("config", default="tune_default")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/tune_rank"), show_default=True)
@click.option("--schedules", type=int, default=256, show_default=True, help="Random schedules (base first).")
@click.option("--scenarios", type=int, default=8, show_default=True, help="The first N training scenarios.")
@click.option("--chunk", type=int, default=64, show_default=True, help="Schedules per compiled call.")
def tune_rank_cmd(config: str, out_dir: Path, schedules: int, scenarios: int, chunk: int) -> None:
    """Spearman rank agreement of the surrogate with binary survival, before/after the honest
    surrogate (held costs + fall penalty); rank.json and rank.png."""
    from hoap2_mjx.jobs import tune

    res = _tune_jobs(lambda: tune.rank_agreement(config, out_dir, schedules=schedules, scenarios=scenarios,
                                                 chunk=chunk, log=lambda m: click.echo(m, err=True)))
    for k, v in res["spearman"].items():
        click.echo(f"{k:>16}: rho {v['rho']:.3f} (95 % {v['ci95'][0]:.3f}-{v['ci95'][1]:.3f})")
    click.echo(f"wrote {out_dir / 'rank.json'}")


@tune_group.command("diagnose")
@click.argument("config", default="tune_default")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/tune_diagnose"), show_default=True)
@click.option("--points", type=click.IntRange(min=0), default=5, show_default=True,
              help="Random schedules of the tuning box (besides the start).")
@click.option("--no-start", is_flag=True, help="Leave out the config's start schedule.")
@click.option("--cases", type=click.IntRange(min=1), default=None, help="The first N training scenarios (default: all).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--blend", is_flag=True, help="Also the first/zeroth-order estimates and the blend weight (one more compile).")
def tune_diagnose_cmd(config: str, out_dir: Path, points: int, no_start: bool, cases: int | None,
                      seed: int, blend: bool) -> None:
    """Where the gradient goes wrong: per case, the derivative along the gradient of the loss
    truncated at growing horizons (impact, +20/50/100/200 ms, the fall, the end) beside the
    least-squares slope over ±0.3 in u; diagnose.json and diagnose.png."""
    from hoap2_mjx.jobs import tune

    res = _tune_jobs(lambda: tune.diagnose(config, out_dir, points=points, seed=seed, start=not no_start,
                                           cases=cases, blend=blend, log=lambda m: click.echo(m, err=True)))
    click.echo(f"consistent with the slope: {res['consistent_end']} of {len(res['points'])} points "
               f"(same sign: {res['same_sign_end']}); wrote {out_dir / 'diagnose.json'}")


@tune_group.command("bench-grad")
@click.argument("config", default="tune_default")
@click.option("--batch", type=int, default=None, help="Scenarios per step (default: train.batch).")
@click.option("--repeats", type=int, default=2, show_default=True)
@click.option("--full-tape", is_flag=True, help="Also time the step without the forward split (one more compile).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/tune"), show_default=True)
def tune_bench_grad_cmd(config: str, batch: int | None, repeats: int, full_tape: bool, out_dir: Path) -> None:
    """Time one gradient step (with the config's forward split) vs one forward call (the
    rollout-cost factor), on the card it names; bench_grad.json."""
    from hoap2_mjx.jobs import tune

    res = _tune_jobs(lambda: tune.bench_grad_step(config, batch=batch, repeats=repeats, log=click.echo,
                                                  full_tape=full_tape))
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "bench_grad.json", res)
    click.echo(f"wrote {out_dir / 'bench_grad.json'}")
