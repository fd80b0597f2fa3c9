"""`mf360 merge OUT_DIR PART...`: join conversions of sequence partitions."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("out_dir", type=click.Path(path_type=Path, file_okay=False))
@click.argument(
    "parts", nargs=-1, required=True, type=click.Path(path_type=Path, file_okay=False, exists=True)
)
def command(out_dir: Path, parts: tuple[Path, ...]) -> None:
    """Join datasets converted with `mf360 convert --sequences ...` into OUT_DIR.

    Shards are hard-linked (or copied) and renumbered; checksums and statistics stay exact.

    \b
    Example (two machines, then one merge):
      mf360 convert /data/KITTI-360 part-a/ --sequences 0,2,3,4
      mf360 convert /data/KITTI-360 part-b/ --sequences 5,6,7,9,10,8,18
      mf360 merge shards/ part-a/ part-b/
    """
    from mf360.cli.inspect import summary_table
    from mf360.shards.manifest import ManifestError
    from mf360.shards.merge import MergeError, merge_datasets

    try:
        manifest = merge_datasets(list(parts), out_dir)
    except (MergeError, ManifestError) as err:
        raise click.ClickException(str(err)) from None
    click.echo(summary_table(manifest, out_dir))
