"""Choose the shard codecs by measurement: size on disk vs. time to load a row group into arrays.

Rows are made from the real KITTI-360 sample (scan -> 64 x 1024 panorama; fish-eye -> crop camera),
with small per-row perturbations so that rows are not byte-identical. Candidates:

- camera: raw uint8 in a fixed_size_binary (zstd), PNG bytes per cell, JPEG (q=95) bytes per cell;
- panorama: float32 vs float16 in fixed_size_binary (zstd); the float16 precision loss is printed;
- zstd level 1 / 3 / 9 for the chosen layout.

    python tools/bench_shards.py [--rows 64] [--rounds 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

from mf360.cameras.modes import build_matcher
from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.cameras import fisheye_rig
from mf360.datasets.scan import read_scan
from mf360.projection.spherical import SphericalProjection

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "kitti360-real"


def make_rows(n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    calib = load_calibration(REAL / "calibration")
    pano = SphericalProjection().project(read_scan(REAL / "samples" / "velodyne_0000003000.bin"))
    image = cv2.cvtColor(
        cv2.imread(str(REAL / "samples" / "fisheye_image_02.png")), cv2.COLOR_BGR2RGB
    )
    camera, _ = build_matcher("crop", fisheye_rig(calib), 64, 1024, 3.0, -25.0).apply(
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


def load(path: Path, decode) -> None:
    pf = pq.ParquetFile(path)
    for g in range(pf.num_row_groups):
        decode(pf.read_row_group(g))


def fixed(arrays: list[np.ndarray]) -> pa.Array:
    return pa.array([a.tobytes() for a in arrays], type=pa.binary(arrays[0].nbytes))


def decode_fixed(column: pa.ChunkedArray, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    chunk = column.combine_chunks()
    return np.frombuffer(chunk.buffers()[1], dtype=dtype).reshape((len(chunk), *shape))


def decode_images(table: pa.Table) -> list[np.ndarray]:
    return [
        cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in table["x"].to_pylist()
    ]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rows", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    args = parser.parse_args()
    print(f"machine: {_bench.machine()}, pyarrow {pa.__version__}; {_bench.load()} at start")
    lidars, cams = make_rows(args.rows)
    n = args.rows
    cam_shape = cams[0].shape
    f16 = [a.astype(np.float16) for a in lidars]
    err = max(
        float(np.abs(a[0].astype(np.float32) - b[0]).max())
        for a, b in zip(f16, lidars, strict=True)
    )
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, 95]
    # name -> (column, zstd level, decoder of a row group)
    candidates = {
        "camera raw uint8": (fixed(cams), 3, lambda t: decode_fixed(t["x"], "uint8", cam_shape)),
        "camera PNG": (
            pa.array([cv2.imencode(".png", c)[1].tobytes() for c in cams]),
            3,
            decode_images,
        ),
        "camera JPEG q95": (
            pa.array([cv2.imencode(".jpg", c, jpeg)[1].tobytes() for c in cams]),
            3,
            decode_images,
        ),
    }
    for name, arrays, dtype, level in (
        ("panorama float32 zstd-1", lidars, "float32", 1),
        ("panorama float32 zstd-3", lidars, "float32", 3),
        ("panorama float32 zstd-9", lidars, "float32", 9),
        ("panorama float16 zstd-3", f16, "float16", 3),
    ):
        decoder = lambda t, d=dtype: decode_fixed(t["x"], d, (3, 64, 1024))  # noqa: E731
        candidates[name] = (fixed(arrays), level, decoder)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {name: Path(tmp) / f"{k}.parquet" for k, name in enumerate(candidates)}
        sizes = {}
        writes = _bench.interleave(
            {
                name: (lambda c=c, p=paths[name]: write(p, {"x": c[0]}, c[1]))
                for name, c in candidates.items()
            },
            args.rounds,
        )
        for name in candidates:
            sizes[name] = paths[name].stat().st_size
        loads = _bench.interleave(
            {name: (lambda c=c, p=paths[name]: load(p, c[2])) for name, c in candidates.items()},
            args.rounds,
        )
    print(
        f"{n} rows; raw panorama {lidars[0].nbytes / 1e3:.0f} kB/row, raw camera "
        f"{cams[0].nbytes / 1e3:.0f} kB/row; writes, then loads, of all candidates interleaved, "
        f"{args.rounds} rounds, median (min - max); {_bench.load()} at the end\n"
    )
    print(
        "| candidate | kB per row on disk | write ms / row (CPU) | load rows / s (1 core) "
        "| load CPU ms / row | notes |"
    )
    print("| --- | ---: | ---: | ---: | ---: | --- |")
    for name in candidates:
        w, r = writes[name], loads[name]
        note = f"max range error {err:.3f} m" if "float16" in name else ""
        print(
            f"| {name} | {sizes[name] / n / 1e3:.0f} | {_bench.spread(w.cpu, 1e3 / n, '.1f')} "
            f"| {_bench.spread([n / t for t in r.wall], fmt=',.0f')} "
            f"| {_bench.spread(r.cpu, 1e3 / n, '.2f')} | {note} |"
        )

    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
