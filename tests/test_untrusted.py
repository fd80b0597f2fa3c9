"""Untrusted input: a dataset, an image, a scan or a second process from someone else.

Each case of docs/reliability.md's "Untrusted input" table is asserted here: paths from a
manifest stay inside the dataset, the manifest is typed, images and scans are bounded before
they are trusted, one writer per output folder, and no traceback anywhere.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import pytest
from helpers.faultcases import run_cli, small_dataset
from helpers.procs import child_pids

from mf360.shards.manifest import ManifestError, load_manifest
from mf360.shards.paths import UnsafePathError, member_problem, resolve_member

SHARD = "train/shard-00000.parquet"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 train rows (2 shards), 4 val rows: a dataset to copy and then damage."""
    return small_dataset(tmp_path_factory.mktemp("untrusted") / "data")


def _copy(data: Path, where: Path) -> Path:
    shutil.copytree(data, where)
    return where


def _edit(root: Path, change: Any) -> Path:
    """Apply `change(manifest_dict)` to ROOT/manifest.json."""
    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))
    return root


def _set_file(name: str) -> Any:
    def change(manifest: dict[str, Any]) -> None:
        manifest["splits"]["train"]["shards"][0]["file"] = name

    return change


def _one_line_error(code: int, output: str, escaped: bool, *needles: str) -> None:
    assert not escaped, output
    assert code == 1, output
    lines = [line for line in output.strip().splitlines() if line.startswith("Error:")]
    assert len(lines) == 1, output
    for needle in needles:
        assert needle in lines[0], output


# -- paths from a manifest stay inside the dataset ------------------------------------------------

BAD_NAMES = {
    "absolute": "/etc/passwd",
    "dotdot": "../../../x.parquet",
    "inner dotdot": "train/../../x.parquet",
    "encoded dots": "%2e%2e/%2e%2e/x.parquet",
    "encoded slash": "..%2f..%2fx.parquet",
    "backslash": "..\\..\\x.parquet",
    "drive": "C:/x.parquet",
    "url": "file:///etc/passwd",
    "hidden": "train/.x.parquet",
    "empty component": "train//x.parquet",
    "dot": "./train/x.parquet",
    "nul": "train/x\x00.parquet",
    "newline": "train/x\n.parquet",
    "number": 12345,
}


@pytest.mark.parametrize("name", list(BAD_NAMES.values()), ids=list(BAD_NAMES))
def test_unsafe_names_are_refused_by_the_lexical_rule(name: object) -> None:
    assert member_problem(name) is not None


def test_the_names_mf360_writes_pass() -> None:
    for name in ("train/shard-00000.parquet", "val/shard-12345.parquet", "a.parquet", "x_y-z"):
        assert member_problem(name) is None


def test_a_symlink_out_of_the_folder_is_refused_and_one_inside_is_kept(tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / "train").mkdir(parents=True)
    (tmp_path / "outside.parquet").write_bytes(b"x")
    (root / "train" / "in.parquet").write_bytes(b"y")
    (root / "train" / "out.parquet").symlink_to(tmp_path / "outside.parquet")
    (root / "train" / "alias.parquet").symlink_to("in.parquet")
    (root / "up").symlink_to(tmp_path)  # a folder link out
    assert resolve_member(root, "train/alias.parquet", "m: f") == root / "train/alias.parquet"
    for name in ("train/out.parquet", "up/outside.parquet"):
        with pytest.raises(UnsafePathError, match=r"^m: f .*outside the dataset folder"):
            resolve_member(root, name, "m: f")


def _outside_copy(data: Path, tmp: Path) -> Path:
    """The dataset with its first train shard moved outside it: the file is intact (digests
    match), only its place is wrong, so only the path check can refuse it."""
    root = _copy(data, tmp / "data")
    target = tmp / "elsewhere" / "x.parquet"
    target.parent.mkdir()
    shutil.move(root / SHARD, target)
    return root


COMMANDS = {
    "inspect": lambda d, t: ["inspect", d],
    "inspect --verify": lambda d, t: ["inspect", d, "--verify"],
    "train": lambda d, t: ["train", d, "--out", t / "run", "--max-steps", "1", "--batch-size",
                           "2", "--device", "cpu", "--val-split", "", "--no-tensorboard"],
    "visualize": lambda d, t: ["visualize", d, "--split", "train", "--out", t / "png"],
    "export-points": lambda d, t: ["export-points", d, "--split", "train", "--out", t / "p.ply"],
    "merge": lambda d, t: ["merge", d, "--out", t / "merged"],
}  # fmt: skip


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("form", ["absolute", "dotdot", "encoded"])
def test_a_manifest_path_outside_the_dataset_is_refused_by_every_command(
    data: Path, tmp_path: Path, command: str, form: str
) -> None:
    root = _outside_copy(data, tmp_path)
    name = {
        "absolute": str(tmp_path / "elsewhere" / "x.parquet"),
        "dotdot": "../elsewhere/x.parquet",
        "encoded": "..%2felsewhere%2fx.parquet",
    }[form]
    _edit(root, _set_file(name))
    before = sorted(p.name for p in tmp_path.iterdir())
    code, output, escaped = run_cli(COMMANDS[command](root, tmp_path))
    _one_line_error(code, output, escaped, "manifest.json: splits.train.shards[0].file")
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "inspect"])
def test_a_shard_that_is_a_symlink_out_of_the_dataset_is_refused(
    data: Path, tmp_path: Path, command: str
) -> None:
    root = _outside_copy(data, tmp_path)
    (root / SHARD).symlink_to(tmp_path / "elsewhere" / "x.parquet")  # same bytes, outside
    before = sorted(p.name for p in tmp_path.iterdir())
    code, output, escaped = run_cli(COMMANDS[command](root, tmp_path))
    _one_line_error(code, output, escaped, "splits.train.shards[0].file", "outside the dataset")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_inspect_reads_no_shard_so_a_symlinked_one_is_only_refused_by_verify(
    data: Path, tmp_path: Path
) -> None:
    root = _outside_copy(data, tmp_path)
    (root / SHARD).symlink_to(tmp_path / "elsewhere" / "x.parquet")
    code, output, escaped = run_cli(["inspect", root])
    assert code == 0 and not escaped, output


def _memory_dataset(data: Path, url_path: str, name: str) -> None:
    """`data` uploaded to fsspec's in-process store at `url_path`, its manifest naming the first
    train shard `name` (the object is stored under the safe name: the reader must never ask)."""
    fsspec = pytest.importorskip("fsspec", reason="fsspec not installed (pip install .[dev])")
    memory = fsspec.filesystem("memory")
    memory.rm(url_path, recursive=True) if memory.exists(url_path) else None
    manifest = json.loads((data / "manifest.json").read_text())
    _set_file(name)(manifest)
    for path in data.rglob("*.parquet"):
        memory.pipe(f"{url_path}/{path.relative_to(data).as_posix()}", path.read_bytes())
    memory.pipe(f"{url_path}/manifest.json", json.dumps(manifest).encode())


@pytest.mark.parametrize(
    "name", ["../../../../escaped.parquet", "%2e%2e/%2e%2e/escaped.parquet", "/tmp/escaped.parquet"]
)
def test_a_remote_manifest_cannot_make_localize_write_outside_the_cache(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    from mf360.shards.fs import localize

    cache = tmp_path / "a" / "b" / "cache"
    monkeypatch.setenv("MF360_CACHE_DIR", str(cache))
    _memory_dataset(data, "/untrusted/evil", name)
    written_before = {p for p in tmp_path.rglob("*")}
    with pytest.raises(
        ManifestError, match=r"memory://untrusted/evil/manifest\.json: splits\.train"
    ):
        localize("memory://untrusted/evil")
    new = {p for p in tmp_path.rglob("*")} - written_before
    # Only the manifest itself (and its folders) was written, all inside the cache.
    assert {p.name for p in new if p.is_file()} == {"manifest.json"}
    assert all(cache in p.parents for p in new if p.is_file())
    assert not list(tmp_path.rglob("*escaped*"))
    assert not Path("/tmp/escaped.parquet").exists()
    code, output, escaped = run_cli(["inspect", "memory://untrusted/evil"])
    _one_line_error(code, output, escaped, "splits.train.shards[0].file")


def test_a_streamed_remote_manifest_with_a_bad_name_is_refused_before_any_shard_is_read(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MF360_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("MF360_REMOTE_READ", "stream")
    _memory_dataset(data, "/untrusted/streamed", "../x.parquet")
    code, output, escaped = run_cli(
        ["visualize", "memory://untrusted/streamed", "--split", "train", "--out", tmp_path / "png"]
    )
    _one_line_error(code, output, escaped, "splits.train.shards[0].file", "'..'")
    assert not (tmp_path / "png").exists()


# -- a typed manifest ------------------------------------------------------------------------------


def _set(path: str, value: Any) -> Any:
    def change(manifest: dict[str, Any]) -> None:
        keys = path.split(".")
        node = manifest
        for key in keys[:-1]:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if value is _DELETE:
            del node[keys[-1]]
        else:
            node[int(keys[-1]) if isinstance(node, list) else keys[-1]] = value

    return change


_DELETE = object()

BAD_FIELDS = {
    "shards null": ("splits.train.shards", None, "splits.train.shards is null, expected a list"),
    "rows a word": ("splits.train.shards.0.rows", "four", 'splits.train.shards[0].rows is "four"'),
    "rows negative": ("splits.train.shards.0.rows", -1, "splits.train.shards[0].rows is -1"),
    "rows a bool": ("splits.train.shards.0.rows", True, "splits.train.shards[0].rows is true"),
    "file a number": ("splits.train.shards.0.file", 12345, "splits.train.shards[0].file must be"),
    "file missing": ("splits.train.shards.0.file", _DELETE, "splits.train.shards[0].file is missing"),
    "shape a word": ("tensors.range_m.shape", "abc", 'tensors.range_m.shape is "abc"'),
    "shape huge": ("tensors.range_m.shape", [2**20, 2**20], "tensors.range_m.shape[0] is 1048576"),
    "shape too many": ("tensors.camera.shape", [4096, 4096, 3, 2], "tensors.camera.shape is"),
    "shape zero": ("tensors.range_m.shape", [0, 128], "tensors.range_m.shape[0] is 0"),
    "dtype": ("tensors.range_m.dtype", "object", "tensors.range_m.dtype is 'object'"),
    "splits a list": ("splits", [], "splits is [], expected an object"),
    "split no shards": ("splits.val.shards", _DELETE, "splits.val.shards is missing"),
    "complete a word": ("complete", "no", 'complete is "no", expected true or false'),
    "frames a float": ("splits.train.frames", 8.5, "splits.train.frames is 8.5"),
    "digests": ("splits.train.shards.0.digests.row_group_ends", "x", 'row_group_ends is "x"'),
    "tensors missing": ("tensors", _DELETE, "tensors is missing"),
    "skipped": ("skipped", {"a": 1}, 'skipped is {"a": 1}, expected a list'),
    "options": ("options", 3, "options is 3, expected an object"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_FIELDS))
def test_a_manifest_field_of_the_wrong_type_or_size_is_named_on_load(
    data: Path, tmp_path: Path, case: str
) -> None:
    field, value, message = BAD_FIELDS[case]
    root = _edit(_copy(data, tmp_path / "data"), _set(field, value))
    with pytest.raises(ManifestError) as err:
        load_manifest(root)
    assert str(err.value).startswith(f"{root / 'manifest.json'}: "), err.value
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_a_shard_listed_twice_is_refused(data: Path, tmp_path: Path) -> None:
    def twice(manifest: dict[str, Any]) -> None:
        shards = manifest["splits"]["train"]["shards"]
        shards.append(dict(shards[0]))
        manifest["splits"]["val"]["shards"].append(dict(shards[0]))

    root = _edit(_copy(data, tmp_path / "data"), twice)
    with pytest.raises(ManifestError, match=r"splits\.train\.shards\[2\]\.file .* listed twice"):
        load_manifest(root)


MANIFEST_COMMANDS = {
    "inspect": lambda d, t: ["inspect", d],
    "inspect --verify": lambda d, t: ["inspect", d, "--verify"],
    "train": COMMANDS["train"],
    "visualize": COMMANDS["visualize"],
    "export-points": COMMANDS["export-points"],
    "merge": COMMANDS["merge"],
}


@pytest.mark.parametrize("command", list(MANIFEST_COMMANDS))
@pytest.mark.parametrize("case", ["shards null", "rows a word", "shape a word", "complete a word"])
def test_manifest_types_give_one_line_and_exit_1_in_every_command(
    data: Path, tmp_path: Path, command: str, case: str
) -> None:
    field, value, message = BAD_FIELDS[case]
    root = _edit(_copy(data, tmp_path / "data"), _set(field, value))
    code, output, escaped = run_cli(MANIFEST_COMMANDS[command](root, tmp_path))
    _one_line_error(code, output, escaped, str(root / "manifest.json"), message)


def test_the_limits_admit_every_manifest_mf360_writes(data: Path) -> None:
    # The reference: the real writer's manifest passes unchanged.
    assert load_manifest(data).split_rows("train") == 8


# -- images and scans are bounded before they are trusted ------------------------------------------


def _chunk(kind: bytes, payload: bytes) -> bytes:
    import struct
    import zlib

    return (
        struct.pack(">I", len(payload))
        + kind
        + payload
        + struct.pack(">I", zlib.crc32(kind + payload))
    )


def _png_bytes(image: Any) -> bytes:
    import cv2

    ok, encoded = cv2.imencode(".png", image[..., ::-1] if image.ndim == 3 else image)
    assert ok
    return encoded.tobytes()


def _huge_header_png(colour_type: int, width: int = 60000, height: int = 60000) -> bytes:
    """A PNG of ~52 kB whose IHDR declares `width` x `height`: deflate of zero rows."""
    import struct
    import zlib

    from mf360._png import SIGNATURE

    channels = {0: 1, 2: 3}[colour_type]
    row = b"\x00" + bytes(channels * width)
    body = zlib.compressobj(9)
    data = b"".join(body.compress(row) for _ in range(64)) + body.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")


DECODERS = ["mf360", "spng", "cv2"]


@pytest.fixture(params=DECODERS)
def decoder(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    from mf360 import _imageio, _png

    if request.param == "mf360" and _png.unfilter_kernel() is None:
        pytest.skip("numba not installed")
    if request.param == "spng" and _imageio._pyspng() is None:
        pytest.skip("pyspng not installed")
    monkeypatch.setattr(_imageio, "DECODER", request.param)
    return request.param


@pytest.mark.parametrize("colour_type", [2, 0], ids=["rgb", "grey"])
def test_a_huge_png_header_is_refused_before_any_decoder_allocates(
    tmp_path: Path, decoder: str, colour_type: int
) -> None:
    import tracemalloc

    from mf360._imageio import ImageSizeError, read_rgb

    path = tmp_path / "bomb.png"
    path.write_bytes(_huge_header_png(colour_type))
    assert path.stat().st_size < 100_000
    tracemalloc.start()
    try:
        with pytest.raises(ImageSizeError, match=r"image is 60000x60000, expected 350x350") as err:
            read_rgb(path, size=(350, 350))
        with pytest.raises(ImageSizeError, match=r"declares 60000x60000 pixels"):
            read_rgb(path)  # no expected size: the pixel cap
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert (err.value.width, err.value.height) == (60000, 60000)
    assert peak < 20 * 2**20  # the file and a little; decoding would take 10.8 GB


def test_every_decoder_refuses_an_unknown_critical_chunk_and_skips_an_unknown_ancillary_one(
    tmp_path: Path, decoder: str
) -> None:
    import numpy as np

    from mf360._imageio import ImageError, read_rgb

    image = np.random.default_rng(0).integers(0, 256, (12, 10, 3), dtype=np.uint8)
    png = _png_bytes(image)
    iend = png.rindex(b"IEND") - 4
    (tmp_path / "critical.png").write_bytes(png[:iend] + _chunk(b"ZZZZ", b"x") + png[iend:])
    (tmp_path / "ancillary.png").write_bytes(png[:iend] + _chunk(b"zzZz", b"x") + png[iend:])
    with pytest.raises(ImageError, match=r"critical\.png: .*unknown critical chunk 'ZZZZ'"):
        read_rgb(tmp_path / "critical.png")
    np.testing.assert_array_equal(read_rgb(tmp_path / "ancillary.png"), image)


def test_a_cv2_error_becomes_an_image_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cv2
    import numpy as np

    from mf360 import _imageio
    from mf360._imageio import ImageError, read_rgb

    path = tmp_path / "grey.png"
    path.write_bytes(_png_bytes(np.zeros((4, 4), np.uint8)))  # grey: always the cv2 path

    def fail(*args: Any) -> None:
        raise cv2.error(
            "OpenCV(4.x) loadsave.cpp:77: error: (-215:Assertion failed) pixels <= CV_IO_MAX_IMAGE_PIXELS"
        )

    monkeypatch.setattr(cv2, "imdecode", fail)
    monkeypatch.setattr(_imageio, "DECODER", "cv2")
    with pytest.raises(
        ImageError, match=r"grey\.png: cannot decode the image \(OpenCV: .*CV_IO_MAX"
    ):
        read_rgb(path)


def _alarm(seconds: int) -> Any:
    """Fail instead of hanging forever (a FIFO read blocks without a writer)."""
    import contextlib
    import signal

    @contextlib.contextmanager
    def guard() -> Any:
        def boom(*_: Any) -> None:
            raise TimeoutError(f"blocked for {seconds} s")

        old = signal.signal(signal.SIGALRM, boom)
        signal.alarm(seconds)
        try:
            yield
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)

    return guard()


def test_images_and_scans_must_be_regular_files_of_bounded_size(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import numpy as np

    from mf360 import _imageio
    from mf360._imageio import ImageError, read_rgb
    from mf360.datasets.scan import LabelError, ScanError, read_labels, read_scan

    (tmp_path / "zero.png").symlink_to("/dev/zero")
    os.mkfifo(tmp_path / "fifo.bin")
    os.mkfifo(tmp_path / "fifo.pcd")
    os.mkfifo(tmp_path / "fifo.label")
    with _alarm(10):
        with pytest.raises(ImageError, match=r"zero\.png: the image is a character device"):
            read_rgb(tmp_path / "zero.png")
        with pytest.raises(ScanError, match=r"fifo\.bin: the scan is a FIFO"):
            read_scan(tmp_path / "fifo.bin")
        with pytest.raises(ScanError, match=r"fifo\.pcd: the scan is a FIFO"):
            read_scan(tmp_path / "fifo.pcd")
        with pytest.raises(LabelError, match=r"fifo\.label: the label file is a FIFO"):
            read_labels(tmp_path / "fifo.label")
        from mf360.datasets.calib_text import CalibrationError, read_text

        (tmp_path / "image_02.yaml").symlink_to("/dev/zero")
        with pytest.raises(
            CalibrationError, match=r"image_02\.yaml: the calibration file is a char"
        ):
            read_text(tmp_path / "image_02.yaml")
        with pytest.raises(ImageError, match=r"folder: the image is a directory"):
            (tmp_path / "folder").mkdir()
            read_rgb(tmp_path / "folder")
    big = tmp_path / "big.png"
    big.write_bytes(_png_bytes(np.random.default_rng(0).integers(0, 256, (32, 32, 3), np.uint8)))
    assert big.stat().st_size > 1000
    monkeypatch.setattr(_imageio, "MAX_IMAGE_BYTES", 1000)
    with pytest.raises(
        ImageError, match=r"big\.png: the image is [\d,]+ bytes, over the limit of 1,000"
    ):
        read_rgb(big)


def test_points_beyond_the_range_are_dropped_in_place_and_counted_as_a_brute_force_does() -> None:
    import numpy as np

    from mf360.projection import range_limit

    rng = np.random.default_rng(0)
    points = rng.uniform(-100, 100, (5000, 4)).astype(np.float32)
    points[:7, 0] = 1e30
    points[7, 1] = np.inf  # non-finite: left for the projection to count as such
    points[8, 2] = np.nan
    points[9, :3] = (120.0, 0.0, 0.0)  # exactly the limit: kept
    reference = np.array(
        [math.isfinite(r) and r > 120.0 for r in (math.hypot(*map(float, p[:3])) for p in points)]
    )
    for count in (range_limit._count_far(), range_limit._count_far_numpy):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(range_limit, "_count_far", lambda c=count: c)
            kept, dropped = range_limit.drop_beyond_range(points, 120.0)
        assert dropped == int(reference.sum()) > 7
        assert kept.shape == points.shape  # in place: indices and labels stay aligned
        assert np.isnan(kept[reference, :3]).all()
        np.testing.assert_array_equal(kept[~reference], points[~reference])
    near = points[~reference & np.isfinite(points).all(axis=1)]
    same, none = range_limit.drop_beyond_range(near, 120.0)
    assert none == 0 and same is near  # nothing to drop: no copy


def _world(synth_world: Path, tmp: Path) -> Path:
    return _copy(synth_world, tmp / "world")


def _convert(world: Path, out: Path, *extra: str) -> tuple[int, str, bool]:
    return run_cli(["convert", world, "--out", out, "--workers", "1", "--width", "512",
                    "--rows-per-shard", "3", "--quiet", *extra])  # fmt: skip


def test_a_bad_image_skips_its_frame_with_the_reason_in_every_decoder_path(
    synth_world: Path, tmp_path: Path
) -> None:
    world = _world(synth_world, tmp_path)
    images = sorted(world.rglob("image_02/**/*.png"))
    images[0].write_bytes(_huge_header_png(2))  # the fast decoders' path
    images[1].write_bytes(_huge_header_png(0))  # grey: the cv2 path (a traceback before)
    (images[2]).unlink()
    images[2].symlink_to("/dev/zero")
    code, output, escaped = _convert(world, tmp_path / "out")
    assert code == 0 and not escaped, output
    manifest = load_manifest(tmp_path / "out")
    reasons = {(s["frame"], s["reason"]) for s in manifest["skipped"]}
    frames = [int(p.stem) for p in images[:3]]
    assert len(reasons) == 3, reasons
    by_frame = dict(reasons)
    for frame in frames[:2]:
        assert "image is 60000x60000, the calibration of image_02 says 350x350" in by_frame[frame]
    assert "the image is a character device" in by_frame[frames[2]]


def test_points_beyond_the_maximum_range_are_dropped_and_counted_in_the_manifest(
    synth_world: Path, tmp_path: Path
) -> None:
    import numpy as np

    world = _world(synth_world, tmp_path)
    reference = tmp_path / "reference"
    assert _convert(world, reference)[0] == 0
    scan = sorted(world.rglob("velodyne_points/data/*.bin"))[0]
    points = np.fromfile(scan, "<f4").reshape(-1, 4)
    points[:100, 0] = 1e30
    points.tofile(scan)
    code, output, escaped = _convert(world, tmp_path / "out", "--overwrite")
    assert code == 0 and not escaped, output
    manifest, before = load_manifest(tmp_path / "out"), load_manifest(reference)
    assert manifest["dropped_points"] == {"beyond_max_range": 100}
    assert before["dropped_points"] == {"beyond_max_range": 0}
    assert manifest["options"]["max_range_m"] == 120.0
    # The statistics stay those of a real scene (before: std 4.4e27).
    std, ref_std = manifest["stats"]["range_m"]["std"], before["stats"]["range_m"]["std"]
    assert std < 100 and abs(std - ref_std) < 0.05 * ref_std
    code, output, _ = run_cli(["inspect", tmp_path / "out"])
    assert code == 0 and "dropped   100 point(s) beyond the maximum range (120.0 m)" in output
    code, output, _ = _convert(world, tmp_path / "all", "--max-range-m", "1e31")
    assert load_manifest(tmp_path / "all")["dropped_points"] == {"beyond_max_range": 0}
    assert load_manifest(tmp_path / "all")["stats"]["range_m"]["std"] > 1e20  # what it was


@pytest.mark.parametrize(
    ("file", "pattern", "value", "message"),
    [
        (
            "image_02.yaml",
            r"gamma1: \S+",
            "gamma1: 1e300",
            "focal length fx = 1e+300 px is outside",
        ),
        ("image_02.yaml", r"k1: \S+", "k1: 1e300", "k1 = 1e+300 is outside -100..100"),
        ("image_03.yaml", r"xi: \S+", "xi: 1e3", "xi = 1000 is outside 0..100"),
        ("image_03.yaml", r"u0: \S+", "u0: 1e9", "principal point cx = 1e+09 px is outside"),
        (
            "image_02.yaml",
            r"image_width: \d+",
            "image_width: 99999",
            "image width 99999 is outside",
        ),
    ],
)
def test_calibration_values_get_physical_bounds(
    synth_world: Path, tmp_path: Path, file: str, pattern: str, value: str, message: str
) -> None:
    import re

    world = _world(synth_world, tmp_path)
    path = world / "calibration" / file
    path.write_text(re.sub(pattern, value, path.read_text(), count=1))
    code, output, escaped = _convert(world, tmp_path / "out")
    _one_line_error(code, output, escaped, str(path), message, "not a physical camera")


def test_a_perspective_camera_gets_physical_bounds(synth_world: Path, tmp_path: Path) -> None:
    import numpy as np

    from mf360.datasets.kitti360.calibration import CalibrationError, read_pinhole_cameras

    path = _world(synth_world, tmp_path) / "calibration" / "perspective.txt"
    if not path.is_file():
        pytest.skip("the synthetic world has no perspective.txt")
    lines = path.read_text().splitlines()
    out = []
    for line in lines:
        if line.startswith("P_rect_00:"):
            numbers = np.array(line.split(":")[1].split(), float)
            numbers[0] = 1e300
            line = "P_rect_00: " + " ".join(f"{v:.6e}" for v in numbers)
        out.append(line)
    path.write_text("\n".join(out) + "\n")
    with pytest.raises(CalibrationError, match=r"'P_rect_00': focal length fx = 1e\+300 px"):
        read_pinhole_cameras(path)


# -- one writer per output folder ------------------------------------------------------------------


def _holder(folder: Path, command: str = "convert", fork: bool = False) -> Any:
    """A process holding `folder`'s lock until killed (it prints "held" when it holds it);
    with `fork`, it first forks a child that sleeps on (as a DataLoader worker would)."""
    import subprocess
    import sys

    code = (
        "import os, sys, time\n"
        "from mf360._lock import exclusive_folder\n"
        f"with exclusive_folder({str(folder)!r}, {command!r}):\n"
        f"    if {fork!r} and os.fork() == 0:\n"
        "        time.sleep(600)\n"
        "    print('held', flush=True)\n"
        "    time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".mf360.lock"
    }


def test_a_second_writer_is_refused_at_once_by_every_command(
    data: Path, synth_world: Path, tmp_path: Path
) -> None:
    import time

    from helpers.segshards import make_dataset as make_labelled

    _, seg = make_labelled(tmp_path / "seg", {"train": 4, "val": 2}, width=128, camera_size=None)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("the first run's output")
    holder = _holder(out)
    try:
        commands = {
            "convert": _convert_args(synth_world, out),
            "convert --overwrite": [*_convert_args(synth_world, out), "--overwrite"],
            "merge": ["merge", data, "--out", out],
            "train": ["train", data, "--out", out, "--max-steps", "1", "--batch-size", "2",
                      "--device", "cpu", "--val-split", "", "--no-tensorboard"],
            "synth": ["synth", "--out", out, "--num-sequences", "1", "--frames", "1",
                      "--workers", "1", "--overwrite"],
            "finetune": ["finetune", seg, "--out", out, "--init", "scratch", "--batch-size", "2",
                         "--device", "cpu", "--quiet", "--overwrite"],
            "finetune-compare": ["finetune-compare", seg, "--out", out, "--init", "scratch",
                                 "--val-split", "", "--test-split", "train", "--seeds", "0",
                                 "--label-fractions", "1", "--linear-lrs", "0.1",
                                 "--finetune-lrs", "0.001", "--quiet"],
        }  # fmt: skip
        for name, args in commands.items():
            start = time.monotonic()
            code, output, escaped = run_cli(args)
            _one_line_error(
                code,
                output,
                escaped,
                f"{out} is in use by another mf360 convert (pid {holder.pid})",
            )
            assert time.monotonic() - start < 30, name  # at once, not after waiting
            assert _tree(out) == {"keep.txt": b"the first run's output"}, name
    finally:
        holder.kill()
        holder.wait()


def _convert_args(world: Path, out: Path) -> list[Any]:
    return ["convert", world, "--out", out, "--workers", "1", "--width", "512",
            "--rows-per-shard", "3", "--quiet"]  # fmt: skip


def test_a_lock_left_by_a_killed_process_never_blocks(synth_world: Path, tmp_path: Path) -> None:
    import signal

    out = tmp_path / "out"
    holder = _holder(out, fork=True)  # its forked child outlives it: the lock must not
    children = [
        int(p.parent.name) for p in Path("/proc").glob("[0-9]*/stat") if _ppid(p) == holder.pid
    ]
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert children and all(Path(f"/proc/{c}").exists() for c in children)
    assert (out / ".mf360.lock").exists()  # the file stays; the kernel dropped the lock
    code, output, escaped = run_cli(_convert_args(synth_world, out))
    assert code == 0 and not escaped, output
    assert not (out / ".mf360.lock").exists()  # removed by the run that took it over
    for child in children:
        os.kill(child, signal.SIGKILL)


def _ppid(stat: Path) -> int:
    try:
        return int(stat.read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def test_two_converts_into_one_folder_one_runs_the_other_is_refused(
    synth_world: Path, tmp_path: Path
) -> None:
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    args = [sys.executable, "-m", "mf360", *map(str, _convert_args(synth_world, out))]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / ".mf360.lock").exists() or not (out / ".mf360.lock").read_text():
        assert time.monotonic() < deadline and first.poll() is None, first.communicate()
        time.sleep(0.05)
    second = subprocess.run([*args, "--overwrite"], capture_output=True, text=True, timeout=120)
    _, err1 = first.communicate(timeout=300)
    assert first.returncode == 0, err1
    assert second.returncode == 1, second.stderr
    assert second.stderr.strip() == (
        f"Error: {out} is in use by another mf360 convert (pid {first.pid}); wait for it to "
        "finish or choose another folder (nothing was changed)"
    )
    assert "Traceback" not in second.stderr + err1
    code, output, _ = run_cli(["inspect", out, "--verify"])
    assert code == 0, output
    assert not (out / ".mf360.lock").exists()  # a finished folder holds only its outputs


# -- no traceback anywhere ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1-step training run on `data` (checkpoint.pt, config.json)."""
    from helpers.faultcases import small_checkpoint

    return small_checkpoint(data, tmp_path_factory.mktemp("run") / "run").parent


def _train_args(data: Path, out: Path, *extra: Any) -> list[Any]:
    return ["train", data, "--out", out, "--max-steps", "4", "--batch-size", "2", "--device",
            "cpu", "--val-split", "", "--no-tensorboard", "--quiet", *extra]  # fmt: skip


@pytest.mark.parametrize("failure", ["oserror", "torch-runtime-error"])
def test_a_full_disk_in_train_is_one_line_and_the_checkpoint_stays_intact(
    data: Path, run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, failure: str
) -> None:
    import errno

    import torch

    from mf360.train import checkpoint

    run = _copy(run_dir, tmp_path / "run")
    before = (run / "checkpoint.pt").read_bytes()

    def full(state: Any, path: Any) -> None:
        Path(path).write_bytes(b"half a checkpoint")
        if failure == "oserror":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 64 vs 0; PytorchStreamWriter failed writing file data/0: file write failed")  # fmt: skip

    monkeypatch.setattr(torch, "save", full)
    monkeypatch.setattr(
        checkpoint.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1, 1, 0)
    )
    code, output, escaped = run_cli(_train_args(data, run, "--resume"))
    _one_line_error(code, output, escaped, f"{run / 'checkpoint.pt'}: No space left on device")
    assert "free some space" in output
    assert (run / "checkpoint.pt").read_bytes() == before
    assert not [p for p in run.iterdir() if ".tmp" in p.name]  # no half-written temp


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("preset", "gigantic", "preset='gigantic' is not one of tiny, small"),
        ("batch_size", -3, "batch_size must be >= 1"),
        ("device", "tpu", "device='tpu' is not one of"),
        ("lr", "fast", "lr='fast' is not a number"),
    ],
)
def test_a_bad_value_in_a_resumed_runs_config_is_a_usage_error_naming_the_file(
    run_dir: Path, tmp_path: Path, key: str, value: Any, message: str
) -> None:
    run = _copy(run_dir, tmp_path / "run")
    config = json.loads((run / "config.json").read_text())
    config["train"][key] = value
    (run / "config.json").write_text(json.dumps(config))
    code, output, escaped = run_cli(["train", "--out", run, "--resume", "--max-steps", "3"])
    assert not escaped, output
    assert code == 2, output
    error = [line for line in output.splitlines() if line.startswith("Error:")]
    assert len(error) == 1 and str(run / "config.json") in error[0] and message in error[0], output


def test_a_required_out_is_enforced(data: Path, run_dir: Path) -> None:
    # click >= 8.2 ignored `required` on an option with an explicit default of None.
    for args in (["evaluate-seg", run_dir, data], ["finetune", data, "--init", "scratch"]):
        code, output, escaped = run_cli(args)
        assert not escaped and code == 2, output
        assert "Missing option '--out'" in output


def test_synth_ends_within_seconds_when_a_worker_dies(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    def workers(pid: int) -> list[int]:
        found = []
        for child in child_pids(pid):
            try:
                cmdline = (Path("/proc") / str(child) / "cmdline").read_bytes()
            except OSError:
                continue
            if b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
                found.append(child)
        return found

    world = tmp_path / "world"
    cmd = [sys.executable, "-m", "mf360", "synth", "--out", str(world), "--num-sequences", "1",
           "--frames", "40", "--workers", "2", "--quiet"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(workers(proc.pid)) < 2:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        found = workers(proc.pid)
        assert found, "no pool worker found"
        os.kill(found[0], signal.SIGKILL)  # what the out-of-memory killer does
        killed = time.monotonic()
        _, stderr = proc.communicate(timeout=60)
        assert time.monotonic() - killed < 60
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1, stderr
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert lines[-1].startswith("Error: ") and "a worker process died" in lines[-1], stderr
    assert "Traceback" not in stderr, stderr


def test_evaluate_refuses_a_shard_outside_the_dataset_too(
    data: Path, run_dir: Path, tmp_path: Path
) -> None:
    root = _outside_copy(data, tmp_path)
    (root / SHARD).symlink_to(tmp_path / "elsewhere" / "x.parquet")
    args = ["evaluate", run_dir / "checkpoint.pt", root, "--split", "train", "--no-chamfer",
            "--out", tmp_path / "e", "--device", "cpu"]  # fmt: skip
    code, output, escaped = run_cli(args)
    _one_line_error(code, output, escaped, "splits.train.shards[0].file", "outside the dataset")
    _edit(root, _set_file("../elsewhere/x.parquet"))
    code, output, escaped = run_cli(args)
    _one_line_error(code, output, escaped, "splits.train.shards[0].file", "'..' component")


def test_a_manifest_that_is_a_device_or_fifo_is_refused_at_once(tmp_path: Path) -> None:
    (tmp_path / "zero").mkdir()
    (tmp_path / "zero" / "manifest.json").symlink_to("/dev/zero")
    (tmp_path / "fifo").mkdir()
    os.mkfifo(tmp_path / "fifo" / "manifest.json")
    with _alarm(10):
        for name, kind in (("zero", "a character device"), ("fifo", "a FIFO")):
            code, output, escaped = run_cli(["inspect", tmp_path / name])
            _one_line_error(code, output, escaped, f"manifest.json: the manifest is {kind}")


def test_a_restart_right_after_the_holder_is_killed_waits_for_its_exit(tmp_path: Path) -> None:
    import signal

    from mf360._lock import exclusive_folder

    out = tmp_path / "out"
    holder = _holder(out)
    holder.send_signal(signal.SIGKILL)  # no wait: the kernel may not have torn it down yet
    with exclusive_folder(out, "train"):
        assert (out / ".mf360.lock").read_text().split() == [str(os.getpid()), "train"]
    holder.wait()
