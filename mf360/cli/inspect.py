"""`mf360 inspect OUT_DIR`: a summary of a converted dataset from its manifest."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any

import click


def summary_table(manifest: dict[str, Any], out_dir: Path) -> str:
    """Plain-text summary: options, per-split counts, statistics, skipped frames."""
    opts = manifest["options"]
    lines = [
        f"dataset   {out_dir}  (schema v{manifest['schema_version']}, mf360 {manifest['mf360_version']}"
        f"{'' if manifest.get('complete') else ', INCOMPLETE: run the same convert command again'})",
        f"source    {manifest['source_root']}",
        f"panorama  {opts['height']} x {opts['width']}, fov {opts['fov_up_deg']} .. {opts['fov_down_deg']} deg, rows by {opts['rows']}",
        f"camera    {opts['camera_mode']}, {' x '.join(map(str, manifest['tensors']['camera']['shape']))} uint8 RGB",
        "",
        f"{'split':<6} {'frames':>7} {'shards':>7} {'row groups':>11} {'MB':>9}",
    ]
    for split, info in manifest["splits"].items():
        shards = info["shards"]
        size_mb = sum(s["bytes"] for s in shards) / 1e6
        lines.append(
            f"{split:<6} {info['frames']:>7} {len(shards):>7} {sum(s['row_groups'] for s in shards):>11} {size_mb:>9.1f}"
        )
    lines += ["", f"{'channel':<10} {'mean':>10} {'std':>10}   (train split, valid pixels)"]
    for name in ("range_m", "intensity", "height_m"):
        st = manifest["stats"][name]
        lines.append(f"{name:<10} {st['mean']:>10.4f} {st['std']:>10.4f}")
    cam = manifest["stats"]["camera"]
    lines.append(
        f"{'camera':<10} {' '.join(f'{m:.1f}' for m in cam['mean']):>10}  std {' '.join(f'{s:.1f}' for s in cam['std'])}"
    )
    skipped = manifest["skipped"]
    lines += ["", f"skipped   {len(skipped)} frame(s)"]
    for reason, count in Counter(_reason_kind(s["reason"]) for s in skipped).most_common(5):
        lines.append(f"  {count:>5} x {reason}")
    return "\n".join(lines)


def _reason_kind(reason: str) -> str:
    # "path: what went wrong" -> "what went wrong", so equal problems group together; frame-specific
    # details (paths inside the message, line numbers) are cut off too.
    head, sep, rest = reason.partition(": ")
    text = rest if sep and "/" in head else reason
    return re.sub(r"\S*/\S*|\(line \d+\)", "...", text)[:80]


@click.command()
@click.argument("out_dir", type=click.Path(path_type=Path, file_okay=False, exists=True))
def command(out_dir: Path) -> None:
    """Print what a converted dataset holds (splits, shards, statistics, skipped frames).

    \b
    Example:
      mf360 inspect shards/
    """
    from mf360.shards.manifest import ManifestError, read_manifest

    try:
        manifest = read_manifest(out_dir)
    except ManifestError as err:
        raise click.ClickException(str(err)) from None
    click.echo(summary_table(manifest, out_dir))
