"""`mf360 demo`: the street-split experiment of issue 20 on the embedded synthetic world.

The stages, plans, pictures and fine-tuning stage are `mf360.demo` (`run_demo`); here each stage's
mf360 command runs in-process and the result is printed as one table.
"""

from __future__ import annotations

import os
import shlex
import time
from pathlib import Path

import click

from mf360.cli.options import quiet_option, threads_option


def run_stage(stage: str, args: list[str]) -> float:
    """Run one mf360 command in-process (same progress bars and errors as on the command line)."""
    from mf360.cli import main

    heading(f"{stage}: mf360 {shlex.join(args)}")  # quoted: the line can be pasted into a shell
    start = time.perf_counter()
    main.main(args=args, prog_name="mf360", standalone_mode=False)
    return time.perf_counter() - start


def heading(text: str) -> None:
    """A stage's title, bold, after a blank line."""
    click.secho(f"\n== {text}", bold=True)


@click.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    help="Folder for the world, shards, runs and PNGs.  [default: demo/, or demo-quick/ with --quick]",
)
@click.option(
    "--quick",
    is_flag=True,
    help="A smaller world, one training seed and a short training (for CI; too short to learn anything).",
)
@click.option(
    "--workers",
    default=os.cpu_count() or 1,
    show_default="all cores",
    help="Processes for synth and convert, and trainings at once.",
)
@threads_option()
@quiet_option()
def command(
    out_dir: Path | None, quick: bool, workers: int, threads: int | None, quiet: bool
) -> None:
    """Synthesise streets, split them, train fusion and LiDAR-only models per seed, evaluate, draw.

    Every stage can be rerun on its own with the command it prints. Rerunning the demo keeps the
    world and the shards when they are complete and trains afresh. `python tools/ablate.py`
    runs the same protocol for the variants of docs/benchmarks.md.

    \b
    Examples:
      mf360 demo
      mf360 demo --quick --out /tmp/demo --quiet
    """
    import dataclasses

    from mf360.demo import FINETUNE_FULL, FINETUNE_QUICK, FULL, MODEL, QUICK, run_demo
    from mf360.train.experiment import ExperimentError, result_table
    from mf360.viz.curves import MetricsCsvError

    # The trainings and evaluations run `workers` at a time, one torch thread each (the bytes do
    # not depend on it: every run has a fixed thread count).
    plan = dataclasses.replace(
        QUICK if quick else FULL, threads=threads, jobs=max(1, workers), quiet=quiet
    )
    out_dir = out_dir or Path("demo-quick" if quick else "demo")
    finetune = FINETUNE_QUICK if quick else FINETUNE_FULL
    try:
        done = run_demo(plan, finetune, out_dir, workers, run_stage, heading)
    except (MetricsCsvError, ExperimentError) as err:
        raise click.ClickException(str(err)) from None
    png = out_dir / "png"
    heading("done")
    click.echo("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in done.times_s.items()))
    click.echo(f"table (JSON, over training seeds): {out_dir / 'eval.json'}")
    click.echo(f"per training seed:   {out_dir / MODEL.name}/seed-*/{{fusion,lidar-only,eval}}/")
    click.echo(f"pictures:            {png}/  ({len(list(png.glob('*.png')))} PNG files: {', '.join(p.name for p in done.pictures)}, ...)")  # fmt: skip
    click.echo("\n" + result_table(done.report))
    if done.finetune_table is not None:
        click.echo("\nsegmentation after fine-tuning:\n" + done.finetune_table)
