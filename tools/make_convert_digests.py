"""Write tests/data/convert_digests_v1.json: sha256 of every tensor value of a small conversion.

The fixture pins the tensor bytes that `mf360 convert` writes for a small deterministic synthetic
world with the default options, in both camera modes (and the forward perspective camera
`image_00` in both modes), so a redesign of the data model can prove it keeps them
(tests/test_datamodel.py regenerates the world and the conversions and compares).

It was first written with the code of commit 8cddba9 (schema version 1), before the channel
registry. Rewritten for issue 20, because the perspective panorama no longer looks pixels up at
their own LiDAR point (the camera was built from the scan: `image_00_panorama` camera columns
changed, nothing else did; `label` digests added on the way), and again for synthetic generator
version 3 (the LiDAR's reflectivity apart from the camera's albedo, a clear-day atmosphere: every
scan and image of the world changed):

    PYTHONPATH=. python tools/make_convert_digests.py tests/data/convert_digests_v1.json

Only the tensor columns are pinned: the world's label files, the schema metadata, the tensor
encoding and the manifest may change between versions, the panorama and camera values (their
C-order little-endian bytes) must not.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

# The world and the conversions the fixture describes; the test reads them from the fixture.
WORLD = {"sequences": 1, "frames": 4, "image_size": 300, "seed": 0, "perspective": True}
CONVERSIONS = {
    "fisheye_crop": {"camera_mode": "crop"},
    "fisheye_panorama": {"camera_mode": "panorama"},
    "image_00_crop": {"camera_mode": "crop", "cameras": ["image_00"]},
    "image_00_panorama": {"camera_mode": "panorama", "cameras": ["image_00"]},
}


def tensor_digests(out_dir: Path) -> dict[str, dict[str, str]]:
    """{"SEQ:FRAME": {column: sha256 of the value's bytes}} of every row of every shard in `out_dir`."""
    import pyarrow.parquet as pq

    from mf360.shards.record import column_to_numpy, read_specs

    rows: dict[str, dict[str, str]] = {}
    for path in sorted(out_dir.glob("*/shard-*.parquet")):
        table = pq.read_table(path)
        # The values' C-order little-endian bytes, whichever tensor encoding holds them.
        tensors = {n: column_to_numpy(table[n], s) for n, s in read_specs(table.schema).items()}
        keys = zip(table["sequence"].to_pylist(), table["frame"].to_pylist(), strict=True)
        for i, (sequence, frame) in enumerate(keys):
            rows[f"{sequence}:{frame}"] = {
                name: hashlib.sha256(values[i].tobytes()).hexdigest()
                for name, values in tensors.items()
            }
    return rows


def make_world(root: Path, world: dict[str, Any]) -> Path:
    from mf360.synthetic.world import SynthConfig, generate_world

    generate_world(root, SynthConfig(workers=1, **world))
    return root


def convert(root: Path, out_dir: Path, options: dict[str, Any]) -> Path:
    from mf360.shards.convert import ConvertConfig, run_conversion

    opts = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
    run_conversion(ConvertConfig(root=root, out_dir=out_dir, workers=1, **opts))
    return out_dir


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the JSON file to write")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = make_world(Path(tmp) / "world", WORLD)
        conversions = {
            name: {
                "options": options,
                "rows": tensor_digests(convert(root, Path(tmp) / name, options)),
            }
            for name, options in CONVERSIONS.items()
        }
    from mf360 import __version__

    fixture = {
        "about": "sha256 of each tensor value per row; written by tools/make_convert_digests.py",
        "mf360_version": __version__,
        "synth_command": "mf360 synth W --sequences 1 --frames 4 --image-size 300 --seed 0 --perspective",
        "world": WORLD,
        "conversions": conversions,
    }
    args.out.write_text(json.dumps(fixture, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {args.out}: {sum(len(c['rows']) for c in conversions.values())} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
