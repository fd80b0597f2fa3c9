"""`mf360 inspect SHARDS_DIR`: a summary of a converted dataset from its manifest (text or JSON).

The summary is `mf360.shards.summary`, the check of every byte `verify_dataset`.
"""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.options import ExistingPath


@click.command()
@click.argument("out_dir", metavar="SHARDS_DIR", type=ExistingPath(file_okay=False))
@click.option(
    "--verify",
    is_flag=True,
    help="Also read every byte of every shard and check it against the manifest (exit 1 if any differs).",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the summary as one JSON object (with --verify: a 'verified' entry) instead of text.",
)
def command(out_dir: Path, verify: bool, as_json: bool) -> None:
    """Print what a converted dataset holds (splits, shards, statistics, skipped frames).

    \b
    Examples:
      mf360 inspect shards/
      mf360 inspect shards/ --verify
      mf360 inspect shards/ --json | jq .splits.train.frames
    """
    import json

    from mf360.shards.manifest import ManifestError, load_manifest
    from mf360.shards.summary import summary_json, summary_table
    from mf360.shards.verified_shard import verify_dataset

    try:
        manifest = load_manifest(out_dir)
    except ManifestError as err:
        raise click.ClickException(str(err)) from None
    if not as_json:  # the table first: --verify reads every shard, which takes a while
        click.echo(summary_table(manifest, out_dir))
    problems = verify_dataset(manifest, out_dir) if verify else []
    if as_json:
        summary = summary_json(manifest, out_dir, problems if verify else None)
        click.echo(json.dumps(summary, indent=2, allow_nan=False))
    shards = sum(len(s["shards"]) for s in manifest["splits"].values())
    if problems:
        for line in problems:
            click.echo(f"DAMAGED  {line}", err=True)
        raise click.ClickException(f"{len(problems)} of {shards} shard(s) differ from the manifest")
    if verify and not as_json:
        click.echo(f"\nverified  all {shards} shard(s): every byte matches the manifest")
