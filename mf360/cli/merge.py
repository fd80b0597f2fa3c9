"""`mf360 merge PART... --out OUT_DIR`: join conversions of sequence partitions."""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.conventions import OutPath, deprecation_note, out_option, staged_out, upload_out


@click.command()
@click.argument("parts", nargs=-1, required=True, type=OutPath())  # a URL part stays a str
@out_option("OUT_DIR for the joined dataset.")
def command(parts: tuple[Path | str, ...], out_dir: Path | str | None) -> None:
    """Join datasets converted with `mf360 convert --sequences ...` into OUT_DIR.

    Shards are hard-linked (or copied) and renumbered; checksums and statistics stay exact.

    \b
    Example (two machines, then one merge):
      mf360 convert /data/KITTI-360 --out part-a/ --sequences 0,2,3,4
      mf360 convert /data/KITTI-360 --out part-b/ --sequences 5,6,7,9,10,8,18
      mf360 merge part-a/ part-b/ --out shards/
    """
    from mf360.shards.fs import RemoteError, localize
    from mf360.shards.manifest import ManifestError
    from mf360.shards.merge import MergeError, merge_datasets
    from mf360.shards.summary import summary_table

    if out_dir is None:
        # The form of the last release: `mf360 merge OUT_DIR PART...`.
        if len(parts) < 2:
            raise click.UsageError("Missing option '--out'.")
        out_dir, parts = parts[0], parts[1:]
        deprecation_note(
            "`mf360 merge OUT_DIR PART...`",
            f"`mf360 merge {' '.join(map(str, parts))} --out {out_dir}`",
        )
    local_parts = []
    for part in parts:  # checked here, not by click: the old form's first argument is the output
        if isinstance(part, str):  # a part on object storage, staged into the local cache
            try:
                part = localize(part)
            except ManifestError as err:  # bad data, not bad usage: exit 1
                raise click.ClickException(str(err)) from None
            except RemoteError as err:
                raise click.BadParameter(str(err), param_hint="'PARTS...'") from None
        local_parts.append(part)
        if not part.is_dir():
            raise click.BadParameter(
                f"{part}: not found"
                if not part.exists()
                else f"{part}: is a file, not a directory",
                param_hint="'PARTS...'",
            )
    out_dir, out_url = staged_out(out_dir)
    try:
        manifest = merge_datasets(local_parts, out_dir)
    except (MergeError, ManifestError) as err:
        raise click.ClickException(str(err)) from None
    upload_out(out_dir, out_url)
    click.echo(summary_table(manifest, out_url or out_dir))
