"""Per-point training labels of a converted frame's scan, for point-level scores.

A shard row names its scan relative to the source root (`scan_file`). `PointReader` opens that
root as the dataset source it is (`mf360.datasets.open_source`: KITTI-360, with mf360's per-point
label files, or SemanticKITTI), finds the frame among the source's frames by its scan path and
reads the scan and its labels exactly as `mf360 convert` read them (`read_scan`,
`read_point_attrs`), so the training ids come through the same class table.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class PointLabelError(ValueError):
    """A frame's scan or label file cannot be used for point-level scores; names the file."""


class PointReader:
    """Scans and per-point training labels of the frames of a source root.

    Args:
        root: the source root the shards were converted from.
    Raises:
        PointLabelError: the root is no known dataset layout.
    """

    def __init__(self, root: str | Path) -> None:
        from mf360.datasets import open_source
        from mf360.datasets.base import SourceError

        self.root = Path(root)
        try:
            self.source = open_source(self.root, check=False)
        except SourceError as err:
            raise PointLabelError(str(err)) from None
        self._refs: dict[str, dict[Path, object]] = {}

    def _ref(self, sequence: str, scan_file: str) -> object:
        refs = self._refs.get(sequence)
        if refs is None:
            listing = self.source.frames(sequence, ())
            refs = self._refs[sequence] = {
                Path(ref.scan_path).resolve(): ref for ref in listing.frames
            }
        ref = refs.get((self.root / scan_file).resolve())
        if ref is None:
            raise PointLabelError(
                f"{self.root / scan_file}: not a frame of sequence {sequence} of this "
                f"{self.source.name} root (is --root the root the shards were converted from?)"
            )
        return ref

    def read(self, sequence: str, scan_file: str) -> tuple[np.ndarray, np.ndarray]:
        """The scan of a shard row and the training id of each of its points.

        Returns:
            (N, 4) float32 x, y, z, intensity and (N,) uint8 training ids (0 = ignore).
        Raises:
            PointLabelError: the frame is not in the root, has no label file, or a file is
                unreadable or does not fit the scan (names the file).
        """
        from mf360.datasets.base import SourceError

        ref = self._ref(sequence, scan_file)
        try:
            xyz, intensity = self.source.read_scan(ref)  # type: ignore[arg-type]
            attrs = self.source.read_point_attrs(ref, len(xyz))  # type: ignore[arg-type]
        except (SourceError, OSError) as err:
            raise PointLabelError(f"{self.root / scan_file}: {err}") from None
        if "label" not in attrs:
            raise PointLabelError(f"{self.root / scan_file}: the frame has no label file")
        points = np.concatenate([xyz, np.asarray(intensity)[:, None]], axis=1)
        return points.astype(np.float32, copy=False), np.asarray(attrs["label"])
