"""The classes of labelled shards: training-id names and colours, as the manifest records them.

(The full class table of a source, with its raw -> training map, is the converter's
`mf360.datasets.base.ClassTable`; a conversion writes its names and colours into the manifest, and
fine-tuning and evaluation need only those.)

A conversion with labels records its classes in the manifest (`classes`: `{"names": [...],
"colors_rgb": [[r, g, b], ...]}`, index = training id, 0 = unlabelled / ignore). Shards of a
SemanticKITTI root converted before that was recorded fall back to the official SemanticKITTI
table (`mf360.datasets.semantickitti.labels.load_class_map`), recognised by the scan paths
(`sequences/NN/velodyne/...`). Without either, the table cannot be known and reading stops.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

_SEMANTICKITTI_SCAN = re.compile(r"(^|/)sequences/\d{2}/velodyne/\d{6}\.bin$")


class LabelClassesError(ValueError):
    """The class table of a dataset is missing or malformed."""


@dataclass(frozen=True, eq=False)
class LabelClasses:
    """Training classes.

    Attributes:
        names: (K,) names, index = training id; names[0] is the ignore class.
        colors_rgb: (K, 3) uint8 colours.
        source: where the table came from (for reports).
    """

    names: tuple[str, ...]
    colors_rgb: np.ndarray
    source: str

    @property
    def num_classes(self) -> int:
        return len(self.names)

    def to_dict(self) -> dict[str, Any]:
        return {
            "names": list(self.names),
            "colors_rgb": self.colors_rgb.tolist(),
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LabelClasses:
        names = tuple(str(n) for n in data["names"])
        colors = np.asarray(data.get("colors_rgb") or default_colors(len(names)), dtype=np.uint8)
        if colors.shape != (len(names), 3):
            raise LabelClassesError(f"class table: {colors.shape} colours for {len(names)} classes")
        source = data.get("source", "manifest")
        if isinstance(source, Mapping):  # the converter records repository, path, commit, ...
            source = " ".join(str(source[k]) for k in ("repository", "path") if k in source)
        return cls(names, colors, str(source) or "manifest")


def default_colors(count: int) -> np.ndarray:
    """(count, 3) uint8 distinct colours (matplotlib tab20), class 0 black."""
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    colors = np.array([cmap(i % 20)[:3] for i in range(count)]) * 255
    colors[0] = 0
    return colors.round().astype(np.uint8)


def is_semantickitti_scan(scan_file: str) -> bool:
    """True for a scan path of the SemanticKITTI layout (`sequences/NN/velodyne/NNNNNN.bin`)."""
    return bool(_SEMANTICKITTI_SCAN.search(scan_file.replace("\\", "/")))


def class_table(manifest: Mapping[str, Any], scan_files: Sequence[str] = ()) -> LabelClasses:
    """The class table of a labelled dataset (see the module docstring).

    Raises:
        LabelClassesError: the manifest records no classes and the scans are not SemanticKITTI's.
    """
    recorded = manifest.get("classes")
    if isinstance(recorded, Mapping) and recorded.get("names"):
        return LabelClasses.from_dict(recorded)
    if isinstance(recorded, Sequence) and recorded and not isinstance(recorded, str):
        return LabelClasses.from_dict({"names": list(recorded)})
    if scan_files and all(is_semantickitti_scan(s) for s in scan_files[:16]):
        from mf360.datasets.semantickitti.labels import load_class_map

        cm = load_class_map()
        return LabelClasses(cm.names, np.asarray(cm.colors_rgb), "SemanticKITTI learning map")
    raise LabelClassesError(
        "the manifest records no label classes ('classes') and the scans are not SemanticKITTI's, "
        "so the class names are unknown; convert again with this mf360"
    )
