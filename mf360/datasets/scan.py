"""The scan and label files of the KITTI family, shared by the datasets.

A scan is KITTI `.bin` (float32 x, y, z, intensity) or a `.pcd` / `.ply` point cloud. A `.label`
file holds one little-endian uint32 per point of the scan of the same name, in the scan's order:
the lower 16 bits the semantic id, the upper 16 the instance id (SemanticKITTI's format, which
mf360 also uses for KITTI-360).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mf360.datasets.base import ClassTable, FrameRef, FrameSkip, SourceError

_POINT_BYTES = 16  # 4 little-endian float32 per point
_LABEL_BYTES = 4  # one uint32 per point
# The Velodyne's reflectance as KITTI / KITTI-360 store it (the real scan: 0 to 0.992, steps of 1/256).
INTENSITY_RANGE = (0.0, 1.0)
_HEADER_BYTES = 1 << 16  # .pcd / .ply headers are short text
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}  # fmt: skip


class ScanError(SourceError):
    """A scan file that cannot be read; the message names the file."""


class LabelError(SourceError):
    """A label file that cannot be used for its scan; the message names the file."""


def read_scan(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a scan file.

    `.bin` is read with one `np.fromfile` (no intermediate copy); `.pcd` and `.ply` with open3d
    (imported only here), intensity taken from an `intensity` field, else from the first colour
    channel scaled to [0, 1], else 0. NaN and infinite points are kept (the projection counts them).
    A `.pcd` / `.ply` whose payload is shorter than its header declares is refused (open3d would
    return uninitialised memory), and so is a scan with intensities outside `INTENSITY_RANGE` at
    finite points (a corrupt file would poison the dataset's statistics).

    Args:
        path: the scan file.
    Returns:
        (N, 4) float32 x, y, z, intensity in the Velodyne frame; (0, 4) for an empty `.bin`.
    Raises:
        ScanError: unknown suffix, a `.bin` size that is not a multiple of 16 bytes, a header that
            the payload does not match, intensities out of range, or a file that cannot be read.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        points = _read_bin(path)
    elif suffix in (".pcd", ".ply"):
        _check_point_cloud_header(path)
        points = _read_open3d(path)
    else:
        raise ScanError(
            f"{path}: unknown scan format {path.suffix!r} (expected .bin, .pcd or .ply)"
        )
    check_intensity(points, path)
    return points


def check_intensity(points: np.ndarray, path: str | os.PathLike[str]) -> None:
    """Refuse intensities outside `INTENSITY_RANGE` (or not finite) at points with finite x, y, z.

    Args:
        points: (N, 4) float32 x, y, z, intensity.
    """
    low, high = INTENSITY_RANGE
    column = points[:, 3]
    # Every intensity in range (NaN fails both comparisons): nothing to refuse, whatever x, y, z
    # are. Two reductions, 15x cheaper than the masks below, which only a bad scan needs.
    if len(column) == 0 or (column.min() >= low and column.max() <= high):
        return
    finite = np.isfinite(points[:, :3]).all(axis=1)
    value = points[finite, 3]
    bad = ~((value >= low) & (value <= high))  # NaN counts as bad
    if bad.any():
        worst = value[bad]
        raise ScanError(
            f"{path}: {int(bad.sum())} point(s) have an intensity outside the sensor's range "
            f"{low:g}..{high:g} (e.g. {worst[0]:.4g}); the scan is corrupt or not a KITTI-360 Velodyne scan"
        )


def _check_point_cloud_header(path: Path) -> None:
    """The payload of a `.pcd` / `.ply` must hold the points its header declares."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEADER_BYTES)
        size = path.stat().st_size
    except FileNotFoundError:
        raise ScanError(f"{path}: no such file") from None
    except OSError as err:
        raise ScanError(f"{path}: cannot read scan: {err.strerror or err}") from None
    if path.suffix.lower() == ".pcd":
        declared, have, unit = _pcd_payload(path, head, size)
    else:
        declared, have, unit = _ply_payload(path, head, size)
    if have < declared:
        raise ScanError(
            f"{path}: the header declares {declared:,} {unit} of points but the file holds {have:,}; "
            "the file is truncated or its header is wrong"
        )


def _header_lines(path: Path, head: bytes, end_marker: bytes) -> tuple[list[str], int]:
    lines, offset = [], 0
    while True:
        nl = head.find(b"\n", offset)
        if nl < 0:
            raise ScanError(
                f"{path}: no complete header (expected a line starting with {end_marker.decode()!r})"
            )
        line = head[offset:nl].decode("ascii", errors="replace").strip()
        offset = nl + 1
        lines.append(line)
        if line.split(" ")[0].encode() == end_marker:
            return lines, offset


def _pcd_payload(path: Path, head: bytes, size: int) -> tuple[int, int, str]:
    """(bytes or lines the header declares, bytes or lines present) of a `.pcd`."""
    lines, offset = _header_lines(path, head, b"DATA")
    fields: dict[str, list[str]] = {}
    for line in lines:
        if line and not line.startswith("#"):
            key, *values = line.split()
            fields[key.upper()] = values
    try:
        sizes = [int(v) for v in fields["SIZE"]]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
        points = (
            int(fields["POINTS"][0])
            if "POINTS" in fields
            else (int(fields["WIDTH"][0]) * int(fields.get("HEIGHT", ["1"])[0]))
        )
        data = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise ScanError(f"{path}: malformed .pcd header ({err!r})") from None
    point_bytes = sum(a * b for a, b in zip(sizes, counts, strict=False))
    if data == "ascii":
        with open(path, "rb") as fh:
            fh.seek(offset)
            present = sum(1 for line in fh if line.strip())
        return points, present, "lines"
    if data == "binary":
        return points * point_bytes, size - offset, "bytes"
    if data == "binary_compressed":
        with open(path, "rb") as fh:
            fh.seek(offset)
            sizes_raw = fh.read(8)
        if len(sizes_raw) < 8:
            return 8, len(sizes_raw), "bytes"
        compressed, uncompressed = np.frombuffer(sizes_raw, "<u4").tolist()
        if uncompressed != points * point_bytes:
            raise ScanError(
                f"{path}: the header declares {points:,} points ({points * point_bytes:,} bytes), "
                f"the compressed block unpacks to {uncompressed:,} bytes"
            )
        return 8 + compressed, size - offset, "bytes"
    raise ScanError(f"{path}: unknown .pcd DATA type {data!r}")


def _ply_payload(path: Path, head: bytes, size: int) -> tuple[int, int, str]:
    """(bytes or lines the vertex element needs, bytes or lines present) of a `.ply`."""
    if not head.startswith(b"ply"):
        raise ScanError(f"{path}: not a .ply file (no 'ply' magic)")
    lines, offset = _header_lines(path, head, b"end_header")
    fmt, vertices, vertex_bytes, element = "", 0, 0, None
    for line in lines:
        words = line.split()
        if not words:
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                if element == "vertex":
                    break  # later elements (faces) do not matter for a point cloud
                element = words[1]
                if element == "vertex":
                    vertices = int(words[2])
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list":
                    raise ScanError(f"{path}: list property in the vertex element is not supported")
                vertex_bytes += _PLY_SIZES[words[1]]
        except (IndexError, ValueError, KeyError) as err:
            raise ScanError(f"{path}: malformed .ply header line {line!r} ({err!r})") from None
    if fmt == "ascii":
        with open(path, "rb") as fh:
            fh.seek(offset)
            present = sum(1 for line in fh if line.strip())
        return vertices, present, "lines"
    if fmt.startswith("binary"):
        return vertices * vertex_bytes, size - offset, "bytes"
    raise ScanError(f"{path}: unknown .ply format {fmt!r}")


def _read_bin(path: Path) -> np.ndarray:
    try:
        size = path.stat().st_size
        if size % _POINT_BYTES:
            raise ScanError(
                f"{path}: size {size} bytes is not a multiple of {_POINT_BYTES} "
                "(4 float32 x, y, z, intensity per point); the file is truncated or not a KITTI scan"
            )
        return np.fromfile(path, dtype="<f4").astype(np.float32, copy=False).reshape(-1, 4)
    except OSError as err:
        raise ScanError(f"{path}: cannot read scan: {err.strerror or err}") from err


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d  # heavy; only for point-cloud files

    if not path.is_file():
        raise ScanError(f"{path}: no such file")
    cloud = o3d.t.io.read_point_cloud(
        str(path), remove_nan_points=False, remove_infinite_points=False
    )
    if "positions" not in cloud.point or len(cloud.point.positions) == 0:
        # open3d signals unreadable files with a warning and an empty cloud, not an exception.
        raise ScanError(f"{path}: open3d could not read any points from this file")
    xyz = cloud.point.positions.numpy()
    points = np.zeros((xyz.shape[0], 4), dtype=np.float32)
    points[:, :3] = xyz
    if "intensity" in cloud.point:
        points[:, 3] = cloud.point.intensity.numpy().reshape(xyz.shape[0], -1)[:, 0]
    elif "colors" in cloud.point:
        red = cloud.point.colors.numpy()[:, 0]
        # Integer colours are stored 0..max of their type (uint8 for open3d's own files); floats 0..1.
        scale = np.iinfo(red.dtype).max if np.issubdtype(red.dtype, np.integer) else 1.0
        points[:, 3] = red / scale
    return points


def read_labels(path: str | os.PathLike[str], num_points: int | None = None) -> np.ndarray:
    """Read a SemanticKITTI `.label` file.

    Args:
        path: the label file.
        num_points: points of the scan it belongs to; checked when given.
    Returns:
        (N,) uint32 raw labels: `& 0xFFFF` semantic id, `>> 16` instance id (see `split_label`).
    Raises:
        LabelError: unreadable file, a size that is not a multiple of 4 bytes, or a count that
            differs from `num_points` (the message names the file and both counts).
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size % _LABEL_BYTES:
            raise LabelError(
                f"{path}: size {size} bytes is not a multiple of {_LABEL_BYTES} "
                "(one uint32 per point); the file is truncated or not a SemanticKITTI label file"
            )
        labels = np.fromfile(path, dtype="<u4").astype(np.uint32, copy=False)
    except OSError as err:
        raise LabelError(f"{path}: cannot read labels: {err.strerror or err}") from err
    if num_points is not None and labels.size != num_points:
        raise LabelError(
            f"{path}: {labels.size} labels for a scan of {num_points} points "
            "(a label file must hold one label per point, in the scan's order)"
        )
    return labels


def split_label(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) uint32 raw labels -> ((N,) uint16 semantic id, (N,) uint16 instance id)."""
    labels = np.asarray(labels, dtype=np.uint32)
    return (labels & 0xFFFF).astype(np.uint16), (labels >> 16).astype(np.uint16)


def read_scan_file(ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float32, intensity (N,) float32) of `ref.scan_path`.

    Raises:
        FrameSkip: unreadable or malformed scan (names the file).
    """
    try:
        scan = read_scan(ref.scan_path)
    except ScanError as err:
        raise FrameSkip(str(err)) from None
    return scan[:, :3], scan[:, 3]


def read_label_attrs(
    ref: FrameRef, num_points: int, class_map: ClassTable
) -> dict[str, np.ndarray]:
    """{"label": (N,) uint8 training ids} of a uint32-per-point label file, {} when `ref` has none.

    Raises:
        FrameSkip: the file is unreadable or its count is not the scan's (names the file).
    """
    if ref.label_path is None:
        return {}
    try:
        semantic, _ = split_label(read_labels(ref.label_path, num_points))
    except LabelError as err:
        raise FrameSkip(str(err)) from None
    return {"label": class_map.to_training(semantic)}
