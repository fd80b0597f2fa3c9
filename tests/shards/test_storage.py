"""Shards on object storage: convert to `s3://`, train and evaluate from it, against a real S3 server.

The server is moto's server mode (`moto.server.ThreadedMotoServer`, a local HTTP S3 endpoint that
pyarrow's S3 client talks to as to AWS), started by the test on 127.0.0.1; no internet. The
reference for what is read back is the same world converted to a local folder.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.procs import free_port

from mf360.cli import main
from mf360.shards import fs as shard_fs

BUCKET = "mf360-test"


@pytest.fixture(scope="module")
def s3_server() -> str:
    server_mod = pytest.importorskip(
        "moto.server", reason="moto[server] not installed (pip install .[dev])"
    )
    pytest.importorskip(
        "flask", reason="moto's server mode needs flask (pip install 'moto[server]')"
    )
    port = free_port()
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()


@pytest.fixture()
def s3_env(s3_server: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The standard AWS variables pointing at the local server, a bucket, a private cache."""
    for name, value in {
        "AWS_ENDPOINT_URL": s3_server,
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "MF360_CACHE_DIR": str(tmp_path / "cache-writer"),
    }.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("AWS_ENDPOINT_URL_S3", raising=False)
    boto3 = pytest.importorskip("boto3", reason="boto3 (a moto dependency) not installed")
    boto3.client("s3", endpoint_url=s3_server).create_bucket(Bucket=BUCKET)
    return f"s3://{BUCKET}"


def _ok(args: list[str]) -> str:
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, (result.output, result.exception)
    return result.output


def test_convert_to_s3_then_train_and_evaluate_from_it(
    s3_env: str, synth_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = f"{s3_env}/shards"
    _ok(["convert", str(synth_world), "--out", url, "--workers", "1", "--quiet"])
    _ok(
        ["convert", str(synth_world), "--out", str(tmp_path / "local"), "--workers", "1", "--quiet"]
    )

    # Every object the manifest names is in the bucket, byte for byte the local conversion's.
    fs, base = shard_fs.filesystem(url)
    with fs.open_input_stream(f"{base}/manifest.json") as f:
        manifest = json.loads(f.read())
    local = json.loads((tmp_path / "local" / "manifest.json").read_text())
    files = [e["file"] for s in manifest["splits"].values() for e in s["shards"] if e["rows"]]
    assert files and files == [
        e["file"] for s in local["splits"].values() for e in s["shards"] if e["rows"]
    ]
    for name in files:
        with fs.open_input_stream(f"{base}/{name}") as f:
            assert f.read() == (tmp_path / "local" / name).read_bytes(), name

    # A reader with an empty cache: the manifest and shards come through the S3 filesystem.
    monkeypatch.setenv("MF360_CACHE_DIR", str(tmp_path / "cache-reader"))
    import mf360

    remote, here = mf360.open_dataset(url, "train"), mf360.open_dataset(tmp_path / "local", "train")
    assert len(remote) == len(here) > 0
    for i in range(len(here)):
        a, b = remote[i], here[i]
        assert a.keys() == b.keys()
        for key, value in b.items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(a[key], value, err_msg=key)
            else:
                assert a[key] == value
    stream = next(iter(remote.iterable(2, shuffle=False)))
    assert stream["lidar"].shape[0] == 2

    run = tmp_path / "run"
    smoke = ["--batch-size", "2", "--device", "cpu", "--num-workers", "0", "--no-tensorboard", "--quiet"]  # fmt: skip
    _ok(["train", url, "--out", str(run), "--max-steps", "2", "--epochs", "1", "--val-split", "", *smoke])  # fmt: skip
    checkpoint = run / "checkpoint.pt"
    assert checkpoint.is_file()
    _ok(["evaluate", str(checkpoint), url, "--split", "test", "--mask-seeds", "0", "--max-frames", "2", "--batch-size", "2", "--no-chamfer", "--out", str(tmp_path / "eval"), "--device", "cpu"])  # fmt: skip
    assert any((tmp_path / "eval").iterdir())


def test_a_shard_larger_than_an_upload_part_goes_up_in_parts(
    s3_env: str, s3_server: str, tmp_path: Path
) -> None:
    """Real shards (~130 MB) are larger than one S3 upload part: the object must arrive whole."""
    import boto3

    local = tmp_path / "big"
    (local / "train").mkdir(parents=True)
    data = np.random.default_rng(0).bytes(30 * 2**20)  # pyarrow's parts are 10 MB at first
    (local / "train" / "shard-00000.parquet").write_bytes(data)
    manifest = {"splits": {"train": {"shards": [{"file": "train/shard-00000.parquet", "rows": 1}]}}}
    (local / "manifest.json").write_text(json.dumps(manifest))
    shard_fs.upload(local, f"{s3_env}/big")
    client = boto3.client("s3", endpoint_url=s3_server)
    obj = client.get_object(Bucket=BUCKET, Key="big/train/shard-00000.parquet")
    assert obj["Body"].read() == data
    assert obj["ETag"].strip('"').endswith("-3")  # S3's ETag of a 3-part multipart upload
    listed = client.get_object(Bucket=BUCKET, Key="big/manifest.json")["Body"].read()
    assert json.loads(listed) == manifest


def test_a_missing_bucket_is_one_line_naming_the_url(s3_env: str, tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["inspect", f"{s3_env}/nothing-here"])
    assert result.exit_code == 2
    assert f"{s3_env}/nothing-here" in result.output and "Traceback" not in result.output


def test_urls_and_paths() -> None:
    assert shard_fs.is_url("s3://b/k") and shard_fs.is_url("gs://b") and shard_fs.is_url("hf://x/y")
    assert not shard_fs.is_url("/data/shards") and not shard_fs.is_url("shards/")
    assert not shard_fs.is_url("file:///data")
    assert shard_fs.localize("shards") == Path("shards")
    assert shard_fs.cache_dir("s3://b/k/") == shard_fs.cache_dir("s3://b/k")
    assert shard_fs.cache_dir("s3://b/k") != shard_fs.cache_dir("s3://b/j")


def test_any_fsspec_url_round_trips_through_merge_and_the_loader(
    synth_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A scheme pyarrow lacks (`memory://`, fsspec's in-process store) goes through fsspec:
    convert writes to it, merge reads a part from it and writes to it, the loader and inspect read."""
    fsspec = pytest.importorskip("fsspec", reason="fsspec not installed (pip install .[dev])")
    monkeypatch.setenv("MF360_CACHE_DIR", str(tmp_path / "cache"))
    url = "memory://mf360-test/merged"
    # One part converted straight to the store, one locally; merge reads both.
    parts = ["memory://mf360-test/part0", str(tmp_path / "part8")]
    for seq, part in zip(("0", "8"), parts, strict=True):
        _ok(["convert", str(synth_world), "--out", part, "--sequences", seq, "--width", "128", "--workers", "1", "--quiet"])  # fmt: skip
    _ok(["merge", *parts, "--out", url])
    _ok(["merge", *parts, "--out", str(tmp_path / "local")])

    memory = fsspec.filesystem("memory")
    local = json.loads((tmp_path / "local" / "manifest.json").read_text())
    files = [e["file"] for s in local["splits"].values() for e in s["shards"] if e["rows"]]
    stored = {p.split("/mf360-test/merged/", 1)[1] for p in memory.find("/mf360-test/merged")}
    assert files and stored == {*files, "manifest.json"}
    for name in files:
        assert memory.cat(f"/mf360-test/merged/{name}") == (tmp_path / "local" / name).read_bytes()

    monkeypatch.setenv("MF360_CACHE_DIR", str(tmp_path / "cache-reader"))
    import mf360

    remote, here = mf360.open_dataset(url, "train"), mf360.open_dataset(tmp_path / "local", "train")
    assert len(remote) == len(here) > 0
    np.testing.assert_array_equal(remote[len(here) - 1]["lidar"], here[len(here) - 1]["lidar"])
    streamed = mf360.open_dataset(url, "train", remote="stream")  # byte ranges through fsspec
    np.testing.assert_array_equal(streamed[len(here) - 1]["camera"], here[len(here) - 1]["camera"])
    result = CliRunner().invoke(main, ["inspect", url, "--json"])
    assert result.exit_code == 0 and json.loads(result.output)["splits"]["train"]["frames"] == len(
        here
    )


def _batches(ds) -> list[dict]:
    return [{k: v for k, v in b.items() if k != "sequence"} for b in ds]


def test_streaming_by_byte_ranges_reads_what_staging_reads(
    s3_env: str, synth_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`remote="stream"`: the same frames and batches as the local conversion, no shard copied."""
    from mf360.shards.dataset import ShardDataset
    from mf360.shards.reader import DataError

    url = f"{s3_env}/streamed"
    local = tmp_path / "local"
    _ok(["convert", str(synth_world), "--out", url, "--workers", "1", "--rows-per-shard", "2", "--row-group-size", "1", "--quiet"])  # fmt: skip
    _ok(["convert", str(synth_world), "--out", str(local), "--workers", "1", "--rows-per-shard", "2", "--row-group-size", "1", "--quiet"])  # fmt: skip
    cache = tmp_path / "cache-stream"
    monkeypatch.setenv("MF360_CACHE_DIR", str(cache))
    import mf360

    remote = mf360.open_dataset(url, "train", remote="stream")
    here = mf360.open_dataset(local, "train")
    assert len(remote) == len(here) >= 4 and str(remote.paths[0]).startswith(url)
    # Out of order, row groups of several shards, and a row group read again after another of
    # its shard (its pages were given back in between and are fetched again).
    for i in (len(here) - 1, 0, 1, 0, 2):
        got = remote[i]
        for key, value in here[i].items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(got[key], value, err_msg=key)
    options = {"shuffle": True, "seed": 3, "shuffle_buffer": 2}
    streamed = _batches(ShardDataset(url, "train", 2, remote="stream", **options))
    staged = _batches(ShardDataset(local, "train", 2, **options))
    assert len(streamed) == len(staged) > 1
    for a, b in zip(streamed, staged, strict=True):
        for key in b:
            np.testing.assert_array_equal(a[key].numpy(), b[key].numpy(), err_msg=key)
    # Only the manifest came to local disk, beside the marker naming the URL.
    assert sorted(p.name for p in cache.rglob("*") if p.is_file()) == [
        shard_fs.STREAM_MARKER,
        "manifest.json",
    ]
    # The CLI streams too when the variable says so: every byte checked, none copied.
    monkeypatch.setenv("MF360_REMOTE_READ", "stream")
    verified = json.loads(_ok(["inspect", url, "--verify", "--json"]))["verified"]
    assert verified["shards"] >= 2 and verified["damaged"] == []
    smoke = ["--batch-size", "2", "--device", "cpu", "--num-workers", "0", "--no-tensorboard", "--quiet"]  # fmt: skip
    _ok(["train", url, "--out", str(tmp_path / "run"), "--max-steps", "1", "--epochs", "1", "--val-split", "", *smoke])  # fmt: skip
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    assert not list(cache.rglob("*.parquet"))

    # A damaged object: refused by its row group's digest, naming the URL.
    import boto3

    client = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"])
    name = json.loads((local / "manifest.json").read_text())["splits"]["train"]["shards"][0]
    key = f"streamed/{name['file']}"
    data = bytearray(client.get_object(Bucket=BUCKET, Key=key)["Body"].read())
    data[100] ^= 0xFF  # inside row group 0
    client.put_object(Bucket=BUCKET, Key=key, Body=bytes(data))
    with pytest.raises(DataError, match=rf"{url}/{name['file']}: row group 0 differs"):
        _batches(ShardDataset(url, "train", 2, remote="stream", shuffle=False))
    result = CliRunner().invoke(main, ["inspect", url, "--verify"])
    assert result.exit_code == 1 and f"{url}/{name['file']}" in result.output
    # Staging the same URL again replaces the marker with local copies.
    here_again = mf360.open_dataset(url, "train", remote="stage")
    assert not list(cache.rglob(shard_fs.STREAM_MARKER))
    assert all(isinstance(p, Path) and p.is_file() for p in here_again.paths)


def test_a_bad_remote_read_mode_is_a_usage_error_and_local_readers_ignore_it(
    s3_env: str, synth_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mf360.shards.view import FrameView

    local = tmp_path / "local"
    _ok(["convert", str(synth_world), "--out", str(local), "--workers", "1", "--quiet"])
    monkeypatch.setenv("MF360_REMOTE_READ", "download")
    result = CliRunner().invoke(main, ["inspect", f"{s3_env}/anything"])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "MF360_REMOTE_READ must be one of stage, stream, got 'download'" in result.output
    assert len(FrameView(local, "train")) > 0  # a local folder: the variable does not apply


def test_remote_read_mode_is_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MF360_REMOTE_READ", raising=False)
    assert shard_fs.remote_read_mode() == "stage"
    assert shard_fs.remote_read_mode("stream") == "stream"
    monkeypatch.setenv("MF360_REMOTE_READ", "stream")
    assert shard_fs.remote_read_mode() == "stream"
    with pytest.raises(ValueError, match="stage"):
        shard_fs.remote_read_mode("download")
    base = shard_fs.shard_base("s3://b/k/")
    assert shard_fs.shard_location(base, "train/x.parquet") == "s3://b/k/train/x.parquet"
    base = shard_fs.shard_base("data")
    assert shard_fs.shard_location(base, "train/x.parquet") == Path("data/train/x.parquet")
