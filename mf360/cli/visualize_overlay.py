"""`mf360 visualize ROOT --overlay`: a KITTI-360 scan drawn into the images of its cameras."""

from __future__ import annotations

from pathlib import Path

import click

from mf360._io import write_png
from mf360.cli.inputs import parse_frame_key


def draw_overlays(
    root: Path, key: str | None, cameras: tuple[str, ...], out_dir: Path, written: list[Path]
) -> None:
    """One OUT/SEQ_FRAME_overlay_<camera>.png per camera of `cameras`; appends them to `written`.

    `key` is the --frame SEQ:FRAME (a usage error when missing), `root` a KITTI-360 root.
    """
    import cv2

    from mf360.datasets.base import SourceError
    from mf360.datasets.calib_text import CalibrationError
    from mf360.datasets.kitti360.calibration import load_calibration
    from mf360.datasets.kitti360.cameras import camera_spec, rig_cameras
    from mf360.datasets.kitti360.layout import open_root
    from mf360.datasets.scan import ScanError, read_scan
    from mf360.viz.overlay import camera_points, overlay_figure

    if key is None:
        raise click.UsageError("--overlay needs --frame SEQ:FRAME (e.g. --frame 0:12)")
    sequence, frame = parse_frame_key(key)
    try:
        dataset = open_root(root)
        calib = load_calibration(dataset.calibration_dir)
        rig = rig_cameras(calib, cameras)
    except (SourceError, CalibrationError) as err:
        raise click.ClickException(str(err)) from None
    pairing = dataset.pair_frames(sequence, {c: camera_spec(c).folder for c in cameras})
    ref = next((f for f in pairing.frames if f.frame == frame), None)
    if ref is None:
        why = next((u.reason for u in pairing.unpaired if u.frame == frame), None)
        detail = why or (
            f"the sequence has {len(pairing.frames)} paired frames"
            + (
                f" ({pairing.frames[0].frame}..{pairing.frames[-1].frame})"
                if pairing.frames
                else ""
            )
        )
        raise click.ClickException(f"{root}: no frame {sequence}:{frame:010d}: {detail}")
    try:
        points = read_scan(ref.scan_path)
    except ScanError as err:
        raise click.ClickException(str(err)) from None
    for cam in rig:
        path = ref.images[cam.name]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise click.ClickException(f"{path}: cannot decode the image")
        if bgr.shape[:2] != cam.image_size:
            h, w = cam.image_size
            raise click.ClickException(
                f"{path}: image is {bgr.shape[1]}x{bgr.shape[0]}, the calibration of {cam.name} "
                f"says {w}x{h}"
            )
        fp = camera_points(points, cam)
        caption = f"{sequence} : frame {frame:010d}   scan {ref.scan_path.name} into {path.name}"
        figure = overlay_figure(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), fp, caption=caption)
        png = out_dir / f"{sequence}_{frame:010d}_overlay_{cam.name}.png"
        write_png(png, figure.image)
        written.append(png)
