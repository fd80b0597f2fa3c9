"""One writer per output folder: an exclusive `fcntl.flock` on a lock file inside it.

Two `mf360 convert` into one folder, started a moment apart, each removed or replaced the
other's files; with `--overwrite` one run's finished output was replaced after it had exited 0.
`convert`, `merge`, `train`, `finetune` and `synth` therefore hold `exclusive_folder(OUT, ...)`
for as long as they write: a second process refuses at once (`FolderInUseError`: "OUT is in use
by another mf360 convert (pid N)") before it reads, removes or writes anything, whatever its
options (`--overwrite` included).

`flock` belongs to the open file: the kernel releases it when the holder exits, however it dies
(SIGKILL, out of memory), so a lock left by a crashed run never blocks the next one. The lock file
(`LOCK_NAME`, hidden) is removed by its holder when it is done, while still holding the lock, so a
finished folder holds only its outputs; a process that locked the file just removed (it opened it
before the removal) sees that the path no longer names its file and tries again, so two
processes never hold the folder at once. A crashed holder leaves the file, unlocked; the next
run takes it and removes it. Its text names the holder for the message; the lock itself is the
`flock`, not the text. `flock` works on local file systems; on NFS it is
emulated with byte-range locks (Linux >= 2.6.12), which also die with their process.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

LOCK_NAME = ".mf360.lock"
_HELD: dict[Path, int] = {}  # folders this process holds -> nesting depth (re-entrant)


class FolderInUseError(RuntimeError):
    """Another process writes into the folder (its command and pid are in the message)."""


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
    except OSError:
        return "another mf360 process"
    if len(text) >= 2 and text[0].isdigit():
        return f"another mf360 {' '.join(text[1:])} (pid {text[0]})"
    return "another mf360 process"


@contextlib.contextmanager
def exclusive_folder(folder: str | os.PathLike[str], command: str) -> Iterator[Path]:
    """Hold the folder's lock while the block runs (the folder is created if needed).

    Args:
        folder: the output folder (OUT, RUN_DIR, ROOT of synth).
        command: what holds it, for the message of the one refused ("convert", "train").
    Yields:
        The lock file's path.
    Raises:
        FolderInUseError: another process holds the lock (at once, without waiting).
        OSError: the folder cannot be created or the lock file not opened (permissions, ...).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    key = folder.resolve()
    if key in _HELD:  # a library call inside a command that already holds it (demo, finetune)
        _HELD[key] += 1
        try:
            yield path
        finally:
            _HELD[key] -= 1
        return
    fd = _acquire(path, folder)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {command}\n".encode(), 0)
        _HELD[key] = 1
        try:
            yield path
        finally:
            del _HELD[key]
            with contextlib.suppress(OSError):
                path.unlink()  # still locked: nobody else holds this file now
    finally:
        os.close(fd)  # releases the flock


def _acquire(path: Path, folder: Path) -> int:
    """An open descriptor of `path` holding its exclusive flock (FolderInUseError if another
    process holds it)."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise FolderInUseError(
                f"{folder} is in use by {holder}; wait for it to finish or choose another "
                "folder (nothing was changed)"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # its holder removed it after we opened it: lock the file there now
