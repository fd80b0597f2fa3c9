"""`mf360 visualize` / `mf360 export-points` on a tiny synthetic run: every PNG kind, overlays, .ply.

Pictures are checked against references computed here: the panorama, coloured with matplotlib's
viridis table over the 1st / 99th percentile, must appear in the PNG pixel for pixel (so nothing
is flipped, resampled or cropped); overlay points are projected with the MEI formula written out.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from mf360.cli import main
from mf360.shards.convert import ConvertConfig, run_conversion
from mf360.shards.manifest import read_manifest, shard_paths
from mf360.shards.record import column_to_numpy, read_specs
from mf360.viz.figures import LEFT_PX, RIGHT_PX

SEQ_TRAIN = "2013_05_28_drive_0000_sync"
SEQ_TEST = "2013_05_28_drive_0008_sync"
WIDTH = 512
ROW_SCALE = 4
EMPTY = (40, 40, 40)
MASKED = (215, 215, 215)


@pytest.fixture(scope="module")
def shards(synth_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("viz") / "shards"
    # Small shards and row groups, so that frames are read from several of each.
    run_conversion(
        ConvertConfig(
            root=synth_world,
            out_dir=out,
            workers=1,
            width=WIDTH,
            rows_per_shard=3,
            row_group_size=2,
            val_fraction=0.3,
        )
    )
    return out


@pytest.fixture(scope="module")
def checkpoint(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mf360.train.config import TrainConfig
    from mf360.train.loop import train

    run = tmp_path_factory.mktemp("viz_run")
    train(
        TrainConfig(
            shards_dir=str(shards),
            out_dir=str(run),
            epochs=1,
            max_steps=2,
            batch_size=1,
            device="cpu",
            num_workers=0,
            val_split=None,
            seed=0,
        )
    )
    return run / "checkpoint.pt"


@pytest.fixture(scope="module")
def recon(shards: Path, checkpoint: Path):
    """Test frame 0 reconstructed with mask seed 0 (the CLI's default), and the model."""
    from mf360.shards.normalize import NormStats
    from mf360.train.eval.evaluate import load_model
    from mf360.viz.frames import read_frames
    from mf360.viz.recon import reconstruct_frames

    model, state = load_model(checkpoint, torch.device("cpu"))
    stats = NormStats.from_dict(state["stats"])
    (frame,) = read_frames(shards, read_manifest(shards), "test", [0])
    (r,) = reconstruct_frames(model, stats, [frame], seed=0)
    return model, stats, frame, r


# -- references -------------------------------------------------------------------------------


def all_rows(shards: Path, split: str) -> pa.Table:
    """Every row of a split, shards concatenated in manifest order (brute force)."""
    manifest = read_manifest(shards)
    return pa.concat_tables(pq.read_table(p) for p in shard_paths(shards, manifest, split))


def tensor(table: pa.Table, name: str, row: int) -> np.ndarray:
    return column_to_numpy(table.column(name), read_specs(table.schema)[name])[row]


def viridis(values: np.ndarray, lo: float, hi: float, cmap: str = "viridis") -> np.ndarray:
    """matplotlib's viridis (or `cmap`) as a 256-entry table, values clipped to [lo, hi]."""
    import matplotlib

    lut = np.round(matplotlib.colormaps[cmap](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    level = np.clip((values.astype(np.float64) - lo) / (hi - lo), 0, 1)
    return lut[np.rint(level * 255).astype(int)]


def expected_channel(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(values[valid].astype(np.float64), [1, 99])
    rgb = viridis(values, lo, hi)
    rgb[~valid] = EMPTY
    return np.repeat(rgb, ROW_SCALE, axis=0)


def read_png(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, path
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def find_exact(image: np.ndarray, block: np.ndarray) -> tuple[int, int]:
    """(row, col) where `block` appears exactly in `image`; fails if it does not."""
    score = cv2.matchTemplate(image.astype(np.float32), block.astype(np.float32), cv2.TM_SQDIFF)
    best, _, (col, row), _ = cv2.minMaxLoc(score)
    found = image[row : row + block.shape[0], col : col + block.shape[1]]
    assert np.array_equal(found, block), f"block not found exactly (best squared difference {best})"
    return row, col


def assert_not_blank(image: np.ndarray) -> None:
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert float(image.reshape(-1, 3).astype(np.float64).var(axis=0).sum()) > 200.0


def invoke(args: list[str]) -> str:
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


# -- shard frames --------------------------------------------------------------------------------


def test_read_frames_finds_rows_across_shards_and_row_groups(shards: Path) -> None:
    from mf360.viz.frames import find_frame, read_frames, spread_indices

    manifest = read_manifest(shards)
    table = all_rows(shards, "test")
    assert len(manifest["splits"]["test"]["shards"]) > 1
    frames = read_frames(shards, manifest, "test", list(range(table.num_rows))[::-1])
    for f in frames:
        assert f.sequence == table.column("sequence")[f.index].as_py() == SEQ_TEST
        assert f.frame == table.column("frame")[f.index].as_py()
        for name in ("range_m", "intensity", "height_m", "camera", "camera_valid"):
            np.testing.assert_array_equal(getattr(f, name), tensor(table, name, f.index))
        assert find_frame(shards, manifest, "test", f.sequence, f.frame) == f.index
    assert find_frame(shards, manifest, "test", SEQ_TRAIN, 0) is None
    with pytest.raises(IndexError, match=f"has {table.num_rows} frames"):
        read_frames(shards, manifest, "test", [table.num_rows])
    # A frame key: its row, else which split holds it (the CLI's one-line error).
    from mf360.viz.frames import FrameError, frame_row

    f = frames[0]
    assert frame_row(shards, manifest, "test", f.sequence, f.frame) == f.index
    with pytest.raises(FrameError, match=r"is in split 'test', not 'train': add --split test$"):
        frame_row(shards, manifest, "train", f.sequence, f.frame)
    with pytest.raises(FrameError, match=r"0000999999 is in no split \(skipped by the conversion"):
        frame_row(shards, manifest, "test", f.sequence, 999999)
    assert spread_indices(10, 4) == [0, 3, 6, 9]
    assert spread_indices(3, 8) == [0, 1, 2]


# -- panoramas, camera, overview ---------------------------------------------------------------


def test_channel_camera_and_overview_pngs_hold_the_data_pixel_for_pixel(
    shards: Path, tmp_path: Path
) -> None:
    table = all_rows(shards, "test")
    index = 1
    invoke(
        ["visualize", str(shards), "--out", str(tmp_path), "--split", "test", "--index", str(index)]
    )
    stem = f"{index:04d}_{SEQ_TEST}_{table.column('frame')[index].as_py():010d}"
    kinds = ("camera", "range_m", "intensity", "height_m", "overview")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{stem}_{k}.png" for k in kinds)

    range_m = tensor(table, "range_m", index)
    valid = range_m > 0
    camera = tensor(table, "camera", index).copy()
    camera[tensor(table, "camera_valid", index) == 0] = EMPTY
    camera_block = np.repeat(camera, ROW_SCALE, axis=0)
    blocks = {name: expected_channel(tensor(table, name, index), valid) for name in kinds[1:4]}
    for name in kinds:
        image = read_png(tmp_path / f"{stem}_{name}.png")
        assert_not_blank(image)
        assert image.shape[1] == LEFT_PX + WIDTH + RIGHT_PX
        assert image.shape[0] > (4 if name == "overview" else 1) * 64 * ROW_SCALE
        if name in blocks:
            find_exact(image, blocks[name])
    find_exact(read_png(tmp_path / f"{stem}_camera.png"), camera_block)

    # The overview: camera above range above intensity above height, all in the same columns, so
    # left-right order is shared (image_02 on the left half, as panorama columns 0..W/2).
    overview = read_png(tmp_path / f"{stem}_overview.png")
    spots = [find_exact(overview, camera_block)] + [
        find_exact(overview, blocks[n]) for n in kinds[1:4]
    ]
    assert len({col for _, col in spots}) == 1
    rows = [row for row, _ in spots]
    assert rows == sorted(rows) and all(
        b - a >= 64 * ROW_SCALE for a, b in itertools.pairwise(rows)
    )


def test_visualize_refuses_bad_input_with_clear_messages(
    shards: Path, synth_world: Path, tmp_path: Path
) -> None:
    runner = CliRunner()
    result = runner.invoke(main, ["visualize", str(synth_world), "--out", str(tmp_path)])
    assert result.exit_code != 0 and "--overlay" in result.output
    result = runner.invoke(
        main, ["visualize", str(shards), "--out", str(tmp_path), "--split", "test", "--index", "99"]
    )
    assert result.exit_code != 0 and "has 4 frames" in result.output
    result = runner.invoke(
        main, ["visualize", str(shards), "--out", str(tmp_path), "--frame", "8:1"]
    )
    assert result.exit_code != 0 and "--split test" in result.output
    result = runner.invoke(
        main, ["visualize", str(synth_world), "--overlay", "--out", str(tmp_path)]
    )
    assert result.exit_code != 0 and "--frame" in result.output
    result = runner.invoke(
        main,
        ["visualize", str(synth_world), "--overlay", "--frame", "0:99", "--out", str(tmp_path)],
    )
    assert result.exit_code != 0 and "no frame" in result.output
    for command in ("visualize", "export-points"):
        help_text = runner.invoke(main, [command, "--help"]).output
        assert "Example" in help_text and f"mf360 {command}" in help_text


# -- reconstructions ---------------------------------------------------------------------------


def test_reconstruction_matches_evaluation_and_keeps_the_visible_patches(recon) -> None:
    from mf360.train.eval.scores import evaluate_batches

    model, stats, frame, r = recon
    # The same frame scored by the evaluation code, as one batch of the loader's layout.
    batch = {
        "lidar": torch.from_numpy(frame.lidar[None]),
        "camera": torch.from_numpy(frame.camera[None]),
        "camera_valid": torch.from_numpy(frame.camera_valid[None]),
        "sample_id": torch.tensor([frame.index]),
    }
    summary = evaluate_batches(model, [batch], stats, torch.device("cpu"), seed=0).summary()
    for name, scored in (("with_camera", "camera"), ("without_camera", "camera_zeros")):
        assert r.ms_ssim[name] == pytest.approx(summary[scored]["ms_ssim_masked"], abs=1e-6)
        assert r.range_mae_m[name] == pytest.approx(summary[scored]["range_mae_masked_m"], rel=1e-5)
        # Visible patches are the input, in physical units; empty pixels stay empty.
        pano = r.panoramas[name]
        visible = ~r.masked & frame.valid
        np.testing.assert_allclose(pano[:, visible], frame.lidar[:, visible], rtol=1e-5, atol=1e-4)
        assert np.all(pano[:, ~frame.valid] == 0)
    assert r.masked.mean() == pytest.approx(model.config.mask_ratio)
    # The mask is whole 8 x 8 patches.
    patches = r.masked.reshape(r.masked.shape[0] // 8, 8, -1, 8)
    assert np.all(patches.min(axis=(1, 3)) == patches.max(axis=(1, 3)))
    assert np.array_equal(r.valid, frame.valid)


def test_reconstruction_pngs_share_limits_and_show_the_mask(
    shards: Path, checkpoint: Path, recon, tmp_path: Path
) -> None:
    _, _, frame, r = recon
    out = invoke(
        [
            "visualize",
            str(shards),
            "--out",
            str(tmp_path),
            "--split",
            "test",
            "--index",
            "0",
            "--checkpoint",
            str(checkpoint.parent),
            "--device",
            "cpu",
        ]
    )
    assert "wrote 8 PNG(s)" in out
    for c, name in enumerate(("range_m", "intensity", "height_m")):
        image = read_png(tmp_path / f"{frame.stem}_recon_{name}.png")
        assert_not_blank(image)
        values = getattr(frame, name)
        lo, hi = np.percentile(values[frame.valid].astype(np.float64), [1, 99])

        # The outline, by brute force: a display pixel of a masked patch with a 4-neighbour
        # outside the masked patches (neighbours beyond the image's edge do not count).
        big = np.repeat(r.masked, ROW_SCALE, axis=0)
        border = np.zeros_like(big)
        for y, x in zip(*np.nonzero(big), strict=True):
            for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                yy, xx = y + dy, x + dx
                if 0 <= yy < big.shape[0] and 0 <= xx < big.shape[1] and not big[yy, xx]:
                    border[y, x] = True

        def block(
            v: np.ndarray,
            masked: np.ndarray | None = None,
            shown: np.ndarray = frame.valid,
            lo: float = lo,
            hi: float = hi,
            cmap: str = "viridis",
            outline: bool = False,
            border: np.ndarray = border,
        ) -> np.ndarray:
            rgb = viridis(v, lo, hi, cmap)
            rgb[~shown] = EMPTY
            if masked is not None:
                rgb[masked] = MASKED
            rgb = np.repeat(rgb, ROW_SCALE, axis=0)
            if outline:
                rgb[border] = (255, 255, 255)
            return rgb

        raw = {p: r.raw[p][c] for p in ("with_camera", "without_camera")}
        # Raw predictions: every pixel of a masked patch, also where the target has no return.
        shown = frame.valid | r.masked
        scored = frame.valid & r.masked
        errors = {p: np.abs(raw[p] - values) for p in raw}
        err_hi = np.percentile(np.concatenate([e[scored] for e in errors.values()]), 99)
        # Masked input, both raw reconstructions, both error maps (plasma, 0 .. 99th percentile
        # of both), the target: the LiDAR panels with the target's colour limits.
        spots = [
            find_exact(image, block(values, r.masked)),
            find_exact(image, block(raw["with_camera"], shown=shown, outline=True)),
            find_exact(image, block(raw["without_camera"], shown=shown, outline=True)),
            find_exact(image, block(errors["with_camera"], shown=scored, lo=0.0, hi=err_hi, cmap="plasma", outline=True)),
            find_exact(image, block(errors["without_camera"], shown=scored, lo=0.0, hi=err_hi, cmap="plasma", outline=True)),
            find_exact(image, block(values)),
        ]  # fmt: skip
        rows = [s[0] for s in spots]
        assert rows == sorted(rows) and len(set(rows)) == len(spots)
        assert len({s[1] for s in spots}) == 1
        # The raw prediction differs from the valid-masked one exactly off the target's returns.
        differs = raw["with_camera"] != r.panoramas["with_camera"][c]
        assert np.array_equal(
            differs & r.masked, r.masked & ~frame.valid & (raw["with_camera"] != 0)
        )
        assert 0 < border.sum() < big.sum()


def test_reconstruction_titles_fit_on_one_line_without_markup(recon) -> None:
    from mf360.viz.figures import FONT_SIZE, new_figure, wrap_text
    from mf360.viz.panels import View, reconstruction_panels

    _, _, frame, r = recon
    canvas, _ = new_figure(100, 100)
    renderer = canvas.get_renderer()
    # The demo's panoramas are 256 wide, the narrowest drawn: titles must fit there too.
    for width in (WIDTH, 256):
        cols = slice(0, width)
        lidar = {k: frame.tensors[k][:, cols] for k in frame.channels}
        narrow = dataclasses.replace(frame, tensors={**frame.tensors, **lidar})
        panels = reconstruction_panels(
            narrow, "range_m", r.masked[:, cols], r.raw["with_camera"][0][:, cols],
            r.raw["without_camera"][0][:, cols], r.ms_ssim, View(ROW_SCALE),
        )  # fmt: skip
        assert len(panels) == 7
        for panel in panels:
            assert "`" not in panel.title and "*" not in panel.title
            wrapped = wrap_text(renderer, panel.title, FONT_SIZE, width + RIGHT_PX - 8)
            assert "\n" not in wrapped, (width, panel.title)


# -- calibration overlay -------------------------------------------------------------------------


def mei_reference(points_cam: np.ndarray, intr) -> np.ndarray:
    """The MEI model written out: unit sphere, shifted pinhole, radial + tangential, pixels."""
    s = points_cam / np.linalg.norm(points_cam, axis=1, keepdims=True)
    x, y = s[:, 0] / (s[:, 2] + intr.xi), s[:, 1] / (s[:, 2] + intr.xi)
    r2 = x * x + y * y
    radial = 1 + intr.k1 * r2 + intr.k2 * r2 * r2
    xd = x * radial + 2 * intr.p1 * x * y + intr.p2 * (r2 + 2 * x * x)
    yd = y * radial + intr.p1 * (r2 + 2 * y * y) + 2 * intr.p2 * x * y
    return np.stack([intr.gamma1 * xd + intr.u0, intr.gamma2 * yd + intr.v0], axis=1)


def test_overlay_points_are_projected_by_the_mei_model_and_fall_inside_the_image(
    synth_world: Path,
) -> None:
    from mf360.datasets.kitti360.calibration import load_calibration
    from mf360.datasets.scan import read_scan
    from mf360.viz.overlay import draw_points, fisheye_points

    calib = load_calibration(synth_world / "calibration")
    scan = synth_world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points" / "data" / "0000000001.bin"
    points = read_scan(scan)
    for k in (2, 3):
        intr = calib.fisheye[k]
        fp = fisheye_points(points, calib, k)
        assert fp.uv.shape[0] > 1000
        t = calib.velo_to_cam(k)
        cam = points[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        ref = mei_reference(cam, intr)
        np.testing.assert_allclose(fp.uv, ref[fp.index], atol=1e-6)
        col, row = np.floor(fp.uv[:, 0] + 0.5), np.floor(fp.uv[:, 1] + 0.5)
        assert np.all((col >= 0) & (col < intr.width) & (row >= 0) & (row < intr.height))
        # Every point within 80 deg of the optical axis that lands in the image is drawn.
        off_axis = np.degrees(np.arccos(cam[:, 2] / np.linalg.norm(cam, axis=1)))
        rc, rr = np.floor(ref[:, 0] + 0.5), np.floor(ref[:, 1] + 0.5)
        inside = (off_axis < 80) & (rc >= 0) & (rc < intr.width) & (rr >= 0) & (rr < intr.height)
        assert set(np.flatnonzero(inside)) <= set(fp.index.tolist())
        np.testing.assert_allclose(
            fp.range_m, np.linalg.norm(points[fp.index, :3], axis=1), rtol=1e-6
        )

        # Drawing with radius 0: exactly the hit pixels change, each to the nearest point's colour.
        image = np.full((intr.height, intr.width, 3), 128, np.uint8)
        limits = (5.0, 40.0)
        drawn = draw_points(image, fp.uv, fp.range_m, limits, radius=0)
        nearest: dict[tuple[int, int], float] = {}
        for c, r_, d in zip(col.astype(int), row.astype(int), fp.range_m, strict=True):
            nearest[(r_, c)] = min(d, nearest.get((r_, c), math.inf))
        changed = np.argwhere(np.any(drawn != image, axis=2))
        hit = np.array(sorted(nearest))
        assert set(map(tuple, changed)) <= set(map(tuple, hit))
        got = drawn[hit[:, 0], hit[:, 1]]
        want = viridis(np.array([nearest[tuple(h)] for h in hit]), *limits)
        np.testing.assert_array_equal(got, want)


def test_overlay_cli_writes_both_cameras(synth_world: Path, tmp_path: Path) -> None:
    invoke(["visualize", str(synth_world), "--overlay", "--frame", "0:1", "--out", str(tmp_path)])
    for k in (2, 3):
        path = tmp_path / f"{SEQ_TRAIN}_0000000001_overlay_image_{k:02d}.png"
        image = read_png(path)
        assert_not_blank(image)
        assert image.shape[0] > 350 and image.shape[1] > 350
        # The raw fish-eye image is in the figure, unscaled, where no point was drawn.
        raw = read_png(
            synth_world
            / "data_2d_raw"
            / SEQ_TRAIN
            / f"image_{k:02d}"
            / "data_rgb"
            / "0000000001.png"
        )
        top = raw[:40]  # the sky: above the LiDAR's field of view, no points there
        find_exact(image, top)


# -- training curves -----------------------------------------------------------------------------


def test_training_curves_from_metrics_csv(tmp_path: Path) -> None:
    from mf360.train.metrics import write_metrics_csv

    rows = [
        {
            "epoch": e,
            "step": 10 * e,
            "train_loss": 1.0 / e,
            "val_loss": 1.1 / e,
            "val_loss_no_cam": 1.5 / e,
            "ssim_full_input": 0.6 + 0.07 * e,
            "ssim_no_cam": 0.5 + 0.03 * e,
        }
        for e in range(1, 6)
    ]
    rows[2]["ssim_no_cam"] = None  # a blank cell
    run = tmp_path / "run"
    write_metrics_csv(run / "metrics.csv", rows)
    invoke(["visualize", "--metrics", str(run), "--out", str(tmp_path / "png")])
    full = read_png(tmp_path / "png" / "training_curves.png")
    assert_not_blank(full)
    assert full.shape[1] > 1000 and full.shape[0] > 300

    # The paper's CSV: only the two MS-SSIM columns, one panel.
    paper = tmp_path / "paper.csv"
    paper.write_text("epoch,ssim_full_input,ssim_no_cam\n1,0.8,0.6\n2,0.9,0.65\n3,0.95,0.66\n")
    invoke(["visualize", "--metrics", str(paper), "--out", str(tmp_path / "paper")])
    one = read_png(tmp_path / "paper" / "training_curves.png")
    assert_not_blank(one)
    assert one.shape[1] < full.shape[1] * 0.7

    bad = tmp_path / "bad.csv"
    bad.write_text("step,loss\n1,2\n")
    result = CliRunner().invoke(main, ["visualize", "--metrics", str(bad), "--out", str(tmp_path)])
    assert result.exit_code != 0 and "bad.csv" in result.output and "epoch" in result.output


# -- point clouds --------------------------------------------------------------------------------


def pixel_elevation_deg(rows: np.ndarray, height: int) -> np.ndarray:
    return 3.0 - (rows + 0.5) * 28.0 / height


def test_export_points_original_panorama(shards: Path, tmp_path: Path) -> None:
    import open3d as o3d

    table = all_rows(shards, "test")
    out = tmp_path / "frame.ply"
    invoke(["export-points", str(shards), "--split", "test", "--index", "3", "--out", str(out)])
    cloud = o3d.io.read_point_cloud(str(out))
    xyz, rgb = np.asarray(cloud.points), np.asarray(cloud.colors)
    range_m = tensor(table, "range_m", 3)
    rows, cols = np.nonzero(range_m > 0)
    assert xyz.shape == (rows.size, 3)
    # Each point lies at the stored range on its pixel-centre ray.
    np.testing.assert_allclose(np.linalg.norm(xyz, axis=1), range_m[rows, cols], rtol=1e-5)
    elevation = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
    np.testing.assert_allclose(elevation, pixel_elevation_deg(rows, 64), atol=1e-3)
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    want = -np.degrees(np.pi * (2 * (cols + 0.5) / WIDTH - 1))
    np.testing.assert_allclose(np.mod(azimuth - want + 180, 360) - 180, 0, atol=1e-3)
    lo, hi = np.percentile(range_m[range_m > 0].astype(np.float64), [1, 99])
    np.testing.assert_array_equal(
        np.rint(rgb * 255).astype(np.uint8), viridis(range_m[rows, cols], lo, hi)
    )
    # The library call behind the command says what it wrote.
    from mf360.viz.point_export import export_points

    done = export_points(shards, tmp_path / "again.ply", "test", index=3)
    frame_id = table.column("frame")[3].as_py()
    assert (done.key, done.index, done.points) == (f"{SEQ_TEST}:{frame_id:010d}", 3, rows.size)
    np.testing.assert_allclose(done.limits, (lo, hi), rtol=1e-6)
    assert (tmp_path / "again.ply").read_bytes() == out.read_bytes()


def test_export_points_reconstruction(
    shards: Path, checkpoint: Path, recon, tmp_path: Path
) -> None:
    import open3d as o3d

    _, _, frame, r = recon
    out = tmp_path / "recon.ply"
    invoke(
        [
            "export-points",
            str(checkpoint),
            str(shards),
            "--split",
            "test",
            "--index",
            "0",
            "--no-camera",
            "--masked-only",
            "--device",
            "cpu",
            "--out",
            str(out),
        ]
    )
    range_m = r.panoramas["without_camera"][0]
    keep = r.masked & frame.valid & (range_m > 0)
    xyz = np.asarray(o3d.io.read_point_cloud(str(out)).points)
    assert xyz.shape == (int(keep.sum()), 3)
    np.testing.assert_allclose(np.linalg.norm(xyz, axis=1), range_m[keep], rtol=1e-5)


def test_fisheye_docs_api_block_runs_on_the_real_sample(
    real_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import re

    text = (Path(__file__).resolve().parents[2] / "docs" / "fisheye.md").read_text()
    block = re.search(r"## API\n.*?```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(real_dir)
    scope: dict = {}
    exec(compile(block, "docs/fisheye.md", "exec"), scope)
    # What the comments promise, checked against the formulas they name.
    assert scope["uv"].shape == (2, 2) and scope["ok"].all()  # `valid` is reused below
    assert np.allclose(np.linalg.norm(scope["rays"], axis=1), 1.0)
    points = scope["points_cam"]
    assert np.allclose(scope["rays"], points / np.linalg.norm(points, axis=1, keepdims=True), atol=1e-6)  # fmt: skip
    assert scope["camera"].shape == (64, 1024, 3) and scope["camera"].dtype == np.uint8
    assert scope["valid"].shape == (64, 1024) and scope["valid"].dtype == bool


def test_few_epochs_get_per_step_curves(tmp_path: Path) -> None:
    import csv

    from helpers.fakeshards import make_dataset

    from mf360.viz.curves import training_curves

    shards = tmp_path / "shards"
    make_dataset(shards, {"train": 4, "val": 0}, width=128, camera_size=(32, 128), rows_per_shard=4)
    run = tmp_path / "run"
    common = ["--out", str(run), "--batch-size", "2", "--device", "cpu", "--workers", "0", "--val-split", "", "--no-tensorboard", "-q", "--log-every", "1"]  # fmt: skip
    invoke(["train", str(shards), *common, "--epochs", "2", "--max-steps", "2"])
    # A killed run may have logged steps past its last checkpoint: a resume drops them.
    with open(run / "steps.csv", "a", encoding="utf-8") as fh:
        fh.write("3,1.5,9.9,0,1\n")
    invoke(["train", *common, "--resume", "--max-steps", "4"])
    with open(run / "steps.csv", newline="") as fh:
        steps = list(csv.DictReader(fh))
    with open(run / "metrics.csv", newline="") as fh:
        epochs = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in steps] == [1, 2, 3, 4]
    assert [float(r["epoch"]) for r in steps] == [0.5, 1.0, 1.5, 2.0]
    # With --log-every 1 each row is one step's loss: an epoch's mean is its metrics.csv row.
    for e, row in enumerate(epochs):
        mean = np.mean([float(r["train_loss"]) for r in steps[2 * e : 2 * e + 2]])
        assert mean == pytest.approx(float(row["train_loss"]), rel=1e-5)

    green = np.array([0x98, 0xDF, 0x8A])  # the per-step line's colour
    columns = {k: np.array([float(r[k]) for r in epochs]) for k in ("epoch", "train_loss")}
    step_columns = {k: np.array([float(r[k]) for r in steps]) for k in ("epoch", "train_loss")}
    with_steps = training_curves(columns, steps=step_columns)
    without = training_curves(columns)
    assert (np.abs(with_steps.astype(int) - green).sum(axis=2) < 6).sum() > 50
    assert (np.abs(without.astype(int) - green).sum(axis=2) < 6).sum() == 0
    # The CLI reads RUN_DIR/steps.csv beside metrics.csv.
    invoke(["visualize", "--metrics", str(run), "--out", str(tmp_path / "png")])
    drawn = read_png(tmp_path / "png" / "training_curves.png")
    assert (np.abs(drawn.astype(int) - green).sum(axis=2) < 6).sum() > 50


def test_a_title_too_long_for_a_narrow_panel_falls_back_to_its_short_form() -> None:
    from mf360.viz.figures import Panel, compose

    image = np.zeros((64, 256, 3), np.uint8)
    long = "range: 3-D range of the nearest point in metres; 0 = empty pixel, no return: dark grey"
    wrapped = compose([Panel(image, title=long)])
    short = compose([Panel(image, title="range [m]")])
    fallback = compose([Panel(image, title=long, short_title="range [m]")])
    assert wrapped.image.shape[0] > short.image.shape[0]  # the long title takes two lines
    assert fallback.image.shape == short.image.shape and np.array_equal(fallback.image, short.image)
    # Wide enough for the long title: it is kept.
    wide = np.zeros((64, 1024, 3), np.uint8)
    kept = compose([Panel(wide, title=long, short_title="range [m]")])
    assert not np.array_equal(kept.image, compose([Panel(wide, title="range [m]")]).image)
    assert kept.image.shape == compose([Panel(wide, title="range [m]")]).image.shape
