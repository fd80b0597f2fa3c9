"""Untrusted input: a dataset, an image, a scan or a second process from someone else.

Each case of docs/reliability.md's "Untrusted input" table is asserted here: paths from a
manifest stay inside the dataset, the manifest is typed, images and scans are bounded before
they are trusted, one writer per output folder, and no traceback anywhere.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from mf360.shards.manifest import ManifestError, load_manifest
from mf360.shards.paths import UnsafePathError, member_problem, resolve_member
from tests.faultcases import run_cli, small_dataset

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
    "shards null": ("splits.train.shards", None, "splits.train.shards is None, expected a list"),
    "rows a word": ("splits.train.shards.0.rows", "four", "splits.train.shards[0].rows is 'four'"),
    "rows negative": ("splits.train.shards.0.rows", -1, "splits.train.shards[0].rows is -1"),
    "rows a bool": ("splits.train.shards.0.rows", True, "splits.train.shards[0].rows is True"),
    "file a number": ("splits.train.shards.0.file", 12345, "splits.train.shards[0].file must be"),
    "file missing": ("splits.train.shards.0.file", _DELETE, "splits.train.shards[0].file is missing"),
    "shape a word": ("tensors.range_m.shape", "abc", "tensors.range_m.shape is 'abc'"),
    "shape huge": ("tensors.range_m.shape", [2**20, 2**20], "tensors.range_m.shape[0] is 1048576"),
    "shape too many": ("tensors.camera.shape", [4096, 4096, 3, 2], "tensors.camera.shape is"),
    "shape zero": ("tensors.range_m.shape", [0, 128], "tensors.range_m.shape[0] is 0"),
    "dtype": ("tensors.range_m.dtype", "object", "tensors.range_m.dtype is 'object'"),
    "splits a list": ("splits", [], "splits is [], expected an object"),
    "split no shards": ("splits.val.shards", _DELETE, "splits.val.shards is missing"),
    "complete a word": ("complete", "no", "complete is 'no', expected true or false"),
    "frames a float": ("splits.train.frames", 8.5, "splits.train.frames is 8.5"),
    "digests": ("splits.train.shards.0.digests.row_group_ends", "x", "row_group_ends is 'x'"),
    "tensors missing": ("tensors", _DELETE, "tensors is missing"),
    "skipped": ("skipped", {"a": 1}, "skipped is {'a': 1}, expected a list"),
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
