"""Record the sha256 of every file of a small synthetic world: tests/data/synth_digests_v1.json.

The fixture pins the synthetic world's bytes (scans, images, poses, timestamps, calibration,
debug arrays) so that a change meant to add something (e.g. label files) can be shown not to
change anything that was there. `tests/synthetic/test_synthetic.py` regenerates the same world and compares.

PNG bytes depend on the libpng / zlib that OpenCV was built with, so PNGs also get the digest of
their decoded pixels (`pixels_sha256`), which any OpenCV gives alike; `opencv` records the version
the file digests were made with.

    python tools/synth_digests.py tests/data/synth_digests_v1.json

Recorded again for generator version 3 (issue 20): the LiDAR reads a reflectivity drawn apart from
the camera's albedo, and the haze is a clear day's, so scans and images changed on purpose.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

import cv2

from mf360.synthetic.world import SynthConfig, generate_world

# Two sequences (one train, one test) x 2 frames, tiny images, every optional output on.
CONFIG = SynthConfig(
    sequences=2, frames=2, image_size=64, seed=5, debug=True, perspective=True, workers=1
)


def world_digests(root: Path) -> dict[str, dict[str, str]]:
    """{relative path: {"sha256": file digest[, "pixels_sha256": decoded RGB digest for a PNG]}}."""
    out = {}
    for path in sorted(root.rglob("*")):
        if not path.is_file():
            continue
        entry = {"sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
        if path.suffix == ".png":
            pixels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            entry["pixels_sha256"] = hashlib.sha256(pixels.tobytes()).hexdigest()
        out[path.relative_to(root).as_posix()] = entry
    return out


def main(out: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "world"
        generate_world(root, CONFIG)
        files = world_digests(root)
    record = {
        "config": asdict(CONFIG),
        "opencv": cv2.__version__,
        "files": files,
    }
    Path(out).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"{out}: {len(files)} files")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "tests/data/synth_digests_v1.json")
