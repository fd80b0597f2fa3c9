"""The MEI fish-eye model on every pixel of the real 1400 x 1400 cameras, and the panorama remap.

For each real camera (full model with p1, p2, and the devkit's model without): unproject every pixel
centre, project the rays back, report the largest re-projection error and both timings; then the
time to build and to apply the `panorama` camera mode at 64 x 1024.

    python tools/bench_fisheye.py
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from mf360.fisheye.matching import PanoramaRemap
from mf360.fisheye.mei import MEICamera
from mf360.kitti360.calibration import load_calibration

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "kitti360-real"


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def main() -> None:
    calib_dir = REAL / "calibration"
    cpu = next(
        (
            ln.split(":", 1)[1].strip()
            for ln in open("/proc/cpuinfo")
            if ln.startswith("model name")
        ),
        "?",
    )
    print(f"machine: {cpu}, {os.cpu_count()} cores, numpy {np.__version__}\n")
    print(
        "| camera | model | valid pixels | max re-projection error px | unproject s | project s |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for k in (2, 3):
        for tangential in (True, False):
            cam = MEICamera.from_yaml(calib_dir / f"image_{k:02d}.yaml", tangential=tangential)
            v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
            uv = np.stack([u.ravel(), v.ravel()], axis=1)
            (rays, ok), t_un = timed(cam.unproject, uv)
            (back, ok2), t_pr = timed(cam.project, rays[ok])
            err = np.abs(back[ok2] - uv[ok][ok2]).max()
            name = "full (p1, p2)" if tangential else "devkit (no p1, p2)"
            print(
                f"| image_{k:02d} | {name} | {ok.mean():.1%} | {err:.1e} | {t_un:.2f} | {t_pr:.2f} |"
            )
    calib = load_calibration(calib_dir)
    remap, t_build = timed(PanoramaRemap.build, calib, 64, 1024, 3.0, -25.0)
    image = np.random.default_rng(0).integers(0, 255, (1400, 1400, 3), dtype=np.uint8)
    _, t_apply = timed(remap.apply, image, image)
    print(f"\npanorama camera mode, 64 x 1024: build {t_build:.3f} s, apply {1e3 * t_apply:.1f} ms")


if __name__ == "__main__":
    main()
