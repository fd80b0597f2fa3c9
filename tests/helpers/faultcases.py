"""Fault cases shared by tests/test_faults.py (which asserts on them) and tools/fault_report.py
(which prints the tables of docs/reliability.md): seeded byte flips in a shard, and bad inputs fed
to the CLI in-process (so that environment failures such as a full disk can be simulated).
"""

from __future__ import annotations

import contextlib
import errno
import json
import re
import shutil
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from click.testing import CliRunner

from helpers.fakeshards import make_dataset
from mf360.cli import main
from mf360.shards.dataset import ShardDataset
from mf360.shards.reader import DataError

SEQ = "2013_05_28_drive_0000_sync"


# -- fixtures shared by the cases ---------------------------------------------------------------


def small_dataset(out: Path) -> Path:
    """8 train rows (2 shards of 2 row groups) and 4 val rows at 64 x 128."""
    make_dataset(
        out, {"train": 8, "val": 4}, width=128, camera_size=(32, 128), rows_per_shard=4,
        row_group_size=2,
    )  # fmt: skip
    return out


def small_checkpoint(data: Path, run: Path) -> Path:
    """A tiny model trained for 2 steps on `data`; returns RUN_DIR/checkpoint.pt."""
    from mf360.train.config import TrainConfig
    from mf360.train.loop import train

    config = TrainConfig(
        shards_dir=str(data), out_dir=str(run), epochs=1, max_steps=2, batch_size=2,
        device="cpu", val_split=None, seed=0,
    )  # fmt: skip
    return train(config).checkpoint


def read_all(root: Path, verify: bool = True) -> list[dict[str, Any]]:
    """Every batch of every split, in order (no shuffling)."""
    out = []
    for split in ("train", "val"):
        ds = ShardDataset(root, split, 2, shuffle=False, drop_last=False, verify=verify)
        out.extend(ds)
    return out


def same_batches(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        for key in ("lidar", "camera", "camera_valid", "frame", "sample_id"):
            # Bitwise: NaN == NaN here, and -0.0 != 0.0.
            if x[key].shape != y[key].shape or x[key].numpy().tobytes() != y[key].numpy().tobytes():
                return False
        if x["sequence"] != y["sequence"]:
            return False
    return True


# -- byte flips --------------------------------------------------------------------------------


@dataclass
class FlipCounts:
    """Outcome of N single-byte flips: caught (a DataError naming the file), silently changed
    delivered values, or no change to any delivered value."""

    flips: int = 0
    caught: int = 0
    silent: int = 0
    unchanged: int = 0
    messages_name_file: int = 0


def flip_trial(data: Path, work: Path, flips: int, seed: int, verify: bool) -> FlipCounts:
    """Flip one byte (seeded position and XOR mask) of a shard, read the whole dataset, compare.

    Every flip starts from a fresh copy of `data`; the shard is drawn among all shards.
    """
    reference = read_all(data)
    shards = sorted(data.glob("*/shard-*.parquet"))
    rng = np.random.default_rng(seed)
    counts = FlipCounts()
    for i in range(flips):
        trial = work / f"flip-{i}"
        shutil.copytree(data, trial)
        victim = trial / shards[int(rng.integers(len(shards)))].relative_to(data)
        raw = bytearray(victim.read_bytes())
        raw[int(rng.integers(len(raw)))] ^= int(rng.integers(1, 256))
        victim.write_bytes(bytes(raw))
        counts.flips += 1
        try:
            got = read_all(trial, verify=verify)
        except DataError as err:
            counts.caught += 1
            counts.messages_name_file += str(victim) in str(err)
        else:
            if same_batches(got, reference):
                counts.unchanged += 1
            else:
                counts.silent += 1
        shutil.rmtree(trial)
    return counts


# -- bad inputs through the CLI ------------------------------------------------------------------


@dataclass
class Outcome:
    """What one bad-input case did."""

    case: str
    command: str
    exit_code: int
    traceback: bool  # an exception escaped the CLI (a traceback for the user)
    message: str  # the last line of output
    leftovers: list[str]  # partial / temp files left behind
    output: str = ""  # everything the command printed


def run_cli(args: list[str]) -> tuple[int, str, bool]:
    """(exit code, output, whether an exception escaped) of `mf360 ARGS` run in-process."""
    result = CliRunner().invoke(main, [str(a) for a in args])
    escaped = result.exception is not None and not isinstance(result.exception, SystemExit)
    output = result.output
    if escaped:
        output += "".join(traceback.format_exception(result.exception))
    return result.exit_code, output, escaped


def leftovers(*folders: Path) -> list[str]:
    found = []
    for folder in folders:
        if folder.exists():
            found += [
                str(p)
                for p in folder.rglob("*")
                if p.name.endswith(".partial") or ".tmp." in p.name
            ]
    return sorted(found)


def last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


@dataclass(frozen=True)
class Case:
    """A bad input, the command that meets it, and what its one-line error must mention."""

    name: str
    expect: str  # regular expression the error message must match
    run: Callable[[Path, dict[str, Path]], tuple[list[str], list[Path]]]
    exit_code: int = 1


@contextlib.contextmanager
def patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def _flip(path: Path, offset: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x5A
    path.write_bytes(bytes(raw))


def _damaged_copy(tmp: Path, env: dict[str, Path]) -> Path:
    data = tmp / "data"
    shutil.copytree(env["data"], data)
    _flip(data / "train" / "shard-00000.parquet", 2000)
    return data


def case_flipped_train(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = _damaged_copy(tmp, env)
    return ["train", data, "--out", tmp / "run", "--max-steps", "1", "--batch-size", "2",
            "--device", "cpu", "--val-split", "", "--no-tensorboard"], [tmp / "run"]  # fmt: skip


def case_flipped_evaluate(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = _damaged_copy(tmp, env)
    return ["evaluate", env["checkpoint"], data, "--no-chamfer", "--out", tmp / "e"], [tmp / "e"]


def case_flipped_visualize(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = _damaged_copy(tmp, env)
    return ["visualize", data, "--split", "train", "--out", tmp / "png"], [tmp / "png"]


def case_flipped_export(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = _damaged_copy(tmp, env)
    return ["export-points", data, "--split", "train", "--out", tmp / "p.ply"], [tmp]


def case_flipped_inspect(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    return ["inspect", _damaged_copy(tmp, env), "--verify"], []


def case_swapped(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = tmp / "data"
    shutil.copytree(env["data"], data)
    other = make_dataset(
        tmp / "other", {"train": 8, "val": 4}, width=128, camera_size=(32, 128),
        rows_per_shard=4, row_group_size=2, seed=1,
    )  # fmt: skip
    assert other
    shutil.copyfile(
        tmp / "other" / "train" / "shard-00000.parquet", data / "train" / "shard-00000.parquet"
    )
    return ["evaluate", env["checkpoint"], data, "--no-chamfer", "--out", tmp / "e"], [tmp / "e"]


def case_missing_shard(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = tmp / "data"
    shutil.copytree(env["data"], data)
    (data / "val" / "shard-00000.parquet").unlink()
    return ["visualize", data, "--split", "val", "--out", tmp / "png"], [tmp / "png"]


def case_incomplete(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = tmp / "data"
    shutil.copytree(env["data"], data)
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["complete"] = False
    (data / "manifest.json").write_text(json.dumps(manifest))
    return ["train", data, "--out", tmp / "run", "--max-steps", "1", "--device", "cpu"], []


def case_no_stats(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    data = tmp / "data"
    shutil.copytree(env["data"], data)
    manifest = json.loads((data / "manifest.json").read_text())
    del manifest["stats"]
    (data / "manifest.json").write_text(json.dumps(manifest))
    return ["train", data, "--out", tmp / "run", "--max-steps", "1", "--device", "cpu",
            "--batch-size", "2", "--no-tensorboard"], [tmp / "run"]  # fmt: skip


def case_merge_missing(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    parts = []
    for name, seq in (("a", "2013_05_28_drive_0000_sync"), ("b", "2013_05_28_drive_0002_sync")):
        part = tmp / name
        shutil.copytree(env["data"], part)
        manifest = json.loads((part / "manifest.json").read_text())
        manifest["options"]["sequences"] = [seq]
        (part / "manifest.json").write_text(json.dumps(manifest))
        parts.append(part)
    (parts[1] / "train" / "shard-00001.parquet").unlink()
    return ["merge", *parts, "--out", tmp / "merged"], [tmp / "merged"]


def _checkpoint_copy(tmp: Path, env: dict[str, Path]) -> Path:
    path = tmp / "checkpoint.pt"
    shutil.copyfile(env["checkpoint"], path)
    return path


def case_checkpoint_flip(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    path = _checkpoint_copy(tmp, env)
    state = torch.load(path, weights_only=True)
    name, weight = next((k, v) for k, v in state["model"].items() if v.numel() > 16)
    # Flip a high exponent bit of one weight, exactly where it sits in the file.
    raw = bytearray(path.read_bytes())
    needle = weight.reshape(-1)[:4].numpy().tobytes()
    at = raw.find(needle)
    assert at >= 0, name
    raw[at + 3] ^= 0x40
    path.write_bytes(bytes(raw))
    return ["evaluate", path, env["data"], "--no-chamfer", "--out", tmp / "e"], [tmp / "e"]


def case_checkpoint_missing_key(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    path = _checkpoint_copy(tmp, env)
    state = torch.load(path, weights_only=True)
    del state["optimizer"]
    torch.save(state, path)
    return ["evaluate", path, env["data"], "--no-chamfer", "--out", tmp / "e"], [tmp / "e"]


def case_checkpoint_huge(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    from mf360.train.checkpoint import DIGEST_KEY, state_digest

    path = _checkpoint_copy(tmp, env)
    state = torch.load(path, weights_only=True)
    state["model_config"]["encoder_dim"] = 2**20
    state[DIGEST_KEY] = state_digest(state)  # a consistent file: only the size is absurd
    torch.save(state, path)
    return ["evaluate", path, env["data"], "--no-chamfer", "--out", tmp / "e"], [tmp / "e"]


class _Evil:
    def __reduce__(self) -> tuple[Any, ...]:
        return (print, ("this must never run",))


def case_checkpoint_pickle(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    path = tmp / "evil.pt"
    torch.save({"format": "mf360.train", "payload": _Evil()}, path)
    return ["evaluate", path, env["data"], "--no-chamfer", "--out", tmp / "e"], [tmp / "e"]


def case_pcd_short(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    path = tmp / "short.pcd"
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
        "COUNT 1 1 1 1\nWIDTH 100\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 100\nDATA binary\n"
    )
    path.write_bytes(header.encode() + np.ones((2, 4), "<f4").tobytes())
    return ["project", path, "--out", tmp / "pano"], [tmp / "pano"]


def case_ply_header_only(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    path = tmp / "empty.ply"
    path.write_text(
        "ply\nformat binary_little_endian 1.0\nelement vertex 100000\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n"
    )
    return ["project", path, "--out", tmp / "pano"], [tmp / "pano"]


def case_bad_intensity(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    path = tmp / "0000000000.bin"
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-20, 20, (1000, 3)), rng.uniform(0, 1, 1000)])
    points[:146, 3] = 3e38
    points.astype("<f4").tofile(path)
    return ["project", path, "--out", tmp / "pano"], [tmp / "pano"]


def _world_copy(tmp: Path, env: dict[str, Path]) -> Path:
    world = tmp / "world"
    shutil.copytree(env["world"], world)
    return world


def _convert_args(world: Path, out: Path) -> list[str]:
    return [
        "convert",
        world,
        "--out",
        out,
        "--workers",
        "1",
        "--width",
        "512",
        "--rows-per-shard",
        "3",
    ]


def case_size_mismatch(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    world = _world_copy(tmp, env)
    for k in (2, 3):
        yaml = world / "calibration" / f"image_{k:02d}.yaml"
        text = yaml.read_text()
        text = re.sub(r"image_width: \d+", "image_width: 400", text)
        yaml.write_text(re.sub(r"image_height: \d+", "image_height: 400", text))
    return _convert_args(world, tmp / "out"), [tmp / "out"]


def case_gamma_zero(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    world = _world_copy(tmp, env)
    yaml = world / "calibration" / "image_02.yaml"
    yaml.write_text(re.sub(r"gamma1: \S+", "gamma1: 0", yaml.read_text()))
    return _convert_args(world, tmp / "out"), [tmp / "out"]


def case_out_inside_root(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    world = _world_copy(tmp, env)
    return _convert_args(world, world / "calibration" / "shards"), []


def case_out_parent_is_file(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    (tmp / "a-file").write_text("")
    return _convert_args(env["world"], tmp / "a-file" / "out"), []


SPECIAL: dict[str, Callable[[], contextlib.AbstractContextManager[None]]] = {}


def case_unreadable_velodyne(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    return _convert_args(env["world"], tmp / "out"), [tmp / "out"]


def _no_permission() -> contextlib.AbstractContextManager[None]:
    # Running as root ignores chmod: simulate what a non-root user meets instead.
    real = Path.iterdir

    def iterdir(self: Path) -> Iterator[Path]:
        if self.name == "data" and self.parent.name == "velodyne_points":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self)

    return patched(Path, "iterdir", iterdir)


def case_disk_full(tmp: Path, env: dict[str, Path]) -> tuple[list[str], list[Path]]:
    return _convert_args(env["world"], tmp / "out"), [tmp / "out"]


def _disk_full() -> contextlib.AbstractContextManager[None]:
    import pyarrow.parquet as pq

    real = pq.ParquetWriter.write_table
    calls = {"n": 0}

    def write_table(self: Any, *args: Any, **kwargs: Any) -> None:
        calls["n"] += 1
        if calls["n"] > 2:  # the first shard fits, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        real(self, *args, **kwargs)

    return patched(pq.ParquetWriter, "write_table", write_table)


SPECIAL["unreadable velodyne data/ folder"] = _no_permission
SPECIAL["disk full while writing shards"] = _disk_full

CASES: tuple[Case, ...] = (
    Case("shard byte flipped: train", r"shard-00000\.parquet.*damaged.*re-run the same", case_flipped_train),
    Case("shard byte flipped: evaluate", r"shard-00000\.parquet.*damaged.*re-run the same", case_flipped_evaluate),
    Case("shard byte flipped: visualize", r"shard-00000\.parquet.*damaged.*re-run the same", case_flipped_visualize),
    Case("shard byte flipped: export-points", r"shard-00000\.parquet.*damaged.*re-run the same", case_flipped_export),
    Case("shard byte flipped: inspect --verify", r"1 of 3 shard\(s\) differ", case_flipped_inspect),
    Case("shard swapped from another conversion", r"shard-00000\.parquet.*another conversion", case_swapped),
    Case("shard missing: visualize", r"shard-00000\.parquet.*missing", case_missing_shard),
    Case("interrupted conversion: train", r"incomplete \(3 shard\(s\), 12 frame\(s\).*--allow-incomplete", case_incomplete),
    Case("manifest without stats: train", r"manifest\.json: the manifest has no usable 'stats'", case_no_stats),
    Case("merge with a missing shard", r"b/train/shard-00001\.parquet.*missing", case_merge_missing),
    Case("checkpoint: one weight's exponent flipped", r"checkpoint\.pt: content differs from its digest", case_checkpoint_flip),
    Case("checkpoint: missing key", r"missing optimizer", case_checkpoint_missing_key),
    Case("checkpoint: encoder_dim 2^20", r"encoder_dim=1048576.*not a sane model", case_checkpoint_huge),
    Case("checkpoint: unsafe pickle", r"evil\.pt: not an mf360 checkpoint.*not loaded, for safety", case_checkpoint_pickle),
    Case(".pcd header 100 points, payload 2", r"short\.pcd: the header declares 1,600 bytes.*holds 32", case_pcd_short),
    Case(".ply header only (100,000 points declared)", r"empty\.ply: the header declares 1,200,000 bytes", case_ply_header_only),
    Case("scan with 146 intensities of 3e38", r"146 point\(s\) have an intensity outside", case_bad_intensity),
    Case("images 350 x 350, calibration says 400 x 400", r"all 8 frames skipped: 8 x image is 350x350, the calibration of image_0\d says 400x400", case_size_mismatch),
    Case("gamma1: 0 in image_02.yaml", r"image_02\.yaml:\d+: 'projection_parameters\.gamma1' is 0", case_gamma_zero),
    Case("OUT inside the source root", r"inside the source root.*--force", case_out_inside_root),
    Case("OUT's parent is a file", r"a-file.*Not a directory", case_out_parent_is_file),
    Case("unreadable velodyne data/ folder", r"velodyne_points/data: Permission denied", case_unreadable_velodyne),
    Case("disk full while writing shards", r"No space left on device", case_disk_full),
)  # fmt: skip


def run_case(case: Case, tmp: Path, env: dict[str, Path]) -> Outcome:
    tmp.mkdir(parents=True, exist_ok=True)
    args, watch = case.run(tmp, env)
    special = SPECIAL.get(case.name)
    with special() if special else contextlib.nullcontext():
        code, output, escaped = run_cli(args)
    command = "mf360 " + " ".join(Path(a).name if "/" in str(a) else str(a) for a in args)
    return Outcome(
        case.name,
        command,
        code,
        escaped,
        last_line(output) if not escaped else output,
        leftovers(*watch),
    )
