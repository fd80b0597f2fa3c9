"""`mf360 inspect OUT_DIR`: a summary of a converted dataset from its manifest."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click

from mf360.channels import CHANNELS, continuous
from mf360.shards.manifest import as_manifest, skip_summary


def _channel_line(name: str) -> str:
    decl = CHANNELS[name]
    unit = f" [{decl.unit}]" if decl.unit not in ("", "1") else ""
    kind = "" if decl.model_input else f" ({decl.kind})"
    return f"{name}{unit}{kind}"


def _camera_line(manifest: Mapping[str, Any]) -> str:
    typed = as_manifest(manifest)
    if not typed.has_camera:
        return "camera    none (LiDAR-only shards)"
    shape = " x ".join(map(str, typed.specs["camera"].shape))
    names = f" from {', '.join(typed.cameras)}" if typed.cameras else ""
    return f"camera    {typed.options['camera_mode']}, {shape} uint8 RGB{names}"


def summary_table(manifest: Mapping[str, Any], out_dir: Path) -> str:
    """Plain-text summary: options, channels, per-split counts, statistics, skipped frames."""
    opts = manifest["options"]
    channels = as_manifest(manifest).channels
    lines = [
        f"dataset   {out_dir}  (schema v{manifest['schema_version']}, mf360 {manifest['mf360_version']}"
        f"{'' if manifest.get('complete') else ', INCOMPLETE: run the same convert command again'})",
        f"source    {manifest['source_root']}",
        f"panorama  {opts['height']} x {opts['width']}, fov {opts['fov_up_deg']} .. {opts['fov_down_deg']} deg, rows by {opts['rows']}",
        f"channels  {', '.join(_channel_line(n) for n in channels if n in CHANNELS)}",
        _camera_line(manifest),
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
    try:
        stats = manifest["stats"]
        for name in continuous(n for n in channels if n in CHANNELS):
            st = stats[name]
            lines.append(f"{name:<10} {st['mean']:>10.4f} {st['std']:>10.4f}")
        if "camera" in stats:
            cam = stats["camera"]
            lines.append(
                f"{'camera':<10} {' '.join(f'{m:.1f}' for m in cam['mean']):>10}  std {' '.join(f'{s:.1f}' for s in cam['std'])}"
            )
    except (KeyError, TypeError, ValueError):
        lines.append("(no usable 'stats' block: convert again)")
    skipped = manifest.get("skipped", [])
    lines += ["", f"skipped   {len(skipped)} frame(s)"]
    for reason, count in skip_summary(skipped):
        lines.append(f"  {count:>5} x {reason}")
    return "\n".join(lines)


def verify_dataset(manifest: Mapping[str, Any], out_dir: Path) -> list[str]:
    """Check every byte of every shard against the manifest; one line per damaged shard."""
    from mf360.shards.integrity import IntegrityError, fix_hint, verify_shard_bytes
    from mf360.shards.manifest import shard_paths

    hint = fix_hint(out_dir, manifest)
    problems = []
    for split in manifest["splits"]:
        entries = manifest["splits"][split]["shards"]
        for path, entry in zip(shard_paths(out_dir, manifest, split), entries, strict=True):
            try:
                verify_shard_bytes(path, entry, hint)
            except IntegrityError as err:
                problems.append(str(err))
    return problems


@click.command()
@click.argument("out_dir", type=click.Path(path_type=Path, file_okay=False, exists=True))
@click.option(
    "--verify",
    is_flag=True,
    help="Also read every byte of every shard and check it against the manifest (exit 1 if any differs).",
)
def command(out_dir: Path, verify: bool) -> None:
    """Print what a converted dataset holds (splits, shards, statistics, skipped frames).

    \b
    Examples:
      mf360 inspect shards/
      mf360 inspect shards/ --verify
    """
    from mf360.shards.manifest import ManifestError, load_manifest

    try:
        manifest = load_manifest(out_dir)
    except ManifestError as err:
        raise click.ClickException(str(err)) from None
    click.echo(summary_table(manifest, out_dir))
    if verify:
        problems = verify_dataset(manifest, out_dir)
        shards = sum(len(s["shards"]) for s in manifest["splits"].values())
        if problems:
            for line in problems:
                click.echo(f"DAMAGED  {line}", err=True)
            raise click.ClickException(
                f"{len(problems)} of {shards} shard(s) differ from the manifest"
            )
        click.echo(f"\nverified  all {shards} shard(s): every byte matches the manifest")
