"""What a converted dataset holds, from its manifest: the text summary (`mf360 inspect`, and the
last lines of `mf360 convert` / `mf360 merge`) and its JSON form (`mf360 inspect --json`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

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


def summary_table(manifest: Mapping[str, Any], out_dir: Path | str) -> str:
    """Plain-text summary: options, channels, per-split counts, statistics, skipped frames.

    Args:
        manifest: the dataset's manifest (`load_manifest`).
        out_dir: the dataset's folder or URL, as the first line names it.
    """
    opts = {"height": "?", "width": "?", "fov_up_deg": "?", "fov_down_deg": "?", "rows": "?"}
    opts |= manifest["options"]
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
    beyond = (manifest.get("dropped_points") or {}).get("beyond_max_range", 0)
    if beyond:
        limit = manifest["options"].get("max_range_m")
        lines.append(f"dropped   {beyond} point(s) beyond the maximum range ({limit} m)")
    return "\n".join(lines)


def summary_json(
    manifest: Mapping[str, Any], out_dir: Path, damaged: list[str] | None = None
) -> dict[str, Any]:
    """The machine-readable form of `summary_table` (`mf360 inspect --json`), strict JSON.

    Keys: dataset, schema_version, mf360_version, complete, source_root, options (the convert
    options), tensors (column -> shape, dtype, as in the manifest), splits (name -> frames,
    shards, row_groups, bytes), stats (the manifest's normalisation statistics, or null),
    dropped_points, skipped (count, reasons: [{reason, count}]) and, when `damaged` is given
    (the lines of `verify_dataset`), verified (shards, damaged). A statistic that is not finite
    (an empty split's NaN) is None, so the dict dumps with `allow_nan=False`.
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
    summary = {
        "dataset": str(out_dir),
        "schema_version": manifest["schema_version"],
        "mf360_version": manifest.get("mf360_version"),
        "complete": bool(manifest.get("complete")),
        "source_root": manifest.get("source_root"),
        "options": manifest.get("options", {}),
        "tensors": manifest.get("tensors", {}),
        "splits": splits,
        "stats": manifest.get("stats"),
        "dropped_points": manifest.get("dropped_points", {}),
        "skipped": {
            "count": len(skipped),
            "reasons": [{"reason": r, "count": c} for r, c in skip_summary(skipped)],
        },
    }
    if damaged is not None:
        shards = sum(len(s["shards"]) for s in manifest["splits"].values())
        summary["verified"] = {"shards": shards, "damaged": damaged}
    return finite_json(summary)


def finite_json(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (recursively; tuples become lists).

    Strict JSON (jq, JavaScript) has no NaN or Infinity.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value
