"""One writer per output folder: an exclusive lock on a lock file inside it.

Two `mf360 convert` into one folder, started a moment apart, each removed or replaced the
other's files; with `--overwrite` one run's finished output was replaced after it had exited 0.
`convert`, `merge`, `train`, `finetune` and `synth` therefore hold `exclusive_folder(OUT, ...)`
for as long as they write: a second process refuses at once (`FolderInUseError`: "OUT is in use
by another mf360 convert (pid N)") before it reads, removes or writes anything, whatever its
options (`--overwrite` included).

The lock is a POSIX record lock (`fcntl.lockf`), not `flock`: it belongs to the process, so
the kernel releases it when the holder exits, however it dies (SIGKILL, out of memory), and a
forked child (a DataLoader worker, which may outlive a killed parent by seconds) does not hold
it; a `flock` is shared with every forked child, which would keep a crashed run's folder locked.
A lock left by a crashed run therefore never blocks the next one. The lock file
(`LOCK_NAME`, hidden) is removed by its holder when it is done, while still holding the lock, so a
finished folder holds only its outputs; a process that locked the file just removed (it opened it
before the removal) sees that the path no longer names its file and tries again, so two
processes never hold the folder at once. A crashed holder leaves the file, unlocked; the next
run takes it and removes it. Its text names the holder for the message; the lock itself is the
kernel's, not the text. POSIX locks work on local file systems and on NFS.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import time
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
        os.close(fd)  # releases the lock


EXIT_WAIT_S = 30.0  # how long a holder that is being killed may take to release the lock


def _holder_pid(fd: int) -> int | None:
    try:
        first = os.pread(fd, 200, 0).split()[:1]
    except OSError:
        return None
    return int(first[0]) if first and first[0].isdigit() else None


def _exiting(pid: int) -> bool:
    """Whether process `pid` is on its way out: exiting (PF_EXITING), a zombie, or with a SIGKILL
    pending. A killed holder keeps its lock until the kernel has torn it down, which takes a
    moment (seconds for a large process on a loaded machine): a restart right after a crash
    waits for that instead of being refused."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
    except (OSError, IndexError):
        return False  # gone already (its lock with it), or no /proc: not a holder being killed
    if fields[0] in ("Z", "X") or int(fields[6]) & 0x4:  # PF_EXITING
        return True
    sigkill = 1 << (9 - 1)
    for line in status.splitlines():
        if line.startswith(("SigPnd:", "ShdPnd:")) and int(line.split()[1], 16) & sigkill:
            return True
    return False


def _acquire(path: Path, folder: Path) -> int:
    """An open descriptor of `path` holding its exclusive lock (FolderInUseError if another
    process holds it; a holder being killed is waited for, up to `EXIT_WAIT_S`)."""
    deadline = time.monotonic() + EXIT_WAIT_S
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EACCES, errno.EAGAIN):
                os.close(fd)
                raise
            pid = _holder_pid(fd)
            if pid is not None and _exiting(pid) and time.monotonic() < deadline:
                os.close(fd)
                time.sleep(0.05)
                continue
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
