"""The MEI fish-eye model on every pixel of the real 1400 x 1400 cameras, and the panorama remap.

For each real camera (full model with p1, p2, and the devkit's model without): unproject every pixel
centre, project the rays back, report the largest re-projection error and both timings; then the
time to build and to apply the `panorama` camera mode at 64 x 1024.

    python tools/bench_fisheye.py [--rounds 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

from mf360.cameras.panorama import PanoramaRemap
from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.cameras import fisheye_rig
from mf360.datasets.kitti360.fisheye_yaml import read_fisheye_yaml
from mf360.fisheye.mei import MEICamera

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "kitti360-real"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    args = parser.parse_args()
    calib_dir = REAL / "calibration"
    print(f"machine: {_bench.machine()}; {_bench.load()} at start\n")
    cams, fns = {}, {}
    for k in (2, 3):
        for tangential in (True, False):
            cam = MEICamera(
                read_fisheye_yaml(calib_dir / f"image_{k:02d}.yaml"), tangential=tangential
            )
            v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
            uv = np.stack([u.ravel(), v.ravel()], axis=1)
            rays, ok = cam.unproject(uv)
            back, ok2 = cam.project(rays[ok])
            key = (k, tangential)
            cams[key] = (ok.mean(), np.abs(back[ok2] - uv[ok][ok2]).max())
            fns[(*key, "unproject")] = lambda cam=cam, uv=uv: cam.unproject(uv)
            fns[(*key, "project")] = lambda cam=cam, rays=rays[ok]: cam.project(rays)
    calib = load_calibration(calib_dir)
    fns[("remap", "build")] = lambda: PanoramaRemap.build(fisheye_rig(calib), 64, 1024, 3.0, -25.0)
    remap = PanoramaRemap.build(fisheye_rig(calib), 64, 1024, 3.0, -25.0)
    image = np.random.default_rng(0).integers(0, 255, (1400, 1400, 3), dtype=np.uint8)
    fns[("remap", "apply")] = lambda: remap.apply(image, image)
    runs = _bench.interleave(fns, args.rounds)
    print(
        f"{args.rounds} interleaved rounds; seconds, median (min - max); CPU s beside wall s; "
        f"{_bench.load()} at the end\n"
    )
    print(
        "| camera | model | valid pixels | max re-projection error px | unproject s (CPU s) "
        "| project s (CPU s) |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for (k, tangential), (valid, err) in cams.items():
        name = "full (p1, p2)" if tangential else "devkit (no p1, p2)"
        un, pr = runs[(k, tangential, "unproject")], runs[(k, tangential, "project")]
        print(
            f"| image_{k:02d} | {name} | {valid:.1%} | {err:.1e} "
            f"| {_bench.spread(un.wall)} ({_bench.spread(un.cpu)}) "
            f"| {_bench.spread(pr.wall)} ({_bench.spread(pr.cpu)}) |"
        )
    build, apply = runs[("remap", "build")], runs[("remap", "apply")]
    print(
        f"\npanorama camera mode, 64 x 1024: build {_bench.spread(build.wall, fmt='.3f')} s, "
        f"apply {_bench.spread(apply.wall, 1e3, '.1f')} ms"
    )

    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
