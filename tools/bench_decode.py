"""PNG decoders on the real 1400 x 1400 KITTI-360 fish-eye: CPU per image, interleaved.

Every round runs each decoder once on the same file bytes (read once; the page cache would serve
them anyway); CPU and wall ms per image, median (min - max) over rounds, and the ratio to
`cv2.imread` + BGR -> RGB of the same round. The process's malloc is set up as the converter's
workers set theirs (`mf360._malloc.keep_freed_memory`): freed image buffers are reused, not returned to
the kernel and faulted in again, which would add 1 - 3 ms per image depending on what ran before.
Decoders:
- cv2 (libpng), pyspng (libspng) whole images, and pyspng stopped after the last row the crop
  camera mode reads (its IHDR height set to 1014, the previous default);
- mf360's decoder (`mf360._png`), whole and stopped after row 1013, inflating with ISA-L (`isal`)
  and with Python's zlib;
- its two stages alone, on the top 1014 rows: inflating (ISA-L, zlib) and reversing the filters,
  beside the filters reversed as the PNG specification writes them (`spec_unfilter`: one byte at
  a time, Paeth with its three absolute values; compiled with numba as well).

    python tools/bench_decode.py [--rounds 15]
"""

from __future__ import annotations

import argparse
import struct
import zlib
from pathlib import Path

import _bench
import cv2
import numpy as np

from mf360 import _png

FISHEYE = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "kitti360-real"
    / "samples"
    / "fisheye_image_02.png"
)
ROWS = 1014  # the crop mode's boxes end at row 1013 of the fish-eyes


def _with_height(data: bytes, rows: int) -> bytes:
    """The PNG with its IHDR height (and that chunk's CRC) set to `rows` (libspng then stops)."""
    ihdr = bytearray(data[12:29])
    ihdr[8:12] = struct.pack(">I", rows)
    return data[:12] + bytes(ihdr) + struct.pack(">I", zlib.crc32(ihdr)) + data[33:]


def spec_unfilter(raw, out):
    """The baseline filter loop, as ISO 15948 sec. 9 writes it (jitted in `main`)."""
    rows, line = raw.shape
    flat = out.reshape(-1)
    stride = line - 1
    for r in range(rows):
        kind = raw[r, 0]
        for i in range(stride):
            a = np.int32(flat[r * stride + i - 3]) if i >= 3 else 0
            b = np.int32(flat[(r - 1) * stride + i]) if r > 0 else 0
            c = np.int32(flat[(r - 1) * stride + i - 3]) if r > 0 and i >= 3 else 0
            if kind == 0:
                pred = 0
            elif kind == 1:
                pred = a
            elif kind == 2:
                pred = b
            elif kind == 3:
                pred = (a + b) // 2
            else:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            flat[r * stride + i] = (np.int32(raw[r, 1 + i]) + pred) & 0xFF


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args()
    import pyspng
    from isal import isal_zlib

    from mf360._malloc import keep_freed_memory

    cv2.setNumThreads(1)
    keep_freed_memory()
    data = FISHEYE.read_bytes()
    width = _png.rgb8_size(data)[0]
    line = 1 + 3 * width
    idat = _png._image_data(data)
    scanlines = np.frombuffer(zlib.decompressobj().decompress(idat, ROWS * line), np.uint8)
    kernel = _png.unfilter_kernel()
    import numba

    spec = numba.njit(error_model="numpy")(spec_unfilter)
    buf = np.frombuffer(data, np.uint8)

    def own(module, rows):
        def run():
            _png._inflate_module = lambda: module  # the module-level choice, swapped per variant
            return _png.decode_rgb8(data, rows)

        return run

    fns = {
        "cv2.imdecode + BGR -> RGB, whole": lambda: cv2.cvtColor(
            cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
        ),
        "pyspng, whole": lambda: pyspng.load(data, format="RGB"),
        f"pyspng, top {ROWS} rows (IHDR height)": lambda: pyspng.load(
            _with_height(data, ROWS), format="RGB"
        ),
        "mf360, whole, ISA-L": own(isal_zlib, None),
        f"mf360, top {ROWS} rows, ISA-L (default)": own(isal_zlib, ROWS),
        "mf360, whole, zlib": own(zlib, None),
        f"mf360, top {ROWS} rows, zlib": own(zlib, ROWS),
        f"stage: inflate {ROWS} rows, ISA-L": lambda: isal_zlib.decompressobj().decompress(
            idat, ROWS * line
        ),
        f"stage: inflate {ROWS} rows, zlib": lambda: zlib.decompressobj().decompress(
            idat, ROWS * line
        ),
        f"stage: unfilter {ROWS} rows (numba)": lambda: kernel.unfilter_rgb8(
            scanlines.reshape(ROWS, line), np.empty((ROWS, width, 3), np.uint8)
        ),
        f"stage: unfilter {ROWS} rows, the spec's formula (numba)": lambda: spec(
            scanlines.reshape(ROWS, line), np.zeros((ROWS, width, 3), np.uint8)
        ),
    }
    reference = fns["cv2.imdecode + BGR -> RGB, whole"]()
    for name, fn in fns.items():  # warm (compiled kernels loaded) and check the pixels
        out = fn()
        if isinstance(out, np.ndarray) and out.ndim == 3 and not name.startswith("stage"):
            top = ROWS if str(ROWS) in name else len(reference)
            assert np.array_equal(out[:top], reference[:top]), name
    for unfilter in (kernel.unfilter_rgb8, spec):
        out = np.zeros((ROWS, width, 3), np.uint8)
        unfilter(scanlines.reshape(ROWS, line), out)
        assert np.array_equal(out, reference[:ROWS]), unfilter
    print(f"machine: {_bench.machine()}; {_bench.load()} at start")
    print(f"{FISHEYE.name}: {width} x {len(reference)} RGB, {len(data) / 1e6:.2f} MB")
    runs = _bench.interleave(fns, args.rounds)
    base = runs["cv2.imdecode + BGR -> RGB, whole"]
    print(
        f"\n{args.rounds} interleaved rounds, median (min - max); {_bench.load()}; "
        "every decoder gives cv2's pixels (checked)\n"
    )
    print("| decoder | CPU ms / image | wall ms / image | CPU vs cv2 |")
    print("| --- | ---: | ---: | ---: |")
    for name, r in runs.items():
        print(
            f"| {name} | {_bench.spread(r.cpu, 1e3, '.1f')} | {_bench.spread(r.wall, 1e3, '.1f')} "
            f"| {_bench.spread(_bench.ratios(r.cpu, base.cpu))}x |"
        )
    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
