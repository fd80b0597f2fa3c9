"""Choose the shard codecs by measurement: size on disk vs. time to load a row group into arrays.

Rows are made from the real KITTI-360 sample (scan -> 64 x 1024 panorama; fish-eye -> crop camera),
with small per-row perturbations so that rows are not byte-identical. Candidates:

- camera: raw uint8 in a fixed_size_binary (zstd), PNG bytes per cell, JPEG (q=95) bytes per cell;
- panorama: float32 vs float16 in fixed_size_binary (zstd); the float16 precision loss is printed;
- zstd level 1 / 3 / 9 for the chosen layout.

    python tools/bench_shards.py [--rows 64]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mf360.fisheye.matching import build_matcher
from mf360.kitti360.calibration import load_calibration
from mf360.kitti360.scan import read_scan
from mf360.projection.spherical import SphericalProjection

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "kitti360-real"


def make_rows(n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    calib = load_calibration(REAL / "calibration")
    pano = SphericalProjection().project(read_scan(REAL / "samples" / "velodyne_0000003000.bin"))
    image = cv2.cvtColor(
        cv2.imread(str(REAL / "samples" / "fisheye_image_02.png")), cv2.COLOR_BGR2RGB
    )
    camera, _ = build_matcher("crop", calib, 64, 1024, 3.0, -25.0).apply(
        image, image[:, ::-1].copy()
    )
    rng = np.random.default_rng(0)
    lidars, cams = [], []
    for i in range(n):
        shift = int(rng.integers(0, 1024))
        lidar = np.stack([pano.range_m, pano.intensity, pano.height_m])
        # Per-pixel noise so rows do not repeat each other (zstd would find cross-row matches).
        lidar = np.roll(lidar, shift, axis=2) * (1 + 1e-3 * rng.standard_normal(lidar.shape))
        lidars.append(np.ascontiguousarray(lidar, dtype=np.float32))
        noise = rng.integers(-2, 3, camera.shape)
        cams.append(np.clip(np.roll(camera, shift + i, axis=1) + noise, 0, 255).astype(np.uint8))
    return lidars, cams


def write(path: Path, columns: dict[str, pa.Array], level: int) -> int:
    table = pa.table(columns)
    pq.write_table(
        table,
        path,
        compression="zstd",
        compression_level=level,
        row_group_size=16,
        use_dictionary=False,
        write_statistics=False,
    )
    return path.stat().st_size


def load_time(path: Path, decode) -> float:
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        pf = pq.ParquetFile(path)
        for g in range(pf.num_row_groups):
            decode(pf.read_row_group(g))
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rows", type=int, default=64)
    args = parser.parse_args()
    lidars, cams = make_rows(args.rows)
    n = args.rows
    lidar_bytes = lidars[0].nbytes
    cam_shape = cams[0].shape
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)

        def fixed(arrays: list[np.ndarray]) -> pa.Array:
            return pa.array([a.tobytes() for a in arrays], type=pa.binary(arrays[0].nbytes))

        def decode_fixed(column: pa.ChunkedArray, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
            chunk = column.combine_chunks()
            return np.frombuffer(chunk.buffers()[1], dtype=dtype).reshape((len(chunk), *shape))

        # Camera candidates.
        for name, blobs, decode in (
            ("camera raw uint8", fixed(cams), lambda t: decode_fixed(t["x"], "uint8", cam_shape)),
            (
                "camera PNG",
                pa.array([cv2.imencode(".png", c)[1].tobytes() for c in cams]),
                lambda t: [
                    cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
                    for b in t["x"].to_pylist()
                ],
            ),
            (
                "camera JPEG q95",
                pa.array(
                    [
                        cv2.imencode(".jpg", c, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
                        for c in cams
                    ]
                ),
                lambda t: [
                    cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
                    for b in t["x"].to_pylist()
                ],
            ),
        ):
            path = tmp_path / "c.parquet"
            size = write(path, {"x": blobs}, 3)
            results.append((name, size / n / 1e3, n / load_time(path, decode), ""))

        # Panorama candidates.
        f16 = [a.astype(np.float16) for a in lidars]
        err = max(
            float(np.abs(a[0].astype(np.float32) - b[0]).max())
            for a, b in zip(f16, lidars, strict=True)
        )
        for name, arrays, dtype, level in (
            ("panorama float32 zstd-1", lidars, "float32", 1),
            ("panorama float32 zstd-3", lidars, "float32", 3),
            ("panorama float32 zstd-9", lidars, "float32", 9),
            ("panorama float16 zstd-3", f16, "float16", 3),
        ):
            path = tmp_path / "p.parquet"
            start = time.perf_counter()
            size = write(path, {"x": fixed(arrays)}, level)
            write_s = time.perf_counter() - start
            note = f"write {1e3 * write_s / n:.1f} ms/row" + (
                f"; max range error {err:.3f} m" if dtype == "float16" else ""
            )
            results.append(
                (
                    name,
                    size / n / 1e3,
                    n / load_time(path, lambda t, d=dtype: decode_fixed(t["x"], d, (3, 64, 1024))),
                    note,
                )
            )

    print(
        f"machine: {platform.processor() or platform.machine()}, {platform.system()}, pyarrow {pa.__version__}, numpy {np.__version__}"
    )
    print(
        f"{n} rows; raw panorama {lidar_bytes / 1e3:.0f} kB/row, raw camera {cams[0].nbytes / 1e3:.0f} kB/row\n"
    )
    print("| candidate | kB per row on disk | rows/s loaded (1 core) | notes |")
    print("| --- | ---: | ---: | --- |")
    for name, kb, rate, note in results:
        print(f"| {name} | {kb:.0f} | {rate:,.0f} | {note} |")


if __name__ == "__main__":
    main()
