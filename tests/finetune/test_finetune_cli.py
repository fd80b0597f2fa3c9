"""`mf360 finetune` and `mf360 evaluate-seg` end to end on labelled synthetic shards (tests/helpers/segshards.py)."""

from __future__ import annotations

import csv
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner, Result
from helpers.procs import free_port, run_ranks
from helpers.segshards import convert, make_dataset

from mf360.cli import main
from mf360.datasets.semantickitti.labels import load_class_map
from mf360.finetune.data import LabelledSplit, ShardBatches
from mf360.finetune.encoder import encoder_state
from mf360.finetune.loop import load_finetune_checkpoint
from mf360.shards.normalize import NormStats
from mf360.train.checkpoint import load_checkpoint

SPLITS = {"train": 8, "val": 3}
WIDTH = 128


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(source root, LiDAR-only shards as `--cameras none` writes them) with label and index columns."""
    return make_dataset(tmp_path_factory.mktemp("seg"), SPLITS, width=WIDTH, camera_size=None)


@pytest.fixture(scope="module")
def pretrained(dataset: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A LiDAR-only MAE pre-trained for a few steps on the same shards (`mf360 train`)."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("pretrain")
    result = _invoke(
        "train", str(dataset[1]), "--out", str(out), "--fusion", "none", "--epochs", "1",
        "--batch-size", "2", "--device", "cpu", "--num-workers", "0", "--val-split", "",
        "--no-tensorboard", "--lr", "1e-3",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return out


def _invoke(*args: str) -> Result:
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def _finetune(shards: Path, out: Path, *extra: str) -> Result:
    return CliRunner().invoke(
        main,
        ["finetune", str(shards), "--out", str(out), "--batch-size", "2", "--device", "cpu",
         "--lr", "3e-3", "--quiet", *extra],
    )  # fmt: skip


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_finetune_checkpoint(run)["model"]


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _read_split(shards: Path, split: str) -> list[dict[str, Any]]:
    """Every row of a split read with plain pyarrow (independent of mf360's reader)."""
    manifest = json.loads((shards / "manifest.json").read_text())
    rows = []
    for entry in manifest["splits"][split]["shards"]:
        table = pq.read_table(shards / entry["file"])
        for r in table.to_pylist():
            h, w = manifest["tensors"]["label"]["shape"]
            pano = {
                n: np.asarray(r[n], dtype=manifest["tensors"][n]["dtype"]).reshape(h, w)
                for n in ("range_m", "intensity", "height_m", "label", "index")
            }
            rows.append({**pano, "scan_file": r["scan_file"]})
    return rows


def _predict(run: Path, rows: list[dict[str, Any]]) -> list[np.ndarray]:
    """Predictions of the fine-tuned network, normalising by hand with the stored statistics."""
    from mf360.finetune.loop import load_segmentation_net

    net, extra = load_segmentation_net(run)
    mean = np.array(extra["stats"]["lidar_mean"], np.float32)[:, None, None]
    std = np.array(extra["stats"]["lidar_std"], np.float32)[:, None, None]
    out = []
    for r in rows:
        lidar = np.stack([r["range_m"], r["intensity"], r["height_m"]])
        valid = r["range_m"] > 0
        x = np.where(valid, (lidar - mean) / std, 0.0).astype(np.float32)
        with torch.no_grad():
            logits = net(torch.from_numpy(x)[None], torch.from_numpy(valid)[None])
        out.append(logits[0, 1:].argmax(0).numpy() + 1)
    return out


def _iou_brute_force(truth: np.ndarray, pred: np.ndarray, k: int) -> list[float | None]:
    """IoU of classes 1..K-1 over the elements with truth != 0, counted class by class."""
    keep = truth != 0
    t, p = truth[keep], pred[keep]
    out: list[float | None] = []
    for c in range(1, k):
        tp = int(np.sum((t == c) & (p == c)))
        fp = int(np.sum((t != c) & (p == c)))
        fn = int(np.sum((t == c) & (p != c)))
        out.append(tp / (tp + fp + fn) if tp + fp + fn else None)
    return out


def _pixel_of_points(points: np.ndarray, h: int, w: int) -> np.ndarray:
    """Pixel id of every point by the formula of DESIGN.md (float64), -1 outside the FOV."""
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    r = np.sqrt(x * x + y * y + z * z)
    up, down = np.deg2rad(3.0), np.deg2rad(-25.0)
    row = np.floor((1.0 - (np.arcsin(z / r) - down) / (up - down)) * h).astype(int)
    col = np.floor(0.5 * (1.0 - np.arctan2(y, x) / np.pi) * w).astype(int) % w
    return np.where((row >= 0) & (row < h), row * w + col, -1)


def _check_point_scores(
    report: dict[str, Any],
    root: Path,
    rows: list[dict[str, Any]],
    preds: list[np.ndarray],
    names: tuple[str, ...],
    lookup: np.ndarray | None = None,
) -> None:
    """Point IoU of the report against every point of every scan taking its pixel's prediction.

    `lookup`: raw semantic id -> training id (default: SemanticKITTI's learning map).
    """
    lookup = load_class_map().lookup if lookup is None else lookup
    truth, pred, dropped = [], [], 0
    for r, frame_pred in zip(rows, preds, strict=True):
        scan = root / r["scan_file"]
        points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
        raw = np.fromfile(scan.parent.parent / "labels" / (scan.stem + ".label"), dtype="<u4")
        pix = _pixel_of_points(points, *frame_pred.shape)
        labels = lookup[raw & 0xFFFF]
        truth.append(labels)
        pred.append(np.where(pix >= 0, frame_pred.reshape(-1)[np.maximum(pix, 0)], 0))
        dropped += int(np.sum((pix < 0) & (labels != 0)))
    want = _iou_brute_force(np.concatenate(truth), np.concatenate(pred), len(names))
    got = [report["point"]["iou"][n] for n in names[1:]]
    assert [g is None for g in got] == [w is None for w in want]
    np.testing.assert_allclose(
        [g for g in got if g is not None], [w for w in want if w is not None]
    )
    assert report["meta"]["dropped_labelled_points"] == dropped > 0


# -- the whole path ---------------------------------------------------------------------------


def test_finetune_then_evaluate_seg_scores_pixels_and_points(
    dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    root, shards = dataset
    run, out = tmp_path / "run", tmp_path / "eval"
    result = _finetune(shards, run, "--init", "scratch", "--epochs", "3")
    assert result.exit_code == 0, result.output
    state = load_finetune_checkpoint(run)
    assert state["step"] == 3 * 4  # 8 frames, batch 2
    assert (
        state["extra"]["stats"]
        == NormStats.from_manifest(json.loads((shards / "manifest.json").read_text())).to_dict()
    )  # scratch: the fine-tuning shards' own statistics
    history = list(csv.DictReader((run / "history.csv").open()))
    assert [int(r["step"]) for r in history] == [10, 12]

    result = _invoke(
        "evaluate-seg", str(run), str(shards), "--out", str(out), "--root", str(root),
        "--panels", "2", "--device", "cpu",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((out / "seg_eval.json").read_text())
    names = load_class_map().names
    rows = _read_split(shards, "val")
    preds = _predict(run, rows)
    truth = np.stack([r["label"] for r in rows])
    want = _iou_brute_force(truth, np.stack(preds), len(names))
    got = [report["pixel"]["iou"][n] for n in names[1:]]
    assert [g is None for g in got] == [w is None for w in want]
    np.testing.assert_allclose(
        [g for g in got if g is not None], [w for w in want if w is not None], rtol=1e-12
    )
    present = [w for w in want if w is not None]
    assert report["pixel"]["miou"] == pytest.approx(np.mean(present), rel=1e-12)

    _check_point_scores(report, root, rows, preds, names)
    table = list(csv.DictReader((out / "seg_eval.csv").open()))
    assert table[-1]["class"] == "mIoU"
    assert float(table[-1]["point_iou"]) == pytest.approx(report["point"]["miou"], abs=1e-6)
    import cv2

    for name in ("seg_confusion.png", "seg_confusion_points.png", "seg_panel_08_0.png",
                 "seg_panel_08_2.png"):  # fmt: skip
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 200 and image.std() > 10, name


def test_point_level_is_skipped_with_a_note_without_root_or_index(
    dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    root, shards = dataset
    run = tmp_path / "run"
    assert _finetune(shards, run, "--init", "scratch", "--max-steps", "1").exit_code == 0
    result = _invoke("evaluate-seg", str(run), str(shards), "--out", str(tmp_path / "a"))
    assert result.exit_code == 0 and "point-level scores skipped: no --root" in result.output
    assert "point" not in json.loads((tmp_path / "a" / "seg_eval.json").read_text())
    no_index = tmp_path / "no_index"
    convert(root, no_index, SPLITS, width=WIDTH, store_index=False)
    result = _invoke(
        "evaluate-seg", str(run), str(no_index), "--out", str(tmp_path / "b"), "--root", str(root)
    )
    assert result.exit_code == 0 and "no `index` column" in result.output
    # A root whose scans are not the converted ones is refused, not scored.
    other = make_dataset(tmp_path / "other", SPLITS, width=WIDTH, seed=5)[0]
    result = CliRunner().invoke(
        main,
        ["evaluate-seg", str(run), str(shards), "--out", str(tmp_path / "c"), "--root", str(other)],
    )
    assert result.exit_code == 1 and "does not give the panorama" in result.output


def test_resume_through_the_cli_gives_the_same_weights(
    dataset: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    shards = dataset[1]
    args = ("--init", "scratch", "--epochs", "3", "--checkpoint-every", "5", "--seed", "2")
    assert _finetune(shards, tmp_path / "full", *args).exit_code == 0

    from mf360.finetune import loop

    original = loop._Run._after_step

    def killed_after_step_7(self: Any, loss: float) -> None:
        original(self, loss)
        if self.step == 7:
            raise KeyboardInterrupt  # killed between checkpoints (last one: step 5)

    monkeypatch.setattr(loop._Run, "_after_step", killed_after_step_7)
    result = _finetune(shards, tmp_path / "part", *args)
    assert result.exit_code != 0
    assert load_finetune_checkpoint(tmp_path / "part")["step"] == 5
    monkeypatch.setattr(loop._Run, "_after_step", original)
    result = _finetune(shards, tmp_path / "part", *args, "--resume")
    assert result.exit_code == 0, result.output
    assert load_finetune_checkpoint(tmp_path / "part")["step"] == 12
    assert _equal(_weights(tmp_path / "full"), _weights(tmp_path / "part"))
    # Another label subset is not the same run: refused by option name before any work.
    result = _finetune(shards, tmp_path / "part", *args, "--resume", "--label-fraction", "0.5")
    assert result.exit_code == 2, result.output
    assert "changed: --label-fraction 0.5 (the run has 1.0)" in result.output
    # The stored options are read back: --resume alone (no SHARDS_DIR, no --init) is the same run.
    result = _invoke("finetune", "--out", str(tmp_path / "part"), "--resume", "--quiet")
    assert result.exit_code == 0, result.output
    assert _equal(_weights(tmp_path / "full"), _weights(tmp_path / "part"))


def test_config_file_sets_options_and_the_command_line_wins(
    dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    shards = dataset[1]
    first = tmp_path / "first"
    args = ("--init", "scratch", "--max-steps", "2", "--seed", "3", "--label-fraction", "0.5")
    assert _finetune(shards, first, *args).exit_code == 0
    stored = json.loads((first / "config.json").read_text())["options"]
    assert stored["shards_dir"] == str(shards.absolute()) and stored["label_fraction"] == 0.5

    # A run's config.json as --config repeats the run (same frames, same weights) elsewhere.
    again = tmp_path / "again"
    result = _invoke("finetune", "--out", str(again), "--config", str(first / "config.json"))
    assert result.exit_code == 0, result.output
    assert _equal(_weights(first), _weights(again))
    assert (first / "train_frames.txt").read_text() == (again / "train_frames.txt").read_text()

    # A flat file of option names; an option on the command line wins over the file.
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps({"init": "scratch", "max_steps": 1, "seed": 3, "lr": 1e-3}))
    result = _finetune(shards, tmp_path / "flat", "--config", str(flat), "--max-steps", "3")
    assert result.exit_code == 0, result.output
    options = json.loads((tmp_path / "flat" / "config.json").read_text())["options"]
    assert (options["max_steps"], options["lr"], options["seed"]) == (3, 3e-3, 3)
    assert load_finetune_checkpoint(tmp_path / "flat")["step"] == 3


def test_config_file_errors_name_the_file_and_the_option(
    dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    shards = dataset[1]
    cases = [
        ({"init": "scratch", "label_fracton": 0.5}, "unknown option 'label_fracton'", "label_fraction"),
        ({"init": "scratch", "label_fraction": 2}, "'--label-fraction'", "(in "),
        ({"init": "scratch", "head": "mlp"}, "'--head'", "(in "),
        ([1, 2], "holds a JSON object of options", ""),
    ]  # fmt: skip
    for content, text, more in cases:
        path = tmp_path / "c.json"
        path.write_text(json.dumps(content))
        result = _finetune(shards, tmp_path / "run", "--config", str(path))
        assert result.exit_code == 2 and text in result.output and more in result.output, (
            content,
            result.output,
        )
        assert str(path) in result.output and "Traceback" not in result.output
    result = _invoke("finetune", "--out", str(tmp_path / "run"))
    assert result.exit_code == 2 and "Missing argument 'SHARDS_DIR'" in result.output
    result = _finetune(shards, tmp_path / "run")
    assert result.exit_code == 2 and "Missing option '--init'" in result.output


def test_freeze_encoder_keeps_the_pretrained_encoder_bitwise(
    dataset: tuple[Path, Path], pretrained: Path, tmp_path: Path
) -> None:
    shards = dataset[1]
    run = tmp_path / "probe"
    result = _finetune(shards, run, "--init", str(pretrained), "--freeze-encoder", "--epochs", "2")
    assert result.exit_code == 0, result.output
    mae = load_checkpoint(pretrained / "checkpoint.pt")
    state = load_finetune_checkpoint(run)
    encoder = {
        k[len("encoder.") :]: v for k, v in state["model"].items() if k.startswith("encoder.")
    }
    assert _equal(encoder, encoder_state(mae["model"]))
    assert state["extra"]["stats"] == mae["stats"]  # the pre-training run's statistics
    # Not frozen: the encoder moves, the head too.
    run2 = tmp_path / "full"
    assert _finetune(shards, run2, "--init", str(pretrained), "--epochs", "2").exit_code == 0
    moved = load_finetune_checkpoint(run2)["model"]
    assert not torch.equal(
        moved["encoder.blocks.0.attn.qkv.weight"], mae["model"]["blocks.0.attn.qkv.weight"]
    )
    heads = [k for k in moved if k.startswith("head.")]
    assert any(not torch.equal(moved[k], state["model"][k]) for k in heads)


def test_label_fraction_is_seeded_and_reproducible(
    dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    shards = dataset[1]
    keys = [f"00:{i}" for i in range(SPLITS["train"])]

    def chosen(run: Path) -> list[str]:
        return (run / "train_frames.txt").read_text().split()

    def reference(seed: int, count: int) -> set[str]:
        rank = sorted(keys, key=lambda k: hashlib.sha256(f"{seed}\0{k}".encode()).digest())
        return set(rank[:count])

    runs = {}
    for name, extra in {"a": ("--seed", "0"), "b": ("--seed", "0"), "c": ("--seed", "1"),
                        "d": ("--seed", "1", "--label-seed", "0")}.items():  # fmt: skip
        runs[name] = tmp_path / name
        args = ("--init", "scratch", "--label-fraction", "0.5", "--max-steps", "2", *extra)
        result = _finetune(shards, runs[name], *args)
        assert result.exit_code == 0, result.output
    assert chosen(runs["a"]) == chosen(runs["b"]) and len(chosen(runs["a"])) == 4
    assert set(chosen(runs["a"])) == reference(0, 4)
    assert set(chosen(runs["c"])) == reference(1, 4) != reference(0, 4)
    assert chosen(runs["d"]) == chosen(runs["a"])  # the subset follows --label-seed only
    assert _equal(_weights(runs["a"]), _weights(runs["b"]))  # same seed, same bytes


def test_class_weights_from_the_training_pixels(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    shards = dataset[1]
    result = _finetune(
        shards,
        tmp_path / "w",
        "--init",
        "scratch",
        "--max-steps",
        "1",
        "--class-weights",
        "inverse",
    )
    assert result.exit_code == 0, result.output
    weights = np.array(load_finetune_checkpoint(tmp_path / "w")["finetune_config"]["class_weights"])
    labels = np.stack([r["label"] for r in _read_split(shards, "train")])
    counts = np.bincount(labels.ravel(), minlength=20).astype(float)
    counts[0] = 0
    share = counts / counts.sum()
    want = np.where(counts > 0, 1 / (share + 0.001), 0.0)
    want /= want[counts > 0].mean()
    np.testing.assert_allclose(weights, want, rtol=1e-12)
    bad = _finetune(shards, tmp_path / "x", "--init", "scratch", "--class-weights", "1,2")
    assert bad.exit_code == 2 and "2 weights for 20 classes" in bad.output


def test_user_errors_are_one_line(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    from helpers.fakeshards import make_dataset as unlabelled

    shards = dataset[1]
    plain = tmp_path / "plain"
    unlabelled(plain, {"train": 4}, width=64, camera_size=(16, 64), rows_per_shard=4)
    cases = [
        (("--init", "scratch"), plain, 1, "no label column"),
        (("--init", str(tmp_path / "missing")), shards, 2, "no such checkpoint"),
        (("--init", "scratch", "--label-fraction", "1.5"), shards, 2, "0<x<=1"),
        (("--init", "scratch", "--layer-decay", "0"), shards, 2, "--layer-decay"),
        (("--init", "scratch", "--batch-size", "9"), shards, 1, "do not fill one batch"),
        (("--init", "scratch", "--resume"), shards, 1, "nothing to resume"),
        (("--init", "scratch", "--train-split", "tset"), shards, 2, "no split 'tset'"),
        (("--init", "scratch", "--preset", "tiny", "--init", str(shards)), shards, 2, "--preset"),
    ]
    for args, data, code, text in cases:
        result = _finetune(data, tmp_path / "run", *args)
        assert result.exit_code == code and text in result.output, (args, result.output)
        assert "Traceback" not in result.output


# -- DDP with gloo on CPU -----------------------------------------------------------------------


def _ddp_worker(rank: int, port: int, shards: str, out: str) -> None:
    from mf360.finetune import FinetuneConfig, FinetuneHooks, finetune, from_scratch
    from mf360.model import get_config
    from mf360.train.distributed import DistContext

    torch.set_num_threads(1)
    data = LabelledSplit(shards, "train")
    stats = NormStats.from_manifest(data.manifest)
    batches = ShardBatches(data, range(len(data)), 2, stats, seed=4, rank=rank, world_size=2)
    seen: list[list[int]] = []

    class Record(FinetuneHooks):
        def on_step(self, step: int, loss: float) -> None:
            pass

    def recording(epoch: int) -> list[Any]:
        out_batches = batches(epoch)
        seen.append([r for b in out_batches for r in b.row_ids])
        return out_batches

    built = from_scratch(get_config("tiny", lidar_size=data.shape), 20, seed=4)
    config = FinetuneConfig(out + "/run", total_steps=4, lr=3e-3)
    result = finetune(
        built.net, recording, config, hooks=Record(), ctx=DistContext(rank, 2, rank),
        init_method=f"tcp://127.0.0.1:{port}",
    )  # fmt: skip
    torch.save(result.net.state_dict(), f"{out}/rank{rank}.pt")
    Path(f"{out}/rank{rank}.json").write_text(json.dumps(seen))


def test_two_process_ddp_sees_disjoint_frames_and_ends_with_identical_weights(
    dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    run_ranks(_ddp_worker, (free_port(), str(dataset[1]), str(tmp_path)))
    seen = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    # 8 frames / (2 ranks x batch 2) = 2 steps per epoch, 4 steps = 2 epochs.
    assert len(seen[0]) == len(seen[1]) == 2
    for epoch in range(2):
        assert len(seen[0][epoch]) == len(seen[1][epoch]) == 4
        assert not set(seen[0][epoch]) & set(seen[1][epoch])
    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert _equal(w0, w1)
    assert load_finetune_checkpoint(tmp_path / "run")["step"] == 4


def test_evaluate_seg_on_the_real_semantickitti_frame(
    semantickitti_dir: Path, tmp_path: Path
) -> None:
    """The real frame converted to shards: the index check holds and every point is scored."""
    root = tmp_path / "root"
    for kind, suffix in (("velodyne", "bin"), ("labels", "label")):
        (root / "sequences/00" / kind).mkdir(parents=True)
        (root / "sequences/00" / kind / f"000000.{suffix}").symlink_to(
            semantickitti_dir / f"000000.{suffix}"
        )
    shards = tmp_path / "shards"
    convert(root, shards, {"train": 1}, width=1024, rows_per_shard=1, row_group_size=1)
    run, out = tmp_path / "run", tmp_path / "eval"
    result = CliRunner().invoke(
        main,
        ["finetune", str(shards), "--out", str(run), "--init", "scratch", "--batch-size", "1",
         "--max-steps", "3", "--lr", "3e-3", "--device", "cpu", "--quiet"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    result = _invoke(
        "evaluate-seg", str(run), str(shards), "--out", str(out), "--split", "train",
        "--root", str(root), "--panels", "1", "--device", "cpu",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((out / "seg_eval.json").read_text())
    rows = _read_split(shards, "train")
    _check_point_scores(report, root, rows, _predict(run, rows), load_class_map().names)
    assert report["point"]["labelled"] == int(
        np.count_nonzero(load_class_map().lookup[
            np.fromfile(semantickitti_dir / "000000.label", dtype="<u4") & 0xFFFF])
    )  # fmt: skip


def test_point_level_on_a_synthetic_kitti360_world(synth_world: Path, tmp_path: Path) -> None:
    """KITTI-360 layout with mf360's label files: converted, fine-tuned, every point scored."""
    from importlib import resources

    shards, run, out = tmp_path / "shards", tmp_path / "run", tmp_path / "eval"
    result = _invoke(
        "convert", str(synth_world), "--out", str(shards), "--width", "256", "--store-index",
        "--cameras", "none", "--workers", "1",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    result = _finetune(shards, run, "--init", "scratch", "--max-steps", "2", "--batch-size", "1")
    assert result.exit_code == 0, result.output
    result = _invoke(
        "evaluate-seg", str(run), str(shards), "--out", str(out), "--split", "test",
        "--root", str(synth_world), "--panels", "0", "--device", "cpu",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((out / "seg_eval.json").read_text())
    # The KITTI-360 table read here: training id = trainId + 1, trainId 255 -> 0 (ignore).
    table = json.loads(resources.files("mf360").joinpath("data/kitti360_labels.json").read_text())
    lookup = np.zeros(1 << 16, dtype=np.uint8)
    for label in table["labels"]:
        lookup[label["id"]] = 0 if label["trainId"] == 255 else label["trainId"] + 1
    rows = _read_split(shards, "test")
    _check_point_scores(
        report, synth_world, rows, _predict(run, rows), tuple(report["classes"]), lookup
    )
