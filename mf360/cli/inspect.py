"""`mf360 inspect SHARDS_DIR`: a summary of a converted dataset from its manifest (text or JSON)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click

from mf360.channels import CHANNELS, continuous
from mf360.cli.options import ExistingPath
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


def summary_json(manifest: Mapping[str, Any], out_dir: Path) -> dict[str, Any]:
    """The machine-readable form of `summary_table` (`mf360 inspect --json`).

    Keys: dataset, schema_version, mf360_version, complete, source_root, options (the convert
    options), tensors (column -> shape, dtype, as in the manifest), splits (name -> frames,
    shards, row_groups, bytes), stats (the manifest's normalisation statistics, or null),
    skipped (count, reasons: [{reason, count}]).
    """
    splits = {
        name: {
            "frames": info["frames"],
            "shards": len(info["shards"]),
            "row_groups": sum(s["row_groups"] for s in info["shards"]),
            "bytes": sum(s["bytes"] for s in info["shards"]),
        }
        for name, info in manifest["splits"].items()
    }
    skipped = manifest.get("skipped", [])
    return {
        "dataset": str(out_dir),
        "schema_version": manifest["schema_version"],
        "mf360_version": manifest.get("mf360_version"),
        "complete": bool(manifest.get("complete")),
        "source_root": manifest.get("source_root"),
        "options": manifest.get("options", {}),
        "tensors": manifest.get("tensors", {}),
        "splits": splits,
        "stats": manifest.get("stats"),
        "skipped": {
            "count": len(skipped),
            "reasons": [{"reason": r, "count": c} for r, c in skip_summary(skipped)],
        },
    }


def _finite(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (recursively)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def verify_dataset(manifest: Mapping[str, Any], out_dir: Path) -> list[str]:
    """Check every byte of every shard against the manifest; one line per damaged shard."""
    from mf360.shards.manifest import shard_paths
    from mf360.shards.verified_shard import IntegrityError, fix_hint, verify_shard_bytes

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

    try:
        manifest = load_manifest(out_dir)
    except ManifestError as err:
        raise click.ClickException(str(err)) from None
    summary = summary_json(manifest, out_dir) if as_json else None
    if summary is None:
        click.echo(summary_table(manifest, out_dir))
    problems: list[str] = []
    shards = sum(len(s["shards"]) for s in manifest["splits"].values())
    if verify:
        problems = verify_dataset(manifest, out_dir)
        if summary is not None:
            summary["verified"] = {"shards": shards, "damaged": problems}
    if summary is not None:
        # Strict JSON (jq, JavaScript): a statistic that is NaN (an empty split) becomes null.
        click.echo(json.dumps(_finite(summary), indent=2, allow_nan=False))
    if problems:
        for line in problems:
            click.echo(f"DAMAGED  {line}", err=True)
        raise click.ClickException(f"{len(problems)} of {shards} shard(s) differ from the manifest")
    if verify and summary is None:
        click.echo(f"\nverified  all {shards} shard(s): every byte matches the manifest")
