"""Shards on object storage: `s3://`, `gs://`, `hf://` or any fsspec URL, through `pyarrow.fs`.

Reading (`localize`), two ways, chosen by the readers' `remote` argument or the variable
``MF360_REMOTE_READ`` (the CLI commands take the variable):

- ``stage`` (the default): the manifest and then every shard of the splits read are copied,
  `PARALLEL_DOWNLOADS` at a time, into ``$MF360_CACHE_DIR/remote/<hash of the URL>`` (default
  ``~/.cache/mf360``); a cached shard whose size matches the manifest is kept. The loader then
  memory-maps local files; later epochs read the local copies.
- ``stream``: only the manifest is copied, beside a marker file (`STREAM_MARKER`) holding the URL;
  `shard_location` then names the shards by URL and they are read by byte ranges (each shard's
  footer, then each row group as the loader reaches it: `mf360.shards.verified_shard.VerifiedShard`).
  No local disk is needed, and every epoch reads the objects again.

Either way every reader verifies each row group against the manifest's digests as for local
shards, so a stale or damaged copy or object is refused, never used.

Writing (`upload`): `convert` and `merge` write to a local staging folder (the cache folder of
the URL, so an interrupted job resumes) and then upload each shard as one object (an object PUT is
atomic) and `manifest.json` last, so a reader never finds a manifest naming missing shards.

S3: `pyarrow.fs.S3FileSystem` from the standard variables: `AWS_ENDPOINT_URL` (e.g. a MinIO or
moto server; `http://` selects plain HTTP), `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
`AWS_SESSION_TOKEN`, `AWS_REGION` / `AWS_DEFAULT_REGION`. Other schemes: `FileSystem.from_uri`
(gs, hdfs, ...), else fsspec's implementation of the protocol when fsspec offers it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.fs as pafs

MANIFEST_NAME = "manifest.json"
REMOTE_READS = ("stage", "stream")
PARALLEL_DOWNLOADS = 8  # objects staged (or footers read) at the same time
STREAM_MARKER = ".mf360-stream"  # in a cache folder: its shards are read from the URL inside
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class RemoteError(OSError):
    """A URL cannot be read or written (unknown scheme, no such object, refused); names the URL."""


def is_url(path: str | os.PathLike[str]) -> bool:
    """True for `scheme://...` other than `file://` (a local path stays a path)."""
    text = os.fspath(path)
    return bool(_URL.match(text)) and not text.startswith("file://")


def shard_base(root: str | os.PathLike[str]) -> str | Path:
    """Where the shards of the dataset at `root` lie: the URL of a URL or of a streamed cache
    folder (`STREAM_MARKER`), else the folder."""
    if is_url(root):
        return os.fspath(root).rstrip("/")
    marker = Path(root) / STREAM_MARKER
    return marker.read_text().strip() if marker.is_file() else Path(root)


def shard_location(base: str | Path, file: str) -> str | Path:
    """Shard `file` (relative, as the manifest names it) under `shard_base`'s answer."""
    return f"{base}/{file}" if isinstance(base, str) else base / file


def filesystem(url: str) -> tuple[pafs.FileSystem, str]:
    """The pyarrow filesystem of `url` and the path inside it (`bucket/key` for S3)."""
    scheme, rest = url.split("://", 1)
    rest = rest.rstrip("/")
    if scheme in ("s3", "s3a"):
        endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        options: dict[str, Any] = {}
        if endpoint:
            scheme_http, _, host = endpoint.partition("://")
            options |= {"endpoint_override": host or endpoint, "scheme": scheme_http or "https"}
        region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
        if region:
            options["region"] = region
        if os.environ.get("AWS_ACCESS_KEY_ID"):
            options |= {
                "access_key": os.environ["AWS_ACCESS_KEY_ID"],
                "secret_key": os.environ.get("AWS_SECRET_ACCESS_KEY", ""),
                "session_token": os.environ.get("AWS_SESSION_TOKEN"),
            }
        # Delayed open: an object smaller than one upload part goes up in one PutObject.
        return pafs.S3FileSystem(allow_delayed_open=True, **options), rest
    try:
        fs, path = pafs.FileSystem.from_uri(url)
        return fs, path.rstrip("/")
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OSError) as first:
        try:
            import fsspec
        except ImportError:
            raise RemoteError(f"{url}: pyarrow cannot open {scheme}:// ({first})") from None
        try:
            handler = pafs.FSSpecHandler(fsspec.filesystem(scheme))
        except (ImportError, ValueError) as err:
            raise RemoteError(f"{url}: no filesystem for {scheme}:// ({err})") from None
        return pafs.PyFileSystem(handler), rest


def cache_dir(url: str) -> Path:
    """The local folder that stages `url` (the same URL always gets the same folder)."""
    base = Path(os.environ.get("MF360_CACHE_DIR") or Path.home() / ".cache" / "mf360")
    digest = hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:16]
    return base / "remote" / digest


def _join(root: str, name: str) -> str:
    return f"{root}/{name}" if root else name


def _download(fs: pafs.FileSystem, src: str, dst: Path, url: str) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.partial")
    try:
        with fs.open_input_stream(src) as fin, open(tmp, "wb") as fout:
            while block := fin.read(1 << 22):
                fout.write(block)
        os.replace(tmp, dst)
    except FileNotFoundError:
        tmp.unlink(missing_ok=True)
        raise RemoteError(f"{url}: no object {src}") from None
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, RemoteError):
            raise
        raise RemoteError(f"{url}: cannot read {src}: {err}") from None


def localize(
    root: str | os.PathLike[str], splits: tuple[str, ...] | None = None, remote: str | None = None
) -> Path:
    """A local folder holding the dataset at `root` (its manifest, and its shards when staged):
    `root` itself unless it is a URL.

    For a URL, the manifest is copied into `cache_dir(url)`. Staged (`remote_read_mode`), the
    shards of `splits` (None: every split) follow, `PARALLEL_DOWNLOADS` at a time; shards already
    there with the manifest's size are not copied again. Streamed, the folder gets the
    `STREAM_MARKER` instead, and readers of it read the shards from the URL.

    Raises:
        RemoteError: the URL cannot be read (the message names it).
        ValueError: an unknown `remote` mode (for a URL).
    """
    if not is_url(root):
        return Path(root)
    mode = remote_read_mode(remote)
    url = os.fspath(root).rstrip("/")
    fs, base = filesystem(url)
    local = cache_dir(url)
    _download(fs, _join(base, MANIFEST_NAME), local / MANIFEST_NAME, url)
    marker = local / STREAM_MARKER
    if mode == "stream":
        marker.write_text(url + "\n")
        return local
    marker.unlink(missing_ok=True)
    try:
        manifest = json.loads((local / MANIFEST_NAME).read_text())
        chosen = (
            manifest["splits"]
            if splits is None
            else {s: manifest["splits"][s] for s in splits if s in manifest["splits"]}
        )
        entries = [e for split in chosen.values() for e in split["shards"] if e.get("rows")]
    except (ValueError, KeyError, TypeError):
        return local  # the manifest reader reports what is wrong with it, naming the file
    todo = [
        e["file"]
        for e in entries
        if not (
            (local / e["file"]).is_file() and (local / e["file"]).stat().st_size == e.get("bytes")
        )
    ]
    # Several objects at once, as object-store clients do: one stream rarely fills the link.
    with ThreadPoolExecutor(max_workers=min(PARALLEL_DOWNLOADS, max(len(todo), 1))) as pool:
        for done in [pool.submit(_download, fs, _join(base, f), local / f, url) for f in todo]:
            done.result()  # the first failure is raised; the others finish or fail on their own
    return local


def remote_read_mode(remote: str | None = None) -> str:
    """`remote`, else ``$MF360_REMOTE_READ``, else "stage"; one of `REMOTE_READS` (ValueError)."""
    mode = remote or os.environ.get("MF360_REMOTE_READ") or "stage"
    if mode not in REMOTE_READS:
        where = "remote" if remote else "MF360_REMOTE_READ"
        raise ValueError(f"{where} must be one of {', '.join(REMOTE_READS)}, got {mode!r}")
    return mode


def writing_dir(url: str) -> Path:
    """The local folder `convert` and `merge` write a dataset for `url` into before uploading it
    (the URL's cache folder, no longer a streamed one)."""
    local = cache_dir(url)
    (local / STREAM_MARKER).unlink(missing_ok=True)
    return local


def upload(local: Path, url: str) -> None:
    """Copy the dataset in `local` to `url`: every shard its manifest lists, then the manifest.

    Raises:
        RemoteError: an object cannot be written (the message names the URL).
    """
    url = url.rstrip("/")
    fs, base = filesystem(url)
    manifest = json.loads((local / MANIFEST_NAME).read_text())
    files = [
        e["file"] for split in manifest["splits"].values() for e in split["shards"] if e.get("rows")
    ]
    for name in [*files, MANIFEST_NAME]:  # the manifest last: it names only shards already there
        target = _join(base, name)
        try:
            parent = target.rsplit("/", 1)[0]
            if parent and parent != target:
                fs.create_dir(parent, recursive=True)
            with open(local / name, "rb") as fin, fs.open_output_stream(target) as fout:
                while block := fin.read(1 << 22):
                    fout.write(block)
        except OSError as err:
            raise RemoteError(f"{url}: cannot write {name}: {err}") from None
